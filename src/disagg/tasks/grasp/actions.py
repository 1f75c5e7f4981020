"""The two action spaces.

(a) `joint`: 23 relative joint-position targets, as Isaac Lab's Dexsuite (target = q + scale * a).
(b) `palm`: DextrAH's 11-D space, an absolute palm pose (3 position + 3 Euler angles, each action in
    [-1, 1] mapped into a box) plus 5 hand synergies (each action mapped into its bounds, as DextrAH's
    PCA bounds) mapped to the 16 finger targets by `SYNERGIES`. The commanded palm pose is a goal: the
    pose the IK tracks moves toward it at most `max_linear_speed` / `max_angular_speed`, and each finger
    target at most `max_finger_speed` (DextrAH's fabric smooths the same way), so a jump in the action
    cannot fling the arm or whip the fingers. That pose becomes arm
    joint targets by damped least-squares IK (mjlab's `DifferentialIKAction`, with joint-limit rows and a
    posture term), after the commanded palm height is raised to keep `table_clearance` above the table.
Both clamp their targets to the (soft) joint limits.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from mjlab.envs.mdp.actions.actions import RelativeJointPositionAction, RelativeJointPositionActionCfg
from mjlab.envs.mdp.actions.differential_ik import DifferentialIKAction, DifferentialIKActionCfg
from mjlab.utils.lab_api.math import quat_box_minus, quat_box_plus, quat_from_euler_xyz, quat_mul

from disagg.tasks.grasp.robot import ARM_JOINTS, HAND_JOINTS, PALM_BODY

# Columns follow HAND_JOINTS: ff j0..j3, mf j0..j3, rf j0..j3, th j0..j3 (j0: spread / thumb rotation,
# j1..j3: proximal, medial, distal flexion). Each row is one synergy's unit direction, in radians of
# joint motion per unit of synergy activation, added to the open-hand posture `SYNERGY_ORIGIN`.
SYNERGY_NAMES = ("power_curl", "thumb_opposition", "spread", "pinch", "thumb_rotation")
SYNERGIES = np.array([
  # ff0   ff1   ff2   ff3   mf0   mf1   mf2   mf3   rf0   rf1   rf2   rf3   th0   th1   th2   th3
  [0.00, 0.80, 0.80, 0.70, 0.00, 0.80, 0.80, 0.70, 0.00, 0.80, 0.80, 0.70, 0.00, 0.00, 0.40, 0.40],  # power curl
  [0.00, 0.00, 0.00, 0.00, 0.00, 0.00, 0.00, 0.00, 0.00, 0.00, 0.00, 0.00, 0.45, 0.50, 0.60, 0.50],  # thumb opposition
  [0.30, 0.00, 0.00, 0.00, 0.00, 0.00, 0.00, 0.00, -0.30, 0.00, 0.00, 0.00, 0.00, 0.00, 0.00, 0.00],  # spread
  [0.00, 0.60, 0.50, 0.30, 0.00, 0.00, 0.00, 0.00, 0.00, 0.00, 0.00, 0.00, 0.30, 0.30, 0.50, 0.40],  # pinch
  [0.00, 0.00, 0.00, 0.00, 0.00, 0.00, 0.00, 0.00, 0.00, 0.00, 0.00, 0.00, 0.00, 0.55, 0.00, 0.00],  # thumb rotation
], dtype=np.float32)
"""5x16 synergy matrix: finger targets = SYNERGY_ORIGIN + activations @ SYNERGIES."""
SYNERGY_ORIGIN = np.array([0.0, 0.2, 0.2, 0.2] * 3 + [0.8, 0.5, 0.2, 0.2], dtype=np.float32)
"""Finger targets at zero activation: a slightly open hand."""
SYNERGY_LO = (-0.25, -0.5, -1.0, -0.5, -0.5)
"""Default lowest activation of each synergy (action -1), in `SYNERGY_NAMES` order."""
SYNERGY_HI = (1.75, 1.5, 1.0, 1.0, 1.0)
"""Default highest activation of each synergy (action +1): power curl 1.75 closes the fingers."""


@dataclass
class JointActionCfg:
  """Relative joint-position targets (23-D)."""

  arm_scale: float = 0.1
  """Target offset per unit action for arm joints [rad]."""
  finger_scale: float = 0.2
  """Target offset per unit action for finger joints [rad]."""


@dataclass
class PalmActionCfg:
  """DextrAH's absolute palm pose plus hand synergies (11-D)."""

  pos_lo: tuple[float, float, float] = (0.25, -0.35, 0.28)
  """Lower corner of the commanded palm position box, env frame [m]."""
  pos_hi: tuple[float, float, float] = (0.75, 0.35, 0.90)
  """Upper corner of the commanded palm position box, env frame [m] (high enough that an object held
  ~10 cm below the palm reaches the 0.75 m goal)."""
  euler_lo: tuple[float, float, float] = (-0.6, -0.6, -1.6)
  """Lower bounds of the palm's roll, pitch, yaw about the env's x, y, z axes, applied to the nominal
  palm-down orientation (yaw turns the hand about the vertical) [rad]."""
  euler_hi: tuple[float, float, float] = (0.6, 0.6, 1.6)
  """Upper bounds of the palm's roll, pitch, yaw about the env's x, y, z axes [rad]."""
  nominal_quat: tuple[float, float, float, float] = (0.0, 0.7071068, 0.0, -0.7071068)
  """Palm orientation (w, x, y, z) at zero Euler action: palm facing down, fingers toward the robot."""
  table_clearance: float = 0.03
  """Lowest commanded palm height above the table top [m]."""
  synergy_lo: tuple[float, float, float, float, float] = SYNERGY_LO
  """Activation of each synergy at action -1 (power curl, thumb opposition, spread, pinch, thumb rotation)."""
  synergy_hi: tuple[float, float, float, float, float] = SYNERGY_HI
  """Activation of each synergy at action +1 (same order)."""
  max_linear_speed: float = 0.5
  """Fastest the tracked palm position moves toward the commanded one [m/s]."""
  max_angular_speed: float = 2.0
  """Fastest the tracked palm orientation turns toward the commanded one [rad/s]."""
  max_finger_speed: float = 4.0
  """Fastest a finger joint target moves toward the synergies' posture [rad/s] (keeps the 0.5 Nm PD
  out of saturation, where the light fingers would otherwise whip)."""
  damping: float = 0.05
  """DLS damping (lambda)."""
  max_dq: float = 0.2
  """Largest arm joint step per IK solve [rad]."""
  orientation_weight: float = 0.5
  """Weight of the orientation residual against the position residual."""
  joint_limit_weight: float = 1.0
  """Weight of the joint-limit rows."""
  posture_weight: float = 0.02
  """Weight pulling the redundant arm toward its home posture."""

  def __post_init__(self) -> None:
    for flag, value in (("--max-linear-speed", self.max_linear_speed),
                        ("--max-angular-speed", self.max_angular_speed),
                        ("--max-finger-speed", self.max_finger_speed)):
      if not value > 0:
        raise ValueError(f"{flag} {value}: must be > 0 (inf: no limit)")
    if len(self.synergy_lo) != len(SYNERGY_NAMES) or len(self.synergy_hi) != len(SYNERGY_NAMES):
      raise ValueError(f"--synergy-lo/--synergy-hi: need {len(SYNERGY_NAMES)} values each ({', '.join(SYNERGY_NAMES)})")
    if any(lo > hi for lo, hi in zip(self.synergy_lo, self.synergy_hi)):
      raise ValueError(f"--synergy-lo {self.synergy_lo} / --synergy-hi {self.synergy_hi}: each lo must be <= its hi")
    for name in ("pos", "euler"):
      lo, hi = getattr(self, f"{name}_lo"), getattr(self, f"{name}_hi")
      if any(a > b for a, b in zip(lo, hi)):
        raise ValueError(f"--{name}-lo {lo} / --{name}-hi {hi}: each lo must be <= its hi")


@dataclass(kw_only=True)
class ClampedRelativeJointActionCfg(RelativeJointPositionActionCfg):
  """mjlab's relative joint-position action, with targets clamped to the soft joint limits."""

  def build(self, env) -> ClampedRelativeJointAction:
    return ClampedRelativeJointAction(self, env)


class ClampedRelativeJointAction(RelativeJointPositionAction):
  def apply_actions(self) -> None:
    limits = self._entity.data.soft_joint_pos_limits[:, self._target_ids]
    target = self._entity.data.joint_pos[:, self._target_ids] + self._processed_actions
    target = torch.clamp(target, limits[..., 0], limits[..., 1])
    self._entity.set_joint_position_target(target, joint_ids=self._target_ids)


def joint_action_term(cfg: JointActionCfg) -> ClampedRelativeJointActionCfg:
  scale = {joint: cfg.arm_scale for joint in ARM_JOINTS}
  scale.update({joint: cfg.finger_scale for joint in HAND_JOINTS})
  return ClampedRelativeJointActionCfg(entity_name="robot", actuator_names=(*ARM_JOINTS, *HAND_JOINTS),
                                       preserve_order=True, scale=scale)


@dataclass(kw_only=True)
class PalmSynergyActionCfg(DifferentialIKActionCfg):
  """mjlab action-term config of the palm-pose + synergy space."""

  palm: PalmActionCfg = field(default_factory=PalmActionCfg)
  table_top: float = 0.25
  """Table top height in the env frame [m] (for the clearance constraint)."""

  def build(self, env) -> PalmSynergyAction:
    return PalmSynergyAction(self, env)


class PalmSynergyAction(DifferentialIKAction):
  """11-D actions -> arm targets by IK toward the commanded palm pose, finger targets by synergies."""

  cfg: PalmSynergyActionCfg

  def _compute_jacobian(self) -> None:
    """MuJoCo Warp's `jac` (mjlab's), or the simulation's own where it has one (classic MuJoCo's backend)."""
    jac = getattr(self._env.sim, "jac", None)
    if jac is None:
      super()._compute_jacobian()
    else:
      jac(self._jacp_torch, self._jacr_torch, self._point_torch, self._body_id)

  def __init__(self, cfg: PalmSynergyActionCfg, env) -> None:
    super().__init__(cfg, env)
    palm, dev = cfg.palm, self.device
    self._action_dim = 6 + len(SYNERGY_NAMES)
    self._raw_actions = torch.zeros(self.num_envs, self._action_dim, device=dev)
    self._pos_lo = torch.tensor(palm.pos_lo, device=dev)
    self._pos_hi = torch.tensor(palm.pos_hi, device=dev)
    self._euler_lo = torch.tensor(palm.euler_lo, device=dev)
    self._euler_hi = torch.tensor(palm.euler_hi, device=dev)
    self._nominal = torch.tensor(palm.nominal_quat, device=dev).expand(self.num_envs, 4)
    self._synergies = torch.from_numpy(SYNERGIES).to(dev)
    self._synergy_lo = torch.tensor(palm.synergy_lo, device=dev)
    self._synergy_hi = torch.tensor(palm.synergy_hi, device=dev)
    self._max_step = palm.max_linear_speed * env.step_dt
    self._max_turn = palm.max_angular_speed * env.step_dt
    self._max_finger_step = palm.max_finger_speed * env.step_dt
    self._goal_pos = torch.zeros(self.num_envs, 3, device=dev)  # [N, 3] float32 world frame
    self._goal_quat = torch.zeros(self.num_envs, 4, device=dev)  # [N, 4] float32 (w, x, y, z)
    self._fresh = torch.ones(self.num_envs, dtype=torch.bool, device=dev)  # [N] track from the palm's pose
    self._finger_origin = torch.from_numpy(SYNERGY_ORIGIN).to(dev)
    finger_ids, _ = self._entity.find_joints(HAND_JOINTS, preserve_order=True)
    self._finger_ids = torch.tensor(finger_ids, device=dev, dtype=torch.long)
    limits = self._entity.data.soft_joint_pos_limits[:, self._finger_ids]
    self._finger_lo, self._finger_hi = limits[..., 0], limits[..., 1]
    self._finger_targets = torch.zeros(self.num_envs, len(finger_ids), device=dev)  # [N, 16] float32
    self._min_z = cfg.table_top + palm.table_clearance
    self._override = torch.zeros(self.num_envs, dtype=torch.bool, device=dev)  # [N] position given directly
    self._override_pos = torch.zeros(self.num_envs, 3, device=dev)  # [N, 3] float32 env frame

  def _box(self, a: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    return lo + (a.clamp(-1.0, 1.0) + 1.0) * 0.5 * (hi - lo)

  @property
  def goal_pose(self) -> tuple[torch.Tensor, torch.Tensor]:
    """The commanded palm position [N, 3] (world frame) and orientation [N, 4] of the last action."""
    return self._goal_pos, self._goal_quat

  @property
  def tracked_pose(self) -> tuple[torch.Tensor, torch.Tensor]:
    """The rate-limited palm pose the IK tracks: position [N, 3] (world frame), orientation [N, 4]."""
    return self._desired_pos, self._desired_quat

  @property
  def frame_position(self) -> torch.Tensor:
    """[N, 3] the palm frame's position (world frame) as the robot stands now: where the IK takes the tracked
    pose from."""
    return self._get_frame_pose()[0]

  @property
  def finger_targets(self) -> torch.Tensor:
    """[N, 16] the rate-limited finger joint targets, `HAND_JOINTS` order."""
    return self._finger_targets

  def tracking_state(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The controller's state as the next step starts from it (DextrAH observes its fabric's): the tracked
    palm position [N, 3] (world frame), orientation [N, 4] and the finger targets [N, 16]. A world just
    reset reads its palm's pose and finger joints, where its tracking will start."""
    frame_pos, frame_quat = self._get_frame_pose()
    fresh = self._fresh.unsqueeze(-1)  # [N, 1]
    fingers = self._entity.data.joint_pos[:, self._finger_ids]
    return (torch.where(fresh, frame_pos, self._desired_pos), torch.where(fresh, frame_quat, self._desired_quat),
            torch.where(fresh, fingers, self._finger_targets))

  @property
  def finger_limits(self) -> tuple[torch.Tensor, torch.Tensor]:
    """[N, 16] lower and upper (soft) finger joint limits the targets are clamped to."""
    return self._finger_lo, self._finger_hi

  def override_position(self, worlds: torch.Tensor, pos: torch.Tensor) -> None:
    """From the next action on, command palm position `pos` [N, 3] (env frame) in the worlds `worlds` [N]
    bool marks instead of the action's, even outside the action's box: a deployment state machine's own
    motions (DextrAH's `box_pose_target` lies outside its policy's box). The rest of the action still applies."""
    self._override[:] = worlds
    self._override_pos[:] = pos

  def continue_from(self, worlds: torch.Tensor, pos: torch.Tensor, quat: torch.Tensor, fingers: torch.Tensor) -> None:
    """Make `worlds` [n] (indices; just reset) track from the palm pose `pos` [n, 3] (world frame), `quat`
    [n, 4] and finger targets `fingers` [n, 16] instead of from where the robot is: a recorded grasp goes on
    with the grip it had."""
    self._desired_pos[worlds] = pos
    self._desired_quat[worlds] = quat
    self._finger_targets[worlds] = fingers
    self._fresh[worlds] = False

  def process_actions(self, actions: torch.Tensor) -> None:
    self._raw_actions[:] = actions
    pos = self._box(actions[:, 0:3], self._pos_lo, self._pos_hi)
    pos = torch.where(self._override.unsqueeze(-1), self._override_pos, pos)
    pos[:, 2].clamp_(min=self._min_z)
    self._goal_pos[:] = pos + self._env.scene.env_origins
    euler = self._box(actions[:, 3:6], self._euler_lo, self._euler_hi)
    delta = quat_from_euler_xyz(euler[:, 0], euler[:, 1], euler[:, 2])
    # Turned in the env frame: applied in the palm frame, "yaw" would spin the hand about its finger axis.
    self._goal_quat[:] = quat_mul(delta, self._nominal)
    self._track_goal()
    activation = self._box(actions[:, 6:], self._synergy_lo, self._synergy_hi)
    fingers = torch.clamp(self._finger_origin + activation @ self._synergies, self._finger_lo, self._finger_hi)
    step = (fingers - self._finger_targets).clamp(-self._max_finger_step, self._max_finger_step)
    self._finger_targets += step

  def _track_goal(self) -> None:
    """Move the tracked pose toward the goal by at most one step's worth of speed."""
    if self._fresh.any():  # a new episode tracks from where the robot is (kinematics are fresh here)
      frame_pos, frame_quat = self._get_frame_pose()
      self._desired_pos[self._fresh] = frame_pos[self._fresh]
      self._desired_quat[self._fresh] = frame_quat[self._fresh]
      self._finger_targets[self._fresh] = self._entity.data.joint_pos[self._fresh][:, self._finger_ids]
      self._fresh[:] = False
    step = self._goal_pos - self._desired_pos  # [N, 3] float32
    length = step.norm(dim=-1, keepdim=True)
    self._desired_pos += step * (self._max_step / length.clamp(min=1e-9)).clamp(max=1.0)
    turn = quat_box_minus(self._goal_quat, self._desired_quat)  # [N, 3] float32 axis-angle
    angle = turn.norm(dim=-1, keepdim=True)
    turn = turn * (self._max_turn / angle.clamp(min=1e-9)).clamp(max=1.0)
    self._desired_quat[:] = quat_box_plus(self._desired_quat, turn)

  def reset(self, env_ids: torch.Tensor | slice | None = None) -> None:
    super().reset(env_ids)
    self._fresh[slice(None) if env_ids is None else env_ids] = True

  def apply_actions(self) -> None:
    dq = self.compute_dq()
    q = self._entity.data.joint_pos[:, self._joint_ids]
    limits = self._entity.data.soft_joint_pos_limits[:, self._joint_ids]
    target = torch.clamp(q + dq, limits[..., 0], limits[..., 1])
    self._entity.set_joint_position_target(target, joint_ids=self._joint_ids)
    self._entity.set_joint_position_target(self._finger_targets, joint_ids=self._finger_ids)


def palm_action_term(cfg: PalmActionCfg, table_top: float) -> PalmSynergyActionCfg:
  return PalmSynergyActionCfg(
    entity_name="robot", actuator_names=ARM_JOINTS, frame_type="body", frame_name=PALM_BODY,
    use_relative_mode=False, damping=cfg.damping, max_dq=cfg.max_dq,
    orientation_weight=cfg.orientation_weight, joint_limit_weight=cfg.joint_limit_weight,
    posture_weight=cfg.posture_weight, palm=cfg, table_top=table_top,
  )
