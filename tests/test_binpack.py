"""`disagg binpack`: the scripted grasp deposits objects through DextrAH's state machine, whose phases follow
in order; the scene's targets feed the policy's object view; bad input is refused by name, writing nothing."""

import json

import pytest
import torch

from disagg.cli import main
from disagg.tasks.grasp import GraspTaskCfg
from disagg.tasks.grasp.binpack import BinCfg, check_binpack, grid_cells, slot_objects

STATE = "Disagg-Grasp-KukaAllegro-State"
SMALL = ["--task", STATE, "--device", "cpu", "--resolution", "80x60"]  # the video's camera: cheap frames


@pytest.fixture(scope="module")
def oracle_run(tmp_path_factory):
  out = tmp_path_factory.mktemp("binpack")
  code = main(["binpack", *SMALL, "--actions", "oracle", "--num-envs", "2", "--objects", "3", "--attempts", "2",
               "--out", str(out)])
  return code, out, json.loads((out / "results.json").read_text())


def test_the_oracle_deposits_an_object_and_writes_results_frames_and_video(oracle_run):
  code, out, results = oracle_run
  assert code == 0
  assert results["attempts"] == 2  # ceil(2 / 2) = 1 attempt per world
  assert results["deposited"] >= 1, results
  assert results["deposited"] + sum(results["failures"].values()) == results["attempts"]
  lo, hi = results["success_wilson_95"]
  assert lo <= results["success_rate"] <= hi
  assert results["objects_in_bins"] >= results["deposited"]
  assert sum(row["attempts"] for row in results["per_object"]) == 2
  assert (out / "frames.png").stat().st_size > 0 and (out / "video.mp4").stat().st_size > 0


def test_the_state_machine_passes_its_phases_in_order(oracle_run):
  _, _, results = oracle_run
  phases = [p for _, p in results["phase_log_world0"]]
  # it starts going home; one attempt (the world's only one), then it is done
  assert phases[:5] == ["return", "policy", "carry", "release", "return"], phases
  assert phases[-1] == "done"
  times = [t for t, _ in results["phase_log_world0"]]
  assert times == sorted(times)


def test_worlds_hold_distinct_objects_and_the_grid_fits_thirty_of_the_default_sizes():
  table = slot_objects(num_envs=3, num_slots=4, set_size=10)
  assert all(len(set(row)) == 4 for row in table) and table[1] == [4, 5, 6, 7]
  assert len(grid_cells(BinCfg(), 0.075)) >= 30


def test_the_teacher_observes_the_target_object():
  from disagg.tasks.grasp import mdp
  from disagg.tasks.grasp.binpack import make_binpack_env

  task = GraspTaskCfg(kind="state")
  task.objects.num_objects = 4
  env = make_binpack_env(task, BinCfg(), num_envs=2, num_objects=3)
  env.reset()
  positions = env.object_positions()  # [2, 3, 3]
  env.set_target(torch.tensor([0, 1]), torch.tensor([2, 1]))
  assert torch.allclose(mdp.object_pos(env), torch.stack([positions[0, 2], positions[1, 1]]))
  assert env.object_index.tolist() == [2, 0]  # slot k of world w holds object (3 w + k) mod 4
  assert env.on_table(positions).all() and not env.in_bin(positions).any()


@pytest.mark.parametrize("flags, message", [
  (["--actions", "oracle", "--attempts", "0"], "--attempts 0: must be >= 1"),
  (["--actions", "oracle", "--objects", "40"], "--objects 40: at most 35 fit on the table"),
  (["--actions", "oracle", "--objects", "0"], "--objects 0: must be >= 1"),
  (["--actions", "oracle", "--objects", "5", "--env.objects.num-objects", "4"],
   "--objects 5: the object set holds only 4"),
  (["--actions", "oracle", "--action", "joint"], "--actions oracle drives the palm action space"),
  ([], "--actions policy: needs --checkpoint"),
  (["--checkpoint", "nope.pt"], "--checkpoint nope.pt: no such checkpoint"),
])
def test_bad_binpack_input_is_refused_by_name_and_writes_nothing(tmp_path, capsys, flags, message):
  out = tmp_path / "binpack"
  assert main(["binpack", *SMALL, *flags, "--out", str(out)]) == 2
  assert message in capsys.readouterr().err
  assert not out.exists()


def test_the_joint_action_space_is_refused_without_building_anything():
  task = GraspTaskCfg(kind="state", action="joint")
  with pytest.raises(ValueError, match="--action joint: bin packing's state machine drives the palm"):
    check_binpack(task, BinCfg(), 3)


def test_a_checkpoint_of_another_task_is_refused(tmp_path, capsys):
  from disagg.rl import Learner, LearnerCfg
  from disagg.tasks.toy import MemoryEnvs
  from test_ppo import small_model

  Learner(MemoryEnvs(4), LearnerCfg(model=small_model()), "cpu").save(tmp_path / "toy.pt")
  out = tmp_path / "binpack"
  assert main(["binpack", *SMALL, "--num-envs", "1", "--objects", "1", "--checkpoint", str(tmp_path / "toy.pt"),
               "--out", str(out)]) == 2
  assert f"--checkpoint {tmp_path / 'toy.pt'}: trained on observations" in capsys.readouterr().err
  assert not out.exists()
