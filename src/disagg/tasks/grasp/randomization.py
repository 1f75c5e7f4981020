"""Domain randomization: every range in one structure, as mjlab event terms.

`RandomizationCfg.initial` is what an episode sees from the start; `terminal` is the widest an automatic
domain randomization curriculum may take it to (`ranges_at(alpha)` interpolates, alpha in [0, 1]).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

from mjlab.envs import mdp as mjlab_mdp
from mjlab.envs.mdp import dr
from mjlab.managers.event_manager import EventTermCfg
from mjlab.managers.scene_entity_config import SceneEntityCfg

from disagg.tasks.grasp import mdp

Range = tuple[float, float]


@dataclass
class RandRanges:
  """One setting of every randomized quantity; (lo, hi) pairs, sampled uniformly."""

  friction_scale: Range = (0.9, 1.1)
  """Scale of the sliding friction of every robot, object and table geom."""
  object_mass_scale: Range = (0.9, 1.1)
  """Scale of the object's mass and inertia (uniform density change)."""
  joint_stiffness_scale: Range = (0.95, 1.05)
  """Scale of every joint's PD stiffness."""
  joint_damping_scale: Range = (0.9, 1.1)
  """Scale of every joint's PD damping."""
  joint_friction: Range = (0.0, 0.01)
  """Joint friction loss [Nm]."""
  spawn_x: Range = (-0.05, 0.05)
  """Object spawn offset along x from the table centre [m]."""
  spawn_y: Range = (-0.05, 0.05)
  """Object spawn offset along y from the table centre [m]."""
  spawn_rotation: float = math.pi
  """Largest object spawn rotation about each axis [rad]."""
  joint_pos_noise: float = 0.005
  """Uniform noise half-width on observed joint positions [rad]."""
  joint_vel_noise: float = 0.05
  """Uniform noise half-width on observed joint velocities [rad/s]."""
  wrench_force: Range = (-1.0, 1.0)
  """Random force per axis on the object near the hand [N]."""
  wrench_torque: Range = (-0.05, 0.05)
  """Random torque per axis on the object near the hand [Nm]."""


def _terminal() -> RandRanges:
  return RandRanges(friction_scale=(0.5, 1.5), object_mass_scale=(0.5, 2.0), joint_stiffness_scale=(0.8, 1.2),
                    joint_damping_scale=(0.7, 1.3), joint_friction=(0.0, 0.05), spawn_x=(-0.1, 0.1),
                    spawn_y=(-0.15, 0.15), joint_pos_noise=0.02, joint_vel_noise=0.2,
                    wrench_force=(-3.0, 3.0), wrench_torque=(-0.2, 0.2))


@dataclass
class RandomizationCfg:
  """Initial and terminal randomization, plus the knobs that do not widen."""

  initial: RandRanges = field(default_factory=RandRanges)
  """Ranges at the start of training (ADR progress 0)."""
  terminal: RandRanges = field(default_factory=_terminal)
  """Ranges at full ADR progress (1)."""
  wrench_radius: float = 0.12
  """The wrench acts while the object is this close to the palm [m]."""
  wrench_interval_s: Range = (0.5, 1.5)
  """Time between wrench resamples [s]."""
  enabled: bool = True
  """False: every randomization off (nominal physics, no noise, no wrench, fixed spawn)."""

  def ranges_at(self, alpha: float) -> RandRanges:
    """Linear interpolation between `initial` (alpha 0) and `terminal` (alpha 1)."""
    if not 0.0 <= alpha <= 1.0:
      raise ValueError(f"ADR progress {alpha}: must lie in [0, 1]")
    out = {}
    for f in fields(RandRanges):
      a, b = getattr(self.initial, f.name), getattr(self.terminal, f.name)
      if isinstance(a, tuple):
        out[f.name] = tuple(x + alpha * (y - x) for x, y in zip(a, b))
      else:
        out[f.name] = a + alpha * (b - a)
    return RandRanges(**out)


def nominal() -> RandRanges:
  """No randomization: unit scales, zero noise and wrench, spawn at the centre."""
  return RandRanges(friction_scale=(1.0, 1.0), object_mass_scale=(1.0, 1.0), joint_stiffness_scale=(1.0, 1.0),
                    joint_damping_scale=(1.0, 1.0), joint_friction=(0.0, 0.0), spawn_x=(0.0, 0.0),
                    spawn_y=(0.0, 0.0), spawn_rotation=0.0, joint_pos_noise=0.0, joint_vel_noise=0.0,
                    wrench_force=(0.0, 0.0), wrench_torque=(0.0, 0.0))


def randomization_events(r: RandRanges, cfg: RandomizationCfg, spawn_center: tuple[float, float, float],
                         camera_jitter: tuple[float, float], camera_names: tuple[str, ...],
                         camera_entity: str) -> dict[str, EventTermCfg]:
  """Reset-time events: the object's spawn pose, physics randomization, camera jitter; the wrench."""
  obj = SceneEntityCfg("object")
  cx, cy, cz = spawn_center
  rot = (-r.spawn_rotation, r.spawn_rotation)
  events = {
    "reset_robot": EventTermCfg(func=mjlab_mdp.reset_joints_by_offset, mode="reset",
                                params={"position_range": (0.0, 0.0), "velocity_range": (0.0, 0.0),
                                        "asset_cfg": SceneEntityCfg("robot", joint_names=(".*",))}),
    "reset_object": EventTermCfg(
      func=mjlab_mdp.reset_root_state_uniform, mode="reset",
      params={"pose_range": {"x": (cx + r.spawn_x[0], cx + r.spawn_x[1]),
                             "y": (cy + r.spawn_y[0], cy + r.spawn_y[1]), "z": (cz, cz),
                             "roll": rot, "pitch": rot, "yaw": rot},
              "velocity_range": {}, "asset_cfg": obj}),
    "friction": EventTermCfg(func=dr.geom_friction, mode="reset",
                             params={"ranges": r.friction_scale, "operation": "scale",
                                     "asset_cfg": SceneEntityCfg("robot", geom_names=(".*",))}),
    "object_friction": EventTermCfg(func=dr.geom_friction, mode="reset",
                                    params={"ranges": r.friction_scale, "operation": "scale",
                                            "asset_cfg": SceneEntityCfg("object", geom_names=(".*",))}),
    "object_mass": EventTermCfg(
      func=dr.pseudo_inertia, mode="reset",
      params={"alpha_range": tuple(0.5 * math.log(s) for s in r.object_mass_scale),
              "asset_cfg": SceneEntityCfg("object", body_names=(".*",))}),
    "pd_gains": EventTermCfg(func=dr.pd_gains, mode="reset",
                             params={"kp_range": r.joint_stiffness_scale, "kd_range": r.joint_damping_scale,
                                     "operation": "scale", "asset_cfg": SceneEntityCfg("robot", actuator_names=(".*",))}),
    "joint_friction": EventTermCfg(func=dr.joint_friction, mode="reset",
                                   params={"ranges": r.joint_friction, "operation": "abs",
                                           "asset_cfg": SceneEntityCfg("robot", joint_names=(".*",))}),
  }
  if camera_names:
    pos_jitter, rot_jitter = camera_jitter
    cams = SceneEntityCfg(camera_entity, camera_names=camera_names)
    events["camera_pos"] = EventTermCfg(func=dr.cam_pos, mode="reset", params={
      "ranges": (-pos_jitter, pos_jitter), "operation": "add", "asset_cfg": cams, "shared_random": True})
    events["camera_rot"] = EventTermCfg(func=dr.cam_quat, mode="reset", params={
      "roll_range": (-rot_jitter, rot_jitter), "pitch_range": (-rot_jitter, rot_jitter),
      "yaw_range": (-rot_jitter, rot_jitter), "asset_cfg": cams})
  if any(r.wrench_force) or any(r.wrench_torque):
    events["wrench"] = EventTermCfg(func=mdp.wrench_near_hand, mode="interval",
                                    interval_range_s=cfg.wrench_interval_s,
                                    params={"radius": cfg.wrench_radius, "force": r.wrench_force,
                                            "torque": r.wrench_torque})
  return events
