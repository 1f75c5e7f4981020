"""`disagg plan --from` replays saved figures into the plan, and refuses figures of another task or learner."""

import dataclasses
import json
import re

import pytest

from disagg.capacity import Figures, Node, plan, render
from disagg.capacity.plan import GpuCosts
from disagg.capacity.measure import model_key
from disagg.cli import main
from disagg.rl import ModelCfg, PPOCfg

MB, GB = 1e6, 1e9


@pytest.fixture
def saved(tmp_path):
  fig = Figures(task="Disagg-Grasp-KukaAllegro-Depth", resolution="160x120", model=model_key(ModelCfg(), PPOCfg()),
                device="synthetic", method="made up", horizon=16, sim_fixed_bytes=1 * GB, sim_bytes_per_env=10 * MB,
                learner_fixed_bytes=1 * GB, storage_bytes_per_env=1 * MB, minibatch_fixed_bytes=1 * GB,
                minibatch_bytes_per_env=100 * MB, sim_steps_per_s=1000.0, infer_steps_per_s=4000.0,
                update_steps_per_s=2000.0)
  path = tmp_path / "figures.json"
  path.write_text(json.dumps(fig.to_json()))
  return fig, path


def test_from_replays_the_figures_and_save_writes_them_back(saved, tmp_path, capsys):
  fig, path = saved
  again = tmp_path / "again.json"
  assert main(["plan", "--from", str(path), "--gpus", "4", "--gpu-memory", "48", "--save", str(again),
               "--learner.ppo.minibatch-samples", "2560"]) == 0
  out = capsys.readouterr().out
  assert Figures.from_json(json.loads(again.read_text())) == fig
  expected = render(plan(fig, Node(4, 48 * GB), minibatch_samples=2560), fig, Node(4, 48 * GB), "")
  table = expected[expected.index("| topology"):]
  assert table in out
  assert "| 3+1 | 3 | 1 |" in out and "mini-batches of 2560 samples" in out


def test_figures_saved_with_an_older_normalizer_schedule_field_still_replay(saved, tmp_path, capsys):
  """When the normalizers learn costs nothing: figures whose key holds obs_norm_every_step replay, and so
  does a run with another --learner.model.obs-norm-schedule."""
  fig, _ = saved
  key = json.loads(fig.model)
  key["model"]["obs_norm_every_step"] = True
  old = tmp_path / "old.json"
  old.write_text(json.dumps(fig.to_json() | {"model": json.dumps(key, sort_keys=True)}))
  assert main(["plan", "--from", str(old), "--learner.model.obs-norm-schedule", "rollout"]) == 0
  assert "| topology" in capsys.readouterr().out


def test_the_overheads_flags_reach_the_plan(saved, capsys):
  """With every --overheads term at 0 the table is the figures' alone; by default it holds fewer envs."""
  fig, path = saved
  zero = ["--overheads.cuda-context-mib", "0", "--overheads.nccl-channel-mib", "0", "--overheads.allocator-reserve",
          "0", "--overheads.headroom", "0"]
  node = Node(4, 48 * GB)
  expected = render(plan(fig, node, num_minibatches=4, costs=GpuCosts.none()), fig, node, "", GpuCosts.none())
  table = expected[expected.index("| topology"):]
  assert main(["plan", "--from", str(path), *zero]) == 0
  assert table in capsys.readouterr().out
  assert main(["plan", "--from", str(path)]) == 0
  out = capsys.readouterr().out
  assert table not in out and "CUDA context 500 MiB per process" in out and "CPU bytes stand in for GPU bytes" in out


@pytest.mark.parametrize("flags, match", [
  (["--task", "Disagg-Grasp-KukaAllegro-State"], "figures of --task Disagg-Grasp-KukaAllegro-Depth, not"),
  (["--resolution", "320x240"], "figures of --resolution 160x120, not 320x240"),
  (["--learner.model.actor-rnn-hidden", "0"], "another learner \\(differs in actor_rnn_hidden\\)"),
  (["--learner.ppo.horizon", "32", "--learner.ppo.seq-len", "32"], "differs in horizon, seq_len"),
  (["--learner.critic-groups", "proprio"], "differs in groups"),
  (["--gpus", "0"], "--gpus 0: must be >= 1"),
  (["--gpu-memory", "-1"], "--gpu-memory -1 GB: must be > 0"),
  (["--learner.ppo.num-minibatches", "2", "--learner.ppo.minibatch-samples", "32"], "give one of them"),
])
def test_figures_of_another_task_or_learner_and_bad_nodes_are_refused(saved, flags, match, capsys):
  _, path = saved
  assert main(["plan", "--from", str(path), *flags]) == 2
  err = capsys.readouterr().err
  assert re.search(match, err), err


def test_a_missing_or_foreign_file_is_refused(tmp_path, capsys):
  assert main(["plan", "--from", str(tmp_path / "none.json")]) == 2
  assert "no such file" in capsys.readouterr().err
  other = tmp_path / "other.json"
  other.write_text(json.dumps({"version": 99}))
  assert main(["plan", "--from", str(other)]) == 2
  assert "figures of version 99" in capsys.readouterr().err


def test_a_bin_packing_measurement_replays_says_its_scene_and_saves_it_back(saved, tmp_path, capsys):
  fig, _ = saved
  binpack = dataclasses.replace(fig, scene="binpack", objects=30, sim_bytes_per_env=7 * MB)
  path, again = tmp_path / "binpack.json", tmp_path / "again.json"
  path.write_text(json.dumps(binpack.to_json()))
  assert main(["plan", "--from", str(path), "--save", str(again)]) == 0
  assert "in the bin-packing scene: 30 objects and a bin per world" in capsys.readouterr().out.splitlines()[0]
  written = json.loads(again.read_text())
  assert (written["scene"], written["objects"]) == ("binpack", 30) and Figures.from_json(written) == binpack
  assert main(["plan", "--from", str(path), "--scene", "binpack", "--objects", "30"]) == 0
  for flags, message in ((["--scene", "grasp"], "figures of --scene binpack, not grasp"),
                         (["--objects", "5"], "figures of --objects 30, not 5")):
    assert main(["plan", "--from", str(path), *flags]) == 2
    assert message in capsys.readouterr().err


def test_figures_saved_before_the_scene_was_recorded_are_the_grasp_scenes(saved, tmp_path, capsys):
  fig, _ = saved
  old = tmp_path / "old.json"
  old.write_text(json.dumps({k: v for k, v in fig.to_json().items() if k not in ("scene", "objects")}))
  assert main(["plan", "--from", str(old)]) == 0
  assert "in the grasp scene: one object per world" in capsys.readouterr().out
  assert main(["plan", "--from", str(old), "--scene", "binpack"]) == 2
  assert "figures of --scene grasp, not binpack" in capsys.readouterr().err


@pytest.mark.parametrize("flags, message", [
  (["--scene", "binpack", "--objects", "0"], "--objects 0: must be >= 1"),
  (["--scene", "binpack", "--objects", "40"], "--objects 40: at most 35 fit on the table"),
  (["--objects", "3"], "--objects 3: applies to --scene binpack only"),
  (["--scene", "binpack", "--task", "Disagg-Toy-Memory"], "--scene binpack: a grasp task's scene, not --task"),
])
def test_a_scene_that_cannot_be_built_is_refused_before_measuring(tmp_path, capsys, flags, message):
  save = tmp_path / "fig.json"
  assert main(["plan", "--device", "cpu", *flags, "--save", str(save)]) == 2
  assert message in capsys.readouterr().err
  assert not save.exists()


def test_cpu_sims_are_planned_beside_the_gpu_topologies(saved, tmp_path, capsys):
  fig, _ = saved
  state = tmp_path / "state.json"
  state.write_text(json.dumps(dataclasses.replace(fig, task="Disagg-Grasp-KukaAllegro-State").to_json()))
  assert main(["plan", "--from", str(state), "--cpu-sims", "8", "--cpu-sim-steps-per-s", "1300"]) == 0
  out = capsys.readouterr().out
  assert "CPU sims ('Ccpu+L' rows): 8 per node" in out and "| 8cpu+4 | 8 | 4 |" in out
  assert main(["plan", "--from", str(state), "--cpu-sim-steps-per-s", "1300"]) == 2
  assert "plans CPU sims only with --cpu-sims N" in capsys.readouterr().err
