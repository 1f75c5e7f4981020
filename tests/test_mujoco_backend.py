"""`--env.backend mujoco`: the grasp task on classic MuJoCo (mjbatch), checked against MuJoCo Warp: the fields
the task touches are kept, the same steps from the same state, MuJoCo's Jacobian, randomization reaching the
C engine, bad worlds reset alone, the scripted grasp, refusals by name."""

import collections

import mujoco
import numpy as np
import pytest
import torch

from disagg.tasks import make_env, task_cfg

STATE, DEPTH = "Disagg-Grasp-KukaAllegro-State", "Disagg-Grasp-KukaAllegro-Depth"


def _env(backend: str, num_envs: int = 4, objects: int = 4, seed: int = 1, **overrides):
  cfg = task_cfg(STATE)
  cfg.backend, cfg.backend_threads, cfg.objects.num_objects = backend, 1, objects
  for name, value in overrides.items():
    setattr(cfg, name, value)
  return make_env(STATE, num_envs, cfg=cfg, seed=seed), cfg


@pytest.fixture(scope="module")
def classic():
  """A classic-MuJoCo State env of 4 worlds holding 4 different objects (shared; tests reset it)."""
  return _env("mujoco")


def test_every_data_field_the_task_touches_is_kept(monkeypatch):
  """Record each field a MuJoCo Warp env's code reads over resets, full ADR, demo starts and the scripted
  grasp: all of them must be among the fields the classic backend keeps. Then reading another one on the
  classic backend is an error that names it."""
  from mjlab.sim import sim_data

  from disagg.sim.mujoco_batch import DATA_FIELDS
  from disagg.tasks.grasp.oracle import GraspOracle

  seen = collections.defaultdict(set)
  original = sim_data.WarpBridge.__getattr__

  def recording(self, name):
    seen[type(self._struct).__name__].add(name)
    return original(self, name)

  monkeypatch.setattr(sim_data.WarpBridge, "__getattr__", recording)
  env, cfg = _env("warp", objects=1, episode_length_s=0.5, demo_starts="examples/demo_starts/cuboid.pt")
  env.set_curriculum_level(0, 10)
  env.set_adr_level(10, 10)
  env.reset()
  oracle = GraspOracle(env, cfg.table.goal)
  from disagg.envs import LocalEnvs
  envs = LocalEnvs(env)
  for t in range(40):
    envs.step(oracle() if t % 2 else torch.rand(4, 11) * 2 - 1)
  monkeypatch.undo()
  assert {"qpos", "xfrc_applied", "site_xpos"} <= seen["Data"]  # the recording saw the task's reads
  assert seen["Data"] - {"nworld"} <= set(DATA_FIELDS), seen["Data"] - set(DATA_FIELDS)
  classic, _ = _env("mujoco", num_envs=2, objects=1)
  with pytest.raises(AttributeError, match="sim.data.qfrc_bias: not kept by --env.backend mujoco"):
    classic.sim.data.qfrc_bias


def test_the_same_free_space_steps_as_warp_from_the_same_state(classic):
  """Same seed, so the same start; the same actions lift the palm away from the object for 80 steps: the
  arm and hand follow MuJoCo Warp within 1e-4 rad (float32 against float64), while the object resting on
  the table (soft contacts: the engines' contact points differ) stays within 3 mm. The four worlds hold four
  objects: without the variants' hulls and body boxes (`sim/variants.py`) the tall one sank 15 mm."""
  warp, _ = _env("warp")
  env, _ = classic
  env.reset()
  warp.reset()
  assert torch.equal(warp.sim.data.qpos, env.sim.data.qpos)
  start = env.sim.data.site_xpos.clone()
  g = torch.Generator().manual_seed(0)
  for _ in range(80):
    action = (torch.rand(4, 11, generator=g) * 2 - 1) * 0.5
    action[:, 2] = 0.8  # palm up
    warp.step(action)
    env.step(action)
  moved = (env.sim.data.site_xpos - start).norm(dim=-1).max()
  assert moved > 0.03, "the hand moved through free space"
  dq = (warp.sim.data.qpos - env.sim.data.qpos).abs()
  assert dq[:, :23].max() < 1e-4, dq[:, :23].max()
  assert dq[:, 23:26].max() < 3e-3, dq[:, 23:26].max()


def test_the_ik_jacobian_is_mujocos(classic):
  env, _ = classic
  env.reset()
  for _ in range(3):
    env.step(torch.rand(4, 11) * 2 - 1)
  sim, model = env.sim, env.sim.mj_model
  sim.forward()
  body = model.body("robot/hand_palm").id
  point = sim.data.xpos[:, body] + 0.05
  jacp, jacr = torch.zeros(4, 3, model.nv), torch.zeros(4, 3, model.nv)
  sim.jac(jacp, jacr, point, body)
  data = mujoco.MjData(model)
  for w in range(4):
    data.qpos[:] = sim.data.qpos[w].double().numpy()
    mujoco.mj_forward(model, data)
    ref_p, ref_r = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    mujoco.mj_jac(model, data, ref_p, ref_r, point[w].double().numpy(), body)
    np.testing.assert_allclose(jacp[w].numpy(), ref_p, atol=1e-5)
    np.testing.assert_allclose(jacr[w].numpy(), ref_r, atol=1e-5)
  assert jacp.abs().max() > 0.1


def test_randomization_reaches_the_c_engine(classic):
  """At full ADR each world's masses, frictions and gains differ; mjbatch's per-world model holds what the
  randomization wrote, and set_const ran per world (the object's subtree mass is its own mass)."""
  env, _ = classic
  env.set_adr_level(10, 10)
  env.reset()
  sim = env.sim
  obj = sim.mj_model.body("object/object").id
  mass = sim.model.body_mass[:, obj]
  assert mass.unique().numel() == 4
  np.testing.assert_array_equal(sim.batch.expand("body_mass", np.float32)[:, obj], mass.numpy())
  np.testing.assert_allclose(sim.model.body_subtreemass[:, obj].numpy(), mass.numpy(), rtol=1e-6)
  assert sim.model.geom_friction[:, :, 0].std(0).max() > 0
  env.set_adr_level(0, 10)


def test_a_world_that_blows_up_is_reset_alone_and_counted(classic):
  from disagg.envs import LocalEnvs

  env, _ = classic
  envs = LocalEnvs(env)
  envs.step(torch.zeros(4, 11))
  others = env.sim.data.qpos[[0, 1, 3]].clone()
  env.sim.data.qvel[2, 0] = float("nan")  # MuJoCo warns (bad qvel) and resets that world's data itself
  batch = envs.step(torch.zeros(4, 11))
  assert batch.bad_world.tolist() == [False, False, True, False]
  assert not bool(batch.overflow_world.any())
  assert torch.isfinite(env.sim.data.qpos).all()
  assert (env.sim.data.qpos[[0, 1, 3]] - others).abs().max() < 0.05  # the others stepped on
  assert not bool(envs.step(torch.zeros(4, 11)).bad_world.any())


def test_the_scripted_grasp_lifts_on_classic_mujoco():
  """The scripted grasp at the initial ranges on the first 8 objects lifts most of them 30 cm or more (6 of
  8 measured on classic MuJoCo, 7 on MuJoCo Warp); the held-success figure over the whole set, 140 objects
  on each backend, is `benchmarks/grasp_oracle.py --backend mujoco`'s."""
  from disagg.tasks.grasp.oracle import GraspOracle

  env, cfg = _env("mujoco", num_envs=8, objects=8, seed=0)
  env.reset()
  oracle = GraspOracle(env, cfg.table.goal)
  obj = env.scene["object"].data
  start = obj.root_link_pos_w[:, 2].clone()
  top = start.clone()
  for _ in range(round(7.0 / env.step_dt)):
    env.step(oracle())
    top = torch.maximum(top, obj.root_link_pos_w[:, 2])
  assert int(((top - start) > 0.3).sum()) >= 5, top - start


@pytest.mark.parametrize("change, message", [
  ({"kind": "depth"}, "--env.backend mujoco: the depth task renders cameras"),
  ({"viewer_camera": True}, "renders cameras \\(viewer\\)"),
  ({"backend": "bullet"}, "--env.backend 'bullet': must be one of warp, mujoco"),
  ({"backend_threads": -1}, "--env.backend-threads -1: must be >= 1"),
])
def test_what_the_backend_cannot_run_is_refused_by_name(change, message):
  from dataclasses import replace

  with pytest.raises(ValueError, match=message):
    cfg = replace(task_cfg(STATE), **{"backend": "mujoco", **change})
    make_env(STATE if cfg.kind == "state" else DEPTH, 2, cfg=cfg)


def test_a_cuda_device_is_refused_before_anything_is_built():
  cfg = task_cfg(STATE)
  cfg.backend = "mujoco"
  with pytest.raises(ValueError, match="--env.backend mujoco on device 'cuda': classic MuJoCo steps on the CPU"):
    make_env(STATE, 2, device="cuda", cfg=cfg)


def test_a_policy_trained_on_classic_mujoco_sims_evaluates_on_either_backend(tmp_path, capsys):
  """`disagg train --sims 1 --env.backend mujoco`: a sim rank on classic MuJoCo feeds the learner; its
  checkpoint then runs `disagg eval` on MuJoCo Warp and on classic MuJoCo (the backend is the command's)."""
  import json

  from disagg.cli import main

  small = ["--learner.model.actor-rnn-hidden", "0", "--learner.model.critic-rnn-hidden", "0",
           "--learner.model.actor-mlp", "32", "--learner.model.critic-mlp", "32",
           "--learner.ppo.epochs", "1", "--learner.ppo.num-minibatches", "1"]
  log = tmp_path / "run"
  assert main(["train", "--task", STATE, "--num-envs", "4", "--iterations", "1", "--device", "cpu", "--sims", "1",
               "--env.backend", "mujoco", "--env.objects.num-objects", "2", "--env.episode-length-s", "1",
               "--log-dir", str(log), *small]) == 0
  assert "rank   1  sim" in capsys.readouterr().out
  assert torch.load(log / "last.pt", weights_only=False)["task_cfg"]["backend"] == "mujoco"
  for backend in ("warp", "mujoco"):
    out = tmp_path / backend
    assert main(["eval", "--checkpoint", str(log / "last.pt"), "--num-envs", "2", "--episodes", "2", "--device",
                 "cpu", "--env.backend", backend, "--out", str(out)]) == 0
    results = json.loads((out / "results.json").read_text())
    assert results["backend"] == backend and results["episodes"] == 2
  assert (tmp_path / "warp" / "frames.png").exists() and not (tmp_path / "mujoco" / "frames.png").exists()


def test_both_backends_have_every_member_an_env_uses():
  from disagg.sim.backends import SimulationBackend, backend_class

  members = [name for name in dir(SimulationBackend) if not name.startswith("_")]
  members += list(SimulationBackend.__annotations__)
  assert {"data", "model", "step", "reset", "expand_model_fields", "num_envs"} <= set(members)
  env, _ = _env("mujoco", num_envs=2, objects=1)
  warp, _ = _env("warp", num_envs=2, objects=1)
  for sim in (env.sim, warp.sim):
    missing = [name for name in members if not hasattr(sim, name)]
    assert not missing, (type(sim).__name__, missing)
  assert backend_class("warp") is type(warp.sim) and backend_class("mujoco") is type(env.sim)
  with pytest.raises(ValueError, match="--env.backend 'ode': must be one of warp, mujoco"):
    backend_class("ode")
