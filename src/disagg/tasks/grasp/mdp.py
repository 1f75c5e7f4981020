"""Observation, reward, termination and event terms of the grasp-and-lift task (DextrAH-G).

Positions are in each env's frame (world minus env origin). The object is entity "object", the robot
"robot"; the goal is a fixed point above the table.
"""

from __future__ import annotations

import weakref

import torch
from mjlab.utils.lab_api.math import sample_uniform

from disagg.tasks.grasp.cameras import DepthNoiseCfg, corrupt_depth, metres_to_millimetres
from disagg.tasks.grasp.robot import FINGERTIP_BODIES, HAND_JOINTS, PALM_BODY


def _robot(env):
  return env.scene["robot"]


def _object(env):
  return env.scene["object"]


_HAND_IDS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _hand_ids(env) -> torch.Tensor:
  """Palm then fingertip body indices of the robot, resolved once per env."""
  ids = _HAND_IDS.get(env)
  if ids is None:
    found, _ = _robot(env).find_bodies((PALM_BODY, *FINGERTIP_BODIES), preserve_order=True)
    ids = _HAND_IDS[env] = torch.tensor(found, device=env.device, dtype=torch.long)
  return ids


def hand_points(env) -> torch.Tensor:
  """[N, 5, 3] palm then fingertip positions, env frame."""
  pos = _robot(env).data.body_link_pos_w[:, _hand_ids(env)]
  return pos - env.scene.env_origins.unsqueeze(1)


def object_pos(env) -> torch.Tensor:
  """[N, 3] object position, env frame."""
  return _object(env).data.root_link_pos_w - env.scene.env_origins


def goal_pos(env, goal: tuple[float, float, float]) -> torch.Tensor:
  """[N, 3] the fixed goal, env frame."""
  return torch.tensor(goal, device=env.device).expand(env.num_envs, 3)


# Observations: proprio.


def joint_pos(env) -> torch.Tensor:
  return _robot(env).data.joint_pos


def joint_vel(env) -> torch.Tensor:
  return _robot(env).data.joint_vel


def hand_points_flat(env) -> torch.Tensor:
  """[N, 15] palm and fingertip positions."""
  return hand_points(env).flatten(1)


# Observations: privileged.


def object_pose_vel(env) -> torch.Tensor:
  """[N, 13] object position, quaternion (w, x, y, z), linear and angular velocity."""
  data = _object(env).data
  return torch.cat([object_pos(env), data.root_link_quat_w, data.root_link_lin_vel_w,
                    data.root_link_ang_vel_w], dim=-1)


def object_identity(env, num_objects: int, sizes: tuple[float, ...]) -> torch.Tensor:
  """[N, 2] object index / num_objects and its largest extent [m] (worlds take objects round-robin)."""
  index = torch.arange(env.num_envs, device=env.device) % num_objects
  size = torch.tensor(sizes, device=env.device)[index]
  return torch.stack([index.float() / num_objects, size], dim=-1)


def fingertip_forces(env, sensor_name: str) -> torch.Tensor:
  """[N, 12] net contact force on each fingertip, world frame."""
  return env.scene[sensor_name].data.force.flatten(1)


def joint_torques(env) -> torch.Tensor:
  """[N, 23] actuator torques."""
  return _robot(env).data.actuator_force


# Observations: images.


def depth_mm(env, sensor_name: str, near: float, far: float, noise: DepthNoiseCfg) -> torch.Tensor:
  """[N, 1, H, W] uint16 millimetres from a depth camera, with optional DextrAH corruptions."""
  depth = env.scene[sensor_name].data.depth.permute(0, 3, 1, 2)  # [N, 1, H, W] float32 metres
  if noise.enabled:
    miss = ~torch.isfinite(depth) | (depth <= 0)
    depth = corrupt_depth(torch.where(miss, torch.full_like(depth, far), depth), noise, near, far)
  return metres_to_millimetres(depth, near, far)


def stereo_rgb(env, sensor_names: tuple[str, str]) -> torch.Tensor:
  """[N, 2, 3, H, W] uint8 left and right images."""
  return torch.stack([env.scene[name].data.rgb.permute(0, 3, 1, 2) for name in sensor_names], dim=1)


# Rewards (DextrAH-G).


def _hand_distance(env) -> torch.Tensor:
  """[N] largest palm/fingertip distance to the object."""
  return (hand_points(env) - object_pos(env).unsqueeze(1)).norm(dim=-1).amax(dim=-1)


def _goal_distance(env, goal) -> torch.Tensor:
  return (object_pos(env) - goal_pos(env, goal)).norm(dim=-1)


def reach(env, scale: float) -> torch.Tensor:
  """exp(-scale * d_hand)."""
  return torch.exp(-scale * _hand_distance(env))


def object_to_goal(env, goal: tuple[float, float, float], scale: float) -> torch.Tensor:
  """exp(-scale * d_goal)."""
  return torch.exp(-scale * _goal_distance(env, goal))


def lift(env, goal: tuple[float, float, float], scale: float) -> torch.Tensor:
  """exp(-scale * |z_goal - z_obj|)."""
  return torch.exp(-scale * (goal[2] - object_pos(env)[:, 2]).abs())


class finger_curl:
  """Squared deviation of the finger joints from an open-hand posture (a regularizer; negative weight)."""

  def __init__(self, cfg, env) -> None:
    del cfg
    ids, _ = _robot(env).find_joints(HAND_JOINTS, preserve_order=True)
    self.ids = torch.tensor(ids, device=env.device, dtype=torch.long)
    self.open_pos = _robot(env).data.default_joint_pos[:, self.ids].clone()

  def __call__(self, env) -> torch.Tensor:
    return (_robot(env).data.joint_pos[:, self.ids] - self.open_pos).square().sum(dim=-1)


def action_l2(env) -> torch.Tensor:
  """Squared norm of the current action (a penalty; negative weight)."""
  return env.action_manager.action.square().sum(dim=-1)


def success(env, goal: tuple[float, float, float], threshold: float) -> torch.Tensor:
  """1 where the object is within `threshold` of the goal."""
  return (_goal_distance(env, goal) < threshold).float()


# Terminations.


def object_out_of_workspace(env, lo: tuple[float, float, float], hi: tuple[float, float, float]) -> torch.Tensor:
  """The object left the workspace box (fell off the table, or flew away)."""
  pos = object_pos(env)
  lo_t = torch.tensor(lo, device=env.device)
  hi_t = torch.tensor(hi, device=env.device)
  return ((pos < lo_t) | (pos > hi_t)).any(dim=-1)


# Events.


def wrench_near_hand(env, env_ids, radius: float, force: tuple[float, float],
                     torque: tuple[float, float]) -> None:
  """A random force and torque on the object while it is within `radius` of the palm (DextrAH)."""
  if env_ids is None:
    env_ids = torch.arange(env.num_envs, device=env.device)
  near = (hand_points(env)[env_ids, 0] - object_pos(env)[env_ids]).norm(dim=-1) < radius
  shape = (len(env_ids), 1, 3)
  forces = sample_uniform(*force, shape, env.device) * near.view(-1, 1, 1)
  torques = sample_uniform(*torque, shape, env.device) * near.view(-1, 1, 1)
  _object(env).write_external_wrench_to_sim(forces, torques, env_ids=env_ids, body_ids=[0])
