"""The Kuka iiwa 14 arm with the right Allegro hand at its flange, from mujoco-menagerie.

Both models come through the `mujoco_menagerie` package (set `MENAGERIE_ROOT` to use an offline mirror).
Their XML actuators and keyframes are stripped: the joint PD gains and the home pose are set here, in
code, as the DextrAH-G robot uses them.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import mujoco_menagerie
from mjlab.actuator import BuiltinPositionActuatorCfg
from mjlab.entity import EntityArticulationInfoCfg, EntityCfg

ARM_JOINTS = tuple(f"joint{i}" for i in range(1, 8))
"""The seven arm joints, base to flange."""
FINGERS = ("ff", "mf", "rf", "th")
"""Allegro digits: first, middle, ring finger and thumb."""
HAND_PREFIX = "hand_"
"""Name prefix of every hand element after attachment."""
HAND_JOINTS = tuple(f"{HAND_PREFIX}{f}j{i}" for f in FINGERS for i in range(4))
"""The sixteen finger joints, digit-major (ff0..ff3, mf0.., rf0.., th0..th3)."""
PALM_BODY = f"{HAND_PREFIX}palm"
"""The body whose pose the palm-pose action space commands."""
FINGERTIP_BODIES = tuple(f"{HAND_PREFIX}{f}_tip" for f in FINGERS)
"""The fingertip bodies, in `FINGERS` order."""


@dataclass
class RobotCfg:
  """Joint PD gains and the home pose (DextrAH-G values)."""

  arm_stiffness: tuple[float, ...] = (300.0, 300.0, 300.0, 300.0, 100.0, 50.0, 25.0)
  """Arm joint Kp, joint1..joint7 [Nm/rad]."""
  arm_damping: tuple[float, ...] = (45.0, 45.0, 45.0, 45.0, 20.0, 15.0, 15.0)
  """Arm joint Kd, joint1..joint7 [Nms/rad]."""
  arm_effort_limit: float = 300.0
  """Arm actuator torque limit [Nm]."""
  finger_stiffness: float = 3.0
  """Finger joint Kp [Nm/rad]."""
  finger_damping: float = 0.1
  """Finger joint Kd [Nms/rad]."""
  finger_effort_limit: float = 0.5
  """Finger actuator torque limit [Nm]."""
  home_arm_pos: tuple[float, ...] = (0.0, 0.265, 0.0, -1.533, 0.0, 1.343, 0.0)
  """Home arm joint angles [rad]: the palm above the table centre, facing down."""
  home_finger_pos: float = 0.1
  """Home angle of every finger joint but the thumb base [rad] (slightly open hand)."""
  home_thumb_base_pos: float = 0.5
  """Home angle of the thumb base joint `thj0` [rad] (must lie in its range 0.263..1.396)."""
  base_pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
  """Position of the arm base in each env's frame [m]."""
  soft_joint_pos_limit_factor: float = 0.95
  """Fraction of each joint range that actions and IK may use."""
  gravity_compensation: bool = True
  """Cancel gravity on the robot's links, as the KUKA and Allegro controllers do on the real robot."""

  def __post_init__(self) -> None:
    for name, values in (("arm_stiffness", self.arm_stiffness), ("arm_damping", self.arm_damping),
                         ("home_arm_pos", self.home_arm_pos)):
      if len(values) != len(ARM_JOINTS):
        raise ValueError(f"RobotCfg.{name} has {len(values)} values: the arm has {len(ARM_JOINTS)} joints")


def _strip(spec: mujoco.MjSpec) -> mujoco.MjSpec:
  for element in (*spec.actuators, *spec.keys, *spec.lights):
    spec.delete(element)
  return spec


def kuka_allegro_spec(gravity_compensation: bool = True) -> mujoco.MjSpec:
  """The arm with the hand attached at `attachment_site`, without actuators or keyframes."""
  arm = _strip(mujoco_menagerie.get("kuka_iiwa_14").spec("iiwa14"))
  hand = _strip(mujoco_menagerie.get("wonik_allegro").spec("right_hand"))
  arm.attach(hand, site=arm.site("attachment_site"), prefix=HAND_PREFIX)
  if gravity_compensation:
    for body in arm.bodies:
      body.gravcomp = 1.0
  return arm


def home_joint_pos(cfg: RobotCfg) -> dict[str, float]:
  pos = {name: value for name, value in zip(ARM_JOINTS, cfg.home_arm_pos)}
  pos.update({name: cfg.home_finger_pos for name in HAND_JOINTS})
  pos[f"{HAND_PREFIX}thj0"] = cfg.home_thumb_base_pos
  return pos


def kuka_allegro_cfg(cfg: RobotCfg | None = None) -> EntityCfg:
  """The robot entity: fixed base, 23 position-controlled joints, home keyframe."""
  cfg = cfg or RobotCfg()
  arm_actuators = tuple(
    BuiltinPositionActuatorCfg(target_names_expr=(joint,), stiffness=kp, damping=kd,
                               effort_limit=cfg.arm_effort_limit)
    for joint, kp, kd in zip(ARM_JOINTS, cfg.arm_stiffness, cfg.arm_damping)
  )
  finger_actuator = BuiltinPositionActuatorCfg(
    target_names_expr=HAND_JOINTS, stiffness=cfg.finger_stiffness, damping=cfg.finger_damping,
    effort_limit=cfg.finger_effort_limit,
  )
  return EntityCfg(
    spec_fn=lambda: kuka_allegro_spec(cfg.gravity_compensation),
    init_state=EntityCfg.InitialStateCfg(pos=cfg.base_pos, joint_pos=home_joint_pos(cfg),
                                         joint_vel={".*": 0.0}),
    articulation=EntityArticulationInfoCfg(
      actuators=(*arm_actuators, finger_actuator),
      soft_joint_pos_limit_factor=cfg.soft_joint_pos_limit_factor,
    ),
  )
