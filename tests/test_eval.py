"""`disagg eval`: the Wilson interval, results.json from scripted actions and from a checkpoint's policy at
its own ADR level, and bad input refused before anything is written."""

import json

import pytest

from disagg.cli import main
from disagg.eval.evaluate import wilson_interval

STATE = "Disagg-Grasp-KukaAllegro-State"
SHORT = ["--task", STATE, "--num-envs", "2", "--device", "cpu", "--env.episode-length-s", "0.25"]
"""Two worlds and 15-step episodes: a few episodes end within seconds on CPU."""


def test_wilson_interval_matches_the_hand_computed_values():
  # 8 of 10: p = 0.8, z = 1.96: (p + z^2/2n) / (1 + z^2/n) -+ z sqrt(p(1-p)/n + z^2/4n^2) / (1 + z^2/n)
  assert wilson_interval(8, 10) == pytest.approx((0.4902, 0.9433), abs=1e-4)
  assert wilson_interval(0, 10) == pytest.approx((0.0, 0.2775), abs=1e-4)
  assert wilson_interval(10, 10) == pytest.approx((0.7225, 1.0), abs=1e-4)
  with pytest.raises(ValueError, match="11 successes of 10 trials"):
    wilson_interval(11, 10)


def test_frames_png_keeps_the_last_grid_before_a_shown_world_resets_not_the_reset(tmp_path):
  from types import SimpleNamespace

  import numpy as np
  import torch

  from disagg.eval.play import Recorder
  from disagg.tasks.grasp.cameras import VIEWER_CAMERA

  rgb = torch.zeros((3, 60, 80, 3), dtype=torch.uint8)  # the viewer camera's buffer, rendered into in place
  env = SimpleNamespace(step_dt=1 / 60, scene={VIEWER_CAMERA: SimpleNamespace(data=SimpleNamespace(rgb=rgb))})
  cfg = SimpleNamespace(video_fps=30, grid_worlds=2, num_envs=3)
  task = SimpleNamespace(kind="state", backend="warp", camera=SimpleNamespace(near=0.1, far=2.0, size=(80, 60)))
  recorder = Recorder(cfg, env, task)  # a frame every 2 steps

  def render(value: int) -> None:
    rgb.fill_(value)

  shown = lambda: int(recorder.grid[0][0, 0, 0])
  render(10)
  recorder.observe(0, None)
  assert shown() == 10
  render(20)
  recorder.observe(1, None)  # between frames: nothing taken
  render(30)
  recorder.observe(2, None, stale=torch.tensor([False, False, True]))  # world 2 is not in the grid
  assert shown() == 30
  render(40)
  recorder.observe(4, None, stale=torch.tensor([False, True, False]))  # a shown world reset: grid kept
  assert shown() == 30 and len(recorder.video) == 3
  render(50)  # the final reset's picture
  recorder.write(tmp_path, None)
  assert shown() == 30 and (tmp_path / "frames.png").stat().st_size > 0


def test_eval_of_scripted_actions_succeeds_and_writes_results_frames_and_video(tmp_path, capsys):
  out = tmp_path / "oracle"
  # episodes long enough for the script (4.1 s) and the 2 s hold; world 2 holds the sphere, which it lifts
  long = ["--task", STATE, "--num-envs", "3", "--device", "cpu", "--env.episode-length-s", "6.5",
          "--env.objects.num-objects", "3", "--resolution", "80x60"]  # the video's camera: cheap frames
  assert main(["eval", *long, "--actions", "oracle", "--episodes", "3", "--adr", "0", "--out", str(out)]) == 0
  results = json.loads((out / "results.json").read_text())
  assert results["source"] == "oracle actions" and results["adr_progress"] == 0.0
  assert results["episodes"] == 3  # every env runs ceil(3 / 3) = 1 episode
  successes = round(results["episode_success_rate"] * 3)
  assert successes >= 1, results
  assert results["episode_success_wilson_95"] == pytest.approx(list(wilson_interval(successes, 3)))
  assert 0.0 < results["instant_success_rate"] <= 1.0
  assert sum(o["episodes"] for o in results["per_object"]) == 3
  assert (out / "frames.png").stat().st_size > 0 and (out / "video.mp4").stat().st_size > 0
  assert "95% Wilson" in capsys.readouterr().out


def test_eval_runs_a_checkpoint_at_its_own_adr_level_on_the_papers_task(tmp_path, capsys):
  """A checkpoint trained mid-curriculum is judged on the paper's task (full gravity), and says so."""
  from disagg.envs import LocalEnvs
  from disagg.rl import Learner, LearnerCfg, PPOCfg
  from disagg.rl.curriculum import CurriculumCfg
  from disagg.tasks import make_env
  from test_ppo import small_model

  cfg = LearnerCfg(ppo=PPOCfg(horizon=4, seq_len=4, num_minibatches=1), model=small_model(),
                   curriculum=CurriculumCfg(kind="gravity", increments=10))
  learner = Learner(LocalEnvs(make_env(STATE, 2, seed=0)), cfg, "cpu")
  assert learner.envs.env.object_gravity == 0.0  # the curriculum's start: the object weightless
  learner.adr.level = 10  # of 50
  learner.curriculum.controller.level = 3
  learner.save(tmp_path / "ckpt.pt")
  out = tmp_path / "policy"
  assert main(["eval", *SHORT, "--checkpoint", str(tmp_path / "ckpt.pt"), "--episodes", "2", "--adr", "current",
               "--out", str(out)]) == 0
  results = json.loads((out / "results.json").read_text())
  assert results["source"].startswith("policy") and results["adr_progress"] == pytest.approx(0.2)
  assert results["checkpoint_adr_inc"] == pytest.approx(0.2) and results["checkpoint_full_adr"] is False
  assert results["curriculum"] == "none" and results["checkpoint_curriculum"] == "gravity 3/10"
  assert "curriculum none" in capsys.readouterr().out
  assert results["episodes"] == 2 and len(results["episode_success_wilson_95"]) == 2


@pytest.mark.parametrize("flags, message", [
  (["--actions", "oracle", "--adr", "1.5"], "--adr 1.5: must be one of terminal, current or an ADR progress in [0, 1]"),
  (["--actions", "oracle", "--adr", "widest"], "--adr widest: must be one of"),
  (["--actions", "oracle", "--adr", "current"], "--adr current: needs a --checkpoint"),
  (["--actions", "oracle", "--episodes", "0"], "--episodes 0: must be >= 1"),
  (["--checkpoint", "nope.pt"], "--checkpoint nope.pt: no such checkpoint"),
  ([], "--actions policy: needs --checkpoint"),
])
def test_bad_eval_input_is_refused_by_name_and_writes_nothing(tmp_path, capsys, flags, message):
  out = tmp_path / "eval"
  assert main(["eval", *SHORT, *flags, "--out", str(out)]) == 2
  assert message in capsys.readouterr().err
  assert not out.exists()


def test_a_checkpoint_of_another_observation_layout_is_refused(tmp_path, capsys):
  from disagg.rl import Learner, LearnerCfg
  from disagg.tasks.toy import MemoryEnvs
  from test_ppo import small_model

  Learner(MemoryEnvs(4), LearnerCfg(model=small_model()), "cpu").save(tmp_path / "toy.pt")
  out = tmp_path / "eval"
  assert main(["eval", *SHORT, "--checkpoint", str(tmp_path / "toy.pt"), "--out", str(out)]) == 2
  assert f"--checkpoint {tmp_path / 'toy.pt'}: trained on observations" in capsys.readouterr().err
  assert not out.exists()
