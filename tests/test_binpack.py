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
  # 7 s per attempt instead of 10 (DextrAH's episode): the oracle hands over within it, and the world it
  # does not grasp gives up sooner (a quarter fewer steps for the suite's budget)
  code = main(["binpack", *SMALL, "--actions", "oracle", "--num-envs", "2", "--objects", "3", "--attempts", "2",
               "--machine.attempt-s", "7", "--out", str(out)])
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


STEREO = "Disagg-Grasp-KukaAllegro-StereoRGB"
LOW, HIGH = 0.3, 0.6
"""Object heights the student's patched aux head reports: below and above the hand-over's 0.45 m."""


def write_meshes(folder):
  """A cube (OBJ) and a tetrahedron (STL), in arbitrary units: the set rescales them."""
  import trimesh

  folder.mkdir()
  trimesh.creation.box((1.0, 1.0, 1.0)).export(folder / "cube.obj")
  trimesh.Trimesh(vertices=[[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]],
                  faces=[[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]).export(folder / "tetra.stl")
  return folder


def save_student(path, spec):
  """The smallest stereo student, saved in `disagg distill`'s checkpoint layout for `spec` (the task's groups
  plus the aux head's target, `object_pos`, as a distillation env emits it)."""
  from dataclasses import asdict, replace

  from disagg.envs.spec import ObsSpec
  from disagg.rl import ModelCfg
  from disagg.rl.distill import CHECKPOINT_VERSION
  from disagg.rl.student import STUDENT_KIND, Student, StudentCfg, default_student_groups

  torch.manual_seed(0)
  spec = replace(spec, obs=(*spec.obs, ObsSpec("object_pos", (3,), "float32")))
  cfg = StudentCfg(encoder="cnn", rnn_layer_norm=False, skip_input=False, aux_mlp=(16,),
                   model=ModelCfg(conv_channels=(4, 8), embedding_dim=8, actor_rnn_hidden=16, actor_rnn_layers=1,
                                  actor_mlp=(16,)))
  groups = default_student_groups(spec)
  student = Student(spec, cfg, groups, aux_dim=3)
  torch.save({"kind": STUDENT_KIND, "version": CHECKPOINT_VERSION, "iteration": 1, "task": STEREO,
              "student": student.state_dict(), "spec": spec.to_dict(), "groups": {"actor": groups},
              "config": {"student": asdict(cfg), "clip_actions": 1.0}}, path)


@pytest.fixture(scope="module")
def mesh_scene(tmp_path_factory):
  """A stereo bin-packing world of 2 objects from a folder of a cube and a tetrahedron, as binpack builds it."""
  from disagg.envs import LocalEnvs
  from disagg.tasks import task_cfg
  from disagg.tasks.grasp.binpack import default_scene_task, make_binpack_env

  folder = write_meshes(tmp_path_factory.mktemp("meshes") / "meshes")
  task = default_scene_task(task_cfg(STEREO))
  task.camera.resolution = "80x60"
  task.objects.objects_dir = folder
  env = make_binpack_env(task, BinCfg(), num_envs=1, num_objects=2)
  return folder, env, LocalEnvs(env).spec


def test_the_objects_come_from_the_folders_meshes(mesh_scene):
  """World 0's slot k holds mesh k of the folder (sorted by name): its geoms use that file's meshes."""
  import mujoco

  from disagg.tasks.grasp.binpack import slot_name

  _, env, _ = mesh_scene
  m = env.sim.mj_model
  dataid = env.sim.model.geom_dataid[0].cpu()  # [geoms] world 0's mesh of each geom
  for k, (stem, vertices) in enumerate((("cube", 8), ("tetra", 4))):
    geoms = [i for i in range(m.ngeom) if m.geom(i).name.startswith(f"{slot_name(k)}/")
             and m.geom_type[i] == mujoco.mjtGeom.mjGEOM_MESH]
    meshes = [int(dataid[i]) for i in geoms]
    assert {m.mesh(j).name for j in meshes} == {f"{slot_name(k)}/{stem}/{stem}_visual", f"{slot_name(k)}/{stem}/{stem}_c0"}
    assert all(m.mesh_vertnum[j] == vertices for j in meshes)


@pytest.fixture(scope="module")
def student_run(mesh_scene, tmp_path_factory):
  """`disagg binpack` of a stereo student on the folder's 2 objects, 1 world, 2 attempts, short timings; its aux
  head's real output with the height replaced: LOW until the policy has run one attempt (its state starts went
  false once), then HIGH, so the first attempt times out and the second hands over at its first step."""
  from disagg.rl.student import Student

  folder, _, spec = mesh_scene
  root = tmp_path_factory.mktemp("student")
  save_student(root / "student.pt", spec)
  real, seen = Student.deploy_step, {"ran": False, "aux": []}

  def deploy_step(self, obs, state, starts):
    mean, state, extras = real(self, obs, state, starts)
    aux = extras["object_pos"].clone()
    seen["aux"].append(aux)
    seen["ran"] |= not bool(starts.all())
    aux[:, 2] = HIGH if seen["ran"] and bool(starts.all()) else LOW
    return mean, state, {"object_pos": aux}

  patch = pytest.MonkeyPatch()
  patch.setattr(Student, "deploy_step", deploy_step)
  try:
    code = main(["binpack", "--task", STEREO, "--device", "cpu", "--checkpoint", str(root / "student.pt"),
                 "--objects-dir", str(folder), "--objects", "2", "--num-envs", "1", "--attempts", "2",
                 "--machine.attempt-s", "0.05", "--machine.settle-s", "0.1", "--machine.motion-timeout-s", "0.15",
                 "--machine.release-s", "0.05", "--out", str(root / "out")])
  finally:
    patch.undo()
  return code, json.loads((root / "out" / "results.json").read_text()), seen


def test_a_students_aux_head_hands_over_and_a_low_one_times_out(student_run):
  code, results, seen = student_run
  assert code == 0 and results["source"].startswith("student ")
  assert all(a.shape == (1, 3) and torch.isfinite(a).all() for a in seen["aux"])  # the head's real output
  phases = [p for _, p in results["phase_log_world0"]]
  # the objects lie on the table (~0.28 m): only the aux head's HIGH starts the carry
  assert phases == ["return", "policy", "return", "policy", "carry", "release", "return", "done"], phases
  outcomes = [a["outcome"] for a in results["attempt_log"]]
  assert outcomes == ["not_grasped", "dropped_on_carry"], outcomes  # nothing was in the hand when it opened
  assert {row["object"] for row in results["per_object"]} <= {0, 1}  # the folder's two meshes


@pytest.mark.parametrize("make, message", [
  (lambda d: d / "missing", "--objects-dir {}: not a folder"),
  (lambda d: d, "--objects-dir {}: holds no .obj/.stl meshes"),
])
def test_a_missing_or_empty_objects_dir_is_refused_by_name(tmp_path, capsys, make, message):
  folder = make(tmp_path)
  out = tmp_path / "binpack"
  assert main(["binpack", *SMALL, "--actions", "oracle", "--objects-dir", str(folder), "--out", str(out)]) == 2
  assert message.format(folder) in capsys.readouterr().err
  assert not out.exists()
