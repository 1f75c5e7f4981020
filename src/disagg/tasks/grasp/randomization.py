"""Domain randomization: every range in one structure, as mjlab event terms.

`RandomizationCfg.initial` is what an episode sees from the start; `terminal` is the widest an automatic
domain randomization curriculum may take it to (`ranges_at(alpha)` interpolates, alpha in [0, 1]).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace

from mjlab.envs import mdp as mjlab_mdp
from mjlab.envs.mdp import dr
from mjlab.managers.event_manager import EventTermCfg
from mjlab.managers.scene_entity_config import SceneEntityCfg

from disagg.tasks.grasp import mdp
from disagg.tasks.grasp.robot import ARM_JOINTS, HAND_JOINTS

Range = tuple[float, float]


@dataclass
class RandRanges:
  """One setting of every randomized quantity; (lo, hi) pairs are sampled uniformly, single floats are
  half-widths or largest values (0 turns that randomization off)."""

  friction_scale: Range = (0.9, 1.1)
  """Scale of the object's sliding friction: every contact of the object (table and fingers) uses it,
  since the object's geoms have the higher contact priority. The robot's geoms get the same scale.
  (MuJoCo has one coefficient; DextrAH's terminal range spans its dynamic 0.3-1.0 and static 0.5-1.2.)"""
  object_mass_scale: Range = (0.9, 1.1)
  """Scale of the object's mass and inertia (uniform density change)."""
  joint_stiffness_scale: Range = (0.95, 1.05)
  """Scale of every joint's PD stiffness."""
  joint_damping_scale: Range = (0.9, 1.1)
  """Scale of every joint's PD damping."""
  joint_friction: Range = (0.0, 0.01)
  """Finger joint friction loss [Nm] (DextrAH: its 0.01 default scaled by 0..5)."""
  arm_joint_friction: Range = (0.0, 0.0)
  """Arm joint friction loss [Nm] (DextrAH: its 1.0 default scaled by 0..5)."""
  spawn_x: Range = (-0.05, 0.05)
  """Object spawn offset along x from the table centre [m]."""
  spawn_y: Range = (-0.05, 0.05)
  """Object spawn offset along y from the table centre [m]."""
  spawn_rotation: float = math.pi
  """Largest object spawn rotation about the x and the y axis [rad] (DextrAH's: none about z)."""
  joint_pos_reset: float = 0.02
  """Half-width of the uniform offset of every joint from its home position at reset [rad]."""
  joint_vel_reset: float = 0.05
  """Half-width of the uniform joint velocity at reset [rad/s]."""
  joint_pos_noise: float = 0.005
  """Largest per-step noise half-width on observed joint positions [rad]: DextrAH's model, each episode
  draws its width from [0, this], then every step draws the noise from +-width."""
  joint_pos_bias: float = 0.0
  """Largest per-episode bias of observed joint positions [rad]: each episode draws a width from [0, this]
  and one offset from +-width/2, the same on every joint (DextrAH's)."""
  joint_vel_noise: float = 0.05
  """Largest per-step noise half-width on observed joint velocities [rad/s] (DextrAH's model, as above)."""
  joint_vel_bias: float = 0.0
  """Largest per-episode bias of observed joint velocities [rad/s] (as joint_pos_bias)."""
  object_pos_noise: float = 0.002
  """Per-step uniform noise half-width on the teacher's observed object position [m]."""
  object_pos_bias: float = 0.0
  """Half-width of a uniform per-episode offset of the teacher's observed object position [m]."""
  object_rot_noise: float = 0.01
  """Per-step uniform noise half-width on each component of the teacher's observed object quaternion."""
  object_rot_bias: float = 0.0
  """Half-width of a uniform per-episode offset of each component of that quaternion."""
  wrench_accel: float = 0.0
  """Largest acceleration of the random disturbance on the object near the hand [m/s^2]: the force is
  the object's mass times an acceleration drawn from [0, wrench_accel] in a random direction."""
  object_color: float = 0.0
  """RGB cameras only: each reset blends the object's colour toward a random one by this much, 0..1
  (1: any colour, DextrAH's random object tint)."""
  table_color: float = 0.0
  """RGB cameras only: the same for the table's colour, which also tints its texture (DextrAH: a random
  brown tint)."""
  table_texture: float = 0.0
  """RGB cameras only: probability that a reset gives the table top a texture drawn from
  `--env.camera.textures`; else it is plain (DextrAH: always one of its table textures)."""
  robot_color: float = 0.0
  """RGB cameras only: the same blend for the robot's materials (DextrAH varies only the arm's shading)."""
  light_pos: float = 0.0
  """RGB cameras only: per-axis offset half-width of the key light's position [m] (DextrAH turns its dome
  light to a random orientation)."""
  light_intensity: Range = (1.0, 1.0)
  """RGB cameras only: scale of the key light's intensity (DextrAH: its dome light's 1000 times U(1, 4))."""

  def __post_init__(self) -> None:
    for f in fields(self):
      value = getattr(self, f.name)
      flag = f"--env.randomization.{{initial,terminal}}.{f.name.replace('_', '-')}"
      if isinstance(value, tuple):
        lo, hi = value
        if lo > hi:
          raise ValueError(f"{flag} {value}: must satisfy lo <= hi")
        if f.name in _POSITIVE and lo <= 0:
          raise ValueError(f"{flag} {value}: a scale must be > 0")
        if f.name in _NON_NEGATIVE and lo < 0:
          raise ValueError(f"{flag} {value}: must be >= 0")
      elif value < 0:
        raise ValueError(f"{flag} {value}: must be >= 0")
      elif f.name in _UNIT and value > 1:
        raise ValueError(f"{flag} {value}: must lie in [0, 1]")


_POSITIVE = ("friction_scale", "object_mass_scale", "joint_stiffness_scale", "joint_damping_scale")
"""Range fields that scale a physical quantity."""
_NON_NEGATIVE = ("joint_friction", "arm_joint_friction", "light_intensity")
"""Range fields that set a physical quantity that cannot be negative."""
_UNIT = ("object_color", "table_color", "table_texture", "robot_color")
"""Fields that are a blend or a probability."""
IMAGE_FIELDS = _UNIT + ("light_pos", "light_intensity")
"""The fields only RGB images show: DextrAH applies them at full width in its student's env whatever the
ADR level, so the default `initial` has them at `terminal`'s values."""


def _terminal() -> RandRanges:
  """DextrAH's terminal ranges (`dextrah_adr.py`, its env cfg), but for the spawn area: x +-0.2, y +-0.3 on
  this 0.6 x 0.9 m table within the palm box's reach, where DextrAH's is +-0.25, +-0.4 on its own table."""
  return RandRanges(friction_scale=(0.3, 1.2), object_mass_scale=(0.5, 3.0), joint_stiffness_scale=(0.5, 2.0),
                    joint_damping_scale=(0.5, 2.0), joint_friction=(0.0, 0.05), arm_joint_friction=(0.0, 5.0),
                    spawn_x=(-0.2, 0.2), spawn_y=(-0.3, 0.3), spawn_rotation=math.pi, joint_pos_reset=0.35,
                    joint_vel_reset=1.0, joint_pos_noise=0.08, joint_pos_bias=0.08, joint_vel_noise=0.18,
                    joint_vel_bias=0.08, object_pos_noise=0.03, object_pos_bias=0.02, object_rot_noise=0.1,
                    object_rot_bias=0.08, wrench_accel=10.0, object_color=1.0, table_color=0.5,
                    table_texture=1.0, robot_color=0.3, light_pos=0.5, light_intensity=(0.5, 1.5))


def _initial() -> RandRanges:
  """None (DextrAH's level 0), but for the image fields: at their terminal values, as DextrAH's."""
  terminal = _terminal()
  return replace(nominal(), **{name: getattr(terminal, name) for name in IMAGE_FIELDS})


@dataclass
class RandomizationCfg:
  """Initial and terminal randomization, plus the knobs that do not widen."""

  initial: RandRanges = field(default_factory=lambda: _initial())
  """Ranges at the start of training (ADR progress 0): none, as DextrAH's level 0, but the image fields
  (DextrAH's are not on its ADR scale; set them here to 0 to put them on ours)."""
  terminal: RandRanges = field(default_factory=_terminal)
  """Ranges at full ADR progress (1)."""
  wrench_radius: float = 0.3
  """The disturbance acts while every hand point (palm, fingertips) is this close to the object [m]
  (DextrAH: 0.3); it is zero from the step the hand is farther."""
  wrench_resample_s: float = 1.0
  """Time between draws of the disturbance's direction and magnitude [s] (DextrAH: 1 s)."""
  wrench_torsional_radius: float = 0.01
  """The disturbance torque is the force's magnitude times this lever arm, in a random direction [m]."""
  reset_clearance: float = 0.01
  """A reset's joint offsets must keep every robot collision geom's bounding sphere this far above the
  table top [m]; a draw that does not halves its offsets and is checked again."""
  reset_tries: int = 3
  """Checks of a reset's joint offsets; offsets still too low after the last start the robot at home."""
  enabled: bool = True
  """False: every randomization off (nominal physics, no noise, no wrench, fixed spawn)."""

  def __post_init__(self) -> None:
    if self.reset_tries < 1 or self.reset_clearance < 0:
      raise ValueError(f"--env.randomization.reset-tries {self.reset_tries} / reset-clearance {self.reset_clearance}: "
                       f"must be >= 1 / >= 0")
    for name in ("wrench_radius", "wrench_resample_s", "wrench_torsional_radius"):
      if getattr(self, name) <= 0:
        raise ValueError(f"--env.randomization.{name.replace('_', '-')} {getattr(self, name)}: must be > 0")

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
  """No randomization: unit scales, zero noise and wrench, spawn at the centre, robot at home, the scene's
  own colours and light."""
  return RandRanges(friction_scale=(1.0, 1.0), object_mass_scale=(1.0, 1.0), joint_stiffness_scale=(1.0, 1.0),
                    joint_damping_scale=(1.0, 1.0), joint_friction=(0.0, 0.0), arm_joint_friction=(0.0, 0.0),
                    spawn_x=(0.0, 0.0), spawn_y=(0.0, 0.0), spawn_rotation=0.0, joint_pos_reset=0.0,
                    joint_vel_reset=0.0, joint_pos_noise=0.0, joint_vel_noise=0.0, object_pos_noise=0.0,
                    object_pos_bias=0.0, object_rot_noise=0.0, object_rot_bias=0.0, wrench_accel=0.0)


def randomization_events(r: RandRanges, cfg: RandomizationCfg, spawn_center: tuple[float, float, float],
                         camera_jitter: tuple[float, float], camera_names: tuple[str, ...],
                         camera_entity: str, table: dict) -> dict[str, EventTermCfg]:
  """Reset-time events: the robot's and the object's start state, physics randomization, camera jitter;
  and the per-step disturbance on the object. `table`: its top's centre (x, y), size (x, y) and height."""
  obj = SceneEntityCfg("object")
  cx, cy, cz = spawn_center
  rot = (-r.spawn_rotation, r.spawn_rotation)
  events = {
    "reset_robot": EventTermCfg(func=mdp.reset_robot_clear_of_table, mode="reset",
                                params={"position_range": (-r.joint_pos_reset, r.joint_pos_reset),
                                        "velocity_range": (-r.joint_vel_reset, r.joint_vel_reset),
                                        "table": table, "clearance": cfg.reset_clearance,
                                        "tries": cfg.reset_tries}),
    "reset_object": EventTermCfg(
      func=mjlab_mdp.reset_root_state_uniform, mode="reset",
      params={"pose_range": {"x": (cx + r.spawn_x[0], cx + r.spawn_x[1]),
                             "y": (cy + r.spawn_y[0], cy + r.spawn_y[1]), "z": (cz, cz),
                             "roll": rot, "pitch": rot, "yaw": (0.0, 0.0)},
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
                                           "asset_cfg": SceneEntityCfg("robot", joint_names=HAND_JOINTS)}),
    "arm_joint_friction": EventTermCfg(func=dr.joint_friction, mode="reset",
                                       params={"ranges": r.arm_joint_friction, "operation": "abs",
                                               "asset_cfg": SceneEntityCfg("robot", joint_names=ARM_JOINTS)}),
  }
  if camera_names:
    pos_jitter, rot_jitter = camera_jitter
    cams = SceneEntityCfg(camera_entity, camera_names=camera_names)
    events["camera_pos"] = EventTermCfg(func=dr.cam_pos, mode="reset", params={
      "ranges": (-pos_jitter, pos_jitter), "operation": "add", "asset_cfg": cams, "shared_random": True})
    events["camera_rot"] = EventTermCfg(func=dr.cam_quat, mode="reset", params={
      "roll_range": (-rot_jitter, rot_jitter), "pitch_range": (-rot_jitter, rot_jitter),
      "yaw_range": (-rot_jitter, rot_jitter), "asset_cfg": cams})
  # Present even at zero acceleration, so that a curriculum widening `wrench_accel` finds the term.
  events["wrench"] = EventTermCfg(func=mdp.object_disturbance, mode="step",
                                  params={"max_accel": r.wrench_accel, "radius": cfg.wrench_radius,
                                          "resample_s": cfg.wrench_resample_s,
                                          "torsional_radius": cfg.wrench_torsional_radius})
  return events
