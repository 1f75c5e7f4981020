"""The grasp task as users train it (domain randomization on): what each event claims, read back from
the model; the disturbance; the teacher's object view; resets at the right step; objects across sims."""

import math

import numpy as np
import pytest
import torch

from disagg.tasks import make_env, task_cfg
from disagg.tasks.grasp import mdp
from disagg.tasks.grasp.env_cfg import make_env_cfg
from disagg.tasks.grasp.objects import ObjectsCfg, procedural_objects
from disagg.tasks.grasp.robot import ARM_JOINTS, HAND_JOINTS

STATE = "Disagg-Grasp-KukaAllegro-State"
NUM_ENVS = 4
OFFSET = 137
"""The fixture's worlds are envs 137..140 of a run: they hold objects 137, 138, 139 and 0."""
EPISODE_S = 1.0
HOLD_S = 0.1


def _cfg():
  cfg = task_cfg(STATE)
  cfg.randomization.initial = cfg.randomization.terminal  # the widest ranges: every event acts visibly
  cfg.episode_length_s = EPISODE_S
  cfg.rewards.hold_s = HOLD_S
  return cfg


@pytest.fixture(scope="module")
def env():
  return make_env(STATE, NUM_ENVS, cfg=_cfg(), seed=0, env_offset=OFFSET)


def _zero(env):
  return torch.zeros(env.num_envs, env.action_manager.total_action_dim)


def _object_geoms(env):
  return env.scene["object"].indexing.geom_ids


def _object_body(env):
  return int(env.scene["object"].indexing.body_ids[0])


def _default(env, field: str) -> torch.Tensor:
  """[N, ...] the model's value of `field` before randomization, in every world."""
  value = env.sim.get_default_field(field)
  return value if field in env.sim.per_world_default_fields else value.expand(env.num_envs, *value.shape)


def test_reset_randomizes_friction_mass_gains_spawn_and_joints(env):
  env.reset()
  r, model = _cfg().randomization.terminal, env.sim.model
  geom, body = _object_geoms(env)[0], _object_body(env)
  ctrl = env.scene["robot"].actuators[0].global_ctrl_ids[0]
  friction = model.geom_friction[:, geom, 0] / _default(env, "geom_friction")[:, geom, 0]
  mass = model.body_mass[:, body] / _default(env, "body_mass")[:, body]
  kp = model.actuator_gainprm[:, ctrl, 0] / _default(env, "actuator_gainprm")[:, ctrl, 0]
  for name, values, (lo, hi) in (("friction", friction, r.friction_scale), ("mass", mass, r.object_mass_scale),
                                 ("kp", kp, r.joint_stiffness_scale)):
    assert ((values >= lo - 1e-5) & (values <= hi + 1e-5)).all(), name
    assert values.std() > 0.01, f"{name} should differ between worlds"
  table = _cfg().table
  xy = mdp.object_pos(env)[:, :2]
  assert (xy[:, 0] - table.center[0]).abs().max() <= r.spawn_x[1] + 1e-5
  assert (xy[:, 1] - table.center[1]).abs().max() <= r.spawn_y[1] + 1e-5
  assert xy.std(dim=0).min() > 1e-3, "spawn positions should differ between worlds"
  robot = env.scene["robot"]
  offset = robot.data.joint_pos - robot.data.default_joint_pos
  assert offset.abs().max() <= r.joint_pos_reset + 1e-5 and offset.abs().max() > 0.1 * r.joint_pos_reset
  kd = model.actuator_biasprm[:, ctrl, 2] / _default(env, "actuator_biasprm")[:, ctrl, 2]
  assert ((kd >= r.joint_damping_scale[0] - 1e-5) & (kd <= r.joint_damping_scale[1] + 1e-5)).all()
  assert kd.std() > 0.01 and not torch.allclose(kd, kp), "damping is drawn on its own"
  for joints, (lo, hi) in ((HAND_JOINTS, r.joint_friction), (ARM_JOINTS, r.arm_joint_friction)):
    dofs = robot.indexing.joint_v_adr[robot.find_joints(joints, preserve_order=True)[0]]
    friction = model.dof_frictionloss[:, dofs]
    assert ((friction >= lo - 1e-6) & (friction <= hi + 1e-6)).all() and friction.std() > 0.1 * (hi - lo) / 4
  from scipy.spatial.transform import Rotation
  w, x, y, z = env.scene["object"].data.root_link_quat_w.T.cpu().numpy()  # the spawn pose, before any step
  turn = Rotation.from_quat(np.stack([x, y, z, w], 1))
  # R = Ry(pitch) Rx(roll): the body's x axis stays in the world's x-z plane (DextrAH: no turn about z)
  assert np.abs(turn.as_matrix()[:, 1, 0]).max() < 1e-4
  assert turn.magnitude().max() > 0.3 and turn.magnitude().std() > 0.05, "spawn rotations differ between worlds"


def test_the_actor_reads_joints_with_a_per_episode_bias_and_per_step_noise(env):
  obs, _ = env.reset()
  term = env.observation_manager.get_term_cfg("proprio", "joint_pos").func
  r = _cfg().randomization.terminal
  exact = env.scene["robot"].data.joint_pos
  seen = []
  for _ in range(2):
    error = obs["proprio"][:, :23] - exact  # [N, 23]
    assert ((error - term.offset).abs() <= term.width + 1e-6).all(), "noise within the episode's width"
    seen.append(error)
    obs, *_ = env.step(_zero(env))
    exact = env.scene["robot"].data.joint_pos
  assert (term.width > 0).all() and (term.width <= r.joint_pos_noise).all()
  assert (term.offset.abs() <= r.joint_pos_bias / 2).all() and term.offset.abs().max() > 0
  assert not torch.equal(seen[0], seen[1]), "the noise is drawn every step"
  assert torch.allclose(seen[0].mean(dim=1), term.offset.squeeze(-1), atol=r.joint_pos_noise / 2), "one bias per world"


def test_resets_at_the_terminal_ranges_never_start_the_robot_inside_the_table():
  num = 64
  env = make_env(STATE, num, cfg=_cfg(), seed=1)
  term = env.event_manager.get_term_cfg("reset_robot").func
  table = env.sim.mj_model.geom("table/table").id
  robot_geoms = env.scene["robot"].indexing.geom_ids.cpu()
  halved, lowest = 0.0, []
  for _ in range(2):
    env.reset()
    env.sim.forward()
    halved += float(term.bad_draws.sum())
    contact, n = env.sim.wp_data.contact, int(env.sim.wp_data.nacon.numpy()[0])
    pair, dist = torch.as_tensor(contact.geom.numpy()[:n]), torch.as_tensor(contact.dist.numpy()[:n])
    robot_table = ((pair == table).any(dim=1) & torch.isin(pair, robot_geoms).any(dim=1))
    assert not (robot_table & (dist < 0)).any(), "a robot geom starts inside the table"
    lowest.append((mdp.hand_points(env)[:, :, 2].amin() - _cfg().table.top).item())
    offset = env.scene["robot"].data.joint_pos - env.scene["robot"].data.default_joint_pos
    assert offset.abs().mean() > 0.25 * _cfg().randomization.terminal.joint_pos_reset, "offsets are kept"
  assert halved > 0, "at +-0.35 rad some draws reach the table: the check must have acted"
  assert min(lowest) > 0, lowest


def test_object_contacts_take_the_object_friction_not_the_larger_one(env):
  env.reset()
  geoms = _object_geoms(env)
  env.sim.model.geom_friction[0, geoms, 0] = 0.3  # below the table's and the fingers' 1.0
  for _ in range(10):
    env.step(_zero(env))
  contact = env.sim.wp_data.contact
  n = int(env.sim.wp_data.nacon.numpy()[0])
  pair = torch.as_tensor(contact.geom.numpy()[:n])
  world = torch.as_tensor(contact.worldid.numpy()[:n])
  friction = torch.as_tensor(contact.friction.numpy()[:n, 0])
  on_object = torch.isin(pair, geoms.cpu()).any(dim=1)
  mine = on_object & (world == 0)
  assert mine.any(), "the object should rest on the table"
  assert torch.allclose(friction[mine], torch.tensor(0.3))
  others = on_object & (world != 0)
  object_geom = torch.where(torch.isin(pair[:, 0], geoms.cpu()), pair[:, 0], pair[:, 1])
  expected = env.sim.model.geom_friction[world[others], object_geom[others], 0]
  assert torch.allclose(friction[others], expected.cpu())


def _wrench(env, radius: float, seed: int = 0) -> torch.Tensor:
  term = env.event_manager.get_term_cfg("wrench").func
  torch.manual_seed(seed)
  term.reset()
  term(env, None, max_accel=10.0, radius=radius, resample_s=1.0, torsional_radius=0.01)
  return env.sim.data.xfrc_applied[:, _object_body(env)].clone()  # [N, 6] force, torque


def test_wrench_acts_only_near_the_hand_scales_with_mass_and_stops_at_once(env):
  env.reset()
  body = _object_body(env)
  near = _wrench(env, radius=10.0)
  force = near[:, :3].norm(dim=-1)
  mass = env.sim.model.body_mass[:, body]
  assert (force > 0).all() and (force <= 10.0 * mass + 1e-6).all()
  assert torch.allclose(near[:, 3:].norm(dim=-1), 0.01 * force, rtol=1e-4)
  saved = env.sim.model.body_mass[:, body].clone()
  env.sim.model.body_mass[:, body] = 2 * saved
  heavier = _wrench(env, radius=10.0)
  env.sim.model.body_mass[:, body] = saved
  assert torch.allclose(heavier, 2 * near, rtol=1e-5)
  term = env.event_manager.get_term_cfg("wrench").func
  distance = (mdp.hand_points(env) - mdp.object_pos(env).unsqueeze(1)).norm(dim=-1).amax(dim=-1)
  term(env, None, max_accel=10.0, radius=float(distance.min()) * 0.5, resample_s=1.0, torsional_radius=0.01)
  assert (term.time_left > 0).all(), "the drawn force is still due to act for most of a second"
  assert (env.sim.data.xfrc_applied[:, body] == 0).all(), "once the hand is away the wrench is zero"
  assert (_wrench(env, radius=float(distance.min()) * 0.5) == 0).all()


def test_a_reset_clears_the_disturbance_before_the_next_episode_steps(env):
  env.reset()
  body, params = _object_body(env), env.event_manager.get_term_cfg("wrench").params
  saved = params["radius"]
  params["radius"] = 10.0  # every hand point counts as near: the wrench acts in every world
  try:
    env.step(_zero(env))
    assert (env.sim.data.xfrc_applied[:, body, :3].norm(dim=-1) > 0).all()
    _teleport(env, [1], (0.5, 0.0, 0.1))  # under the table top: world 1 ends this step and resets
    _, _, terminated, _, _ = env.step(_zero(env))
    assert terminated[1] and not terminated[[0, 2, 3]].any()
    wrench = env.sim.data.xfrc_applied[:, body]
    # mujoco_warp's reset_data zeroes a reset world's xfrc_applied (the term's own draw was written on the
    # terminal state, before the reset): the new episode's first physics steps feel no push
    assert (wrench[1] == 0).all(), "the new episode must start without the old episode's push"
    assert (wrench[[0, 2, 3], :3].norm(dim=-1) > 0).all()
  finally:
    params["radius"] = saved


def test_teacher_sees_a_noisy_object_pose_its_id_and_scale(env):
  env.reset()
  obs, *_ = env.step(_zero(env))
  view = obs["object"]
  num = len(procedural_objects(ObjectsCfg()))
  pose, onehot, scale = view[:, :7], view[:, 7:7 + num], view[:, 7 + num]
  error = (pose[:, :3] - mdp.object_pos(env)).abs()
  r = _cfg().randomization.terminal
  assert (error > 0).any() and (error <= r.object_pos_noise + r.object_pos_bias + 1e-5).all()
  assert torch.allclose(pose[:, 3:].norm(dim=-1), torch.ones(NUM_ENVS))
  assert onehot.argmax(dim=-1).tolist() == [137, 138, 139, 0] and (onehot.sum(dim=-1) == 1).all()
  sizes = torch.tensor([o.size for o in procedural_objects(ObjectsCfg())])
  assert torch.allclose(scale, sizes[[137, 138, 139, 0]])
  critic_pose = obs["privileged"][:, 46:49]
  assert torch.allclose(critic_pose, mdp.object_pos(env), atol=1e-6), "the critic's view is noiseless"


def test_worlds_hold_the_objects_of_their_global_index(env):
  objects = procedural_objects(ObjectsCfg())
  default_mass = _default(env, "body_mass")[:, _object_body(env)]
  expected = torch.tensor([500.0 * objects[k].collision[0].volume for k in (137, 138, 139, 0)])
  assert torch.allclose(default_mass.float(), expected.float(), rtol=1e-3)
  _, _, _, _, extras = env.step(_zero(env))
  assert extras["object_index"].tolist() == [137, 138, 139, 0]


def test_two_simulators_together_cover_every_object():
  cfg = task_cfg(STATE)
  cfg.objects = ObjectsCfg(num_objects=10)
  per_sim = 5
  held = set()
  for sim in range(2):
    entity = make_env_cfg(cfg, per_sim, env_offset=sim * per_sim).scene.entities["object"]
    held |= set(entity.assignment(per_sim))
  assert held == set(range(10))
  alone = make_env_cfg(cfg, per_sim).scene.entities["object"]
  assert set(alone.assignment(per_sim)) == set(range(5)), "a lone group of 5 holds only half the set"


PARKED = (0.3, 0.3, 0.5)
"""A point inside the workspace, far from the goal and from the hand at rest."""


def _teleport(env, ids: list[int], pos) -> None:
  pose = torch.zeros(len(ids), 13)
  pose[:, :3] = torch.tensor(pos) + env.scene.env_origins[ids]
  pose[:, 3] = 1.0
  env.scene["object"].write_root_state_to_sim(pose, env_ids=torch.tensor(ids))


def test_object_out_success_hold_and_time_out_reset_at_the_right_step(env):
  env.reset()
  goal = _cfg().table.goal
  hold_steps = round(HOLD_S / env.step_dt)
  for step in range(1, hold_steps + 1):
    _teleport(env, [0], PARKED)
    _teleport(env, [2], goal)
    if step == 2:
      _teleport(env, [1], (0.5, 0.0, 0.1))  # under the table top: out of the workspace
    _, _, terminated, truncated, extras = env.step(_zero(env))
    assert extras["success"][2], "the object at the goal is an instantaneous success"
    assert terminated[1] == (step == 2), step
    done = extras["episode"]["done"]
    assert done[2] == (step == hold_steps) and truncated[2] == (step == hold_steps), step
  episode = extras["episode"]
  assert episode["success"][2] and episode["length"][2] == hold_steps
  assert episode["time_to_success"][2] == pytest.approx(env.step_dt)
  assert not episode["success"][[0, 3]].any() and (episode["time_to_success"][[0, 3]] == -1).all()
  for step in range(hold_steps + 1, env.max_episode_length + 1):
    _teleport(env, [0], PARKED)
    _, _, terminated, truncated, extras = env.step(_zero(env))
    assert truncated[0] == (step == env.max_episode_length) and not terminated[0], step
  assert extras["episode"]["length"][0] == math.ceil(EPISODE_S / env.step_dt)
  assert not extras["episode"]["success"][0]


def test_bad_success_settings_are_refused():
  from disagg.tasks.grasp.env_cfg import RewardsCfg

  with pytest.raises(ValueError, match="--env.rewards.hold-s 0.0: must be > 0"):
    RewardsCfg(hold_s=0.0)
  with pytest.raises(ValueError, match="--env.rewards.success-threshold -0.1: must be > 0"):
    RewardsCfg(success_threshold=-0.1)
  with pytest.raises(ValueError, match="--env.rewards.goal-scale-start 0.0: must be > 0"):
    RewardsCfg(goal_scale_start=0.0)
  from disagg.tasks import task_cfg

  for flag, value in (("carry_assist_gain", -1.0), ("carry_assist_height", 0.0)):
    cfg = task_cfg("Disagg-Grasp-KukaAllegro-State")
    setattr(cfg, flag, value)
    with pytest.raises(ValueError, match=f"--env.{flag.replace('_', '-')} {value}: must be"):
      cfg.__post_init__()
