"""The grasp-and-lift task configuration: scene, observation groups, rewards, terminations, events.

`GraspTaskCfg` holds every task knob (typed, with defaults); `make_env_cfg` turns it into the mjlab
`ManagerBasedRlEnvCfg` that `GraspEnv` runs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import mujoco
import numpy as np
from mjlab.entity import EntityCfg
from mjlab.envs import ManagerBasedRlEnvCfg
from mjlab.managers import ObservationGroupCfg, ObservationTermCfg
from mjlab.managers.event_manager import EventTermCfg
from mjlab.managers.reward_manager import RewardTermCfg
from mjlab.managers.scene_entity_config import SceneEntityCfg
from mjlab.managers.termination_manager import TerminationTermCfg
from mjlab.envs import mdp as mjlab_mdp
from mjlab.scene import SceneCfg
from mjlab.sensor import ContactMatch, ContactSensorCfg
from mjlab.sim import MujocoCfg, SimulationCfg

from disagg.sim.backends import BACKENDS
from disagg.tasks.grasp import mdp
from disagg.tasks.grasp.appearance import add_key_light, add_table, appearance_events, load_textures
from disagg.tasks.grasp.actions import JointActionCfg, PalmActionCfg, joint_action_term, palm_action_term
from disagg.tasks.grasp.cameras import (
  DEPTH_CAMERA, STEREO_CAMERAS, CameraCfg, add_cameras, camera_sensor_cfgs)
from disagg.tasks.grasp.objects import OBJECT_BODY, ObjectsCfg, load_objects, objects_entity_cfg
from disagg.tasks.grasp.randomization import RandomizationCfg, RandRanges, nominal, randomization_events
from disagg.tasks.grasp.robot import FINGERTIP_BODIES, PALM_BODY, RobotCfg, kuka_allegro_cfg
from disagg.tasks.grasp.sim_settings import solver_settings

TaskKind = Literal["state", "depth", "stereo_rgb"]
EXTRA_OBS = ("depth", "object", "object_pos")
"""Observation groups a task may emit beyond its kind's own (`GraspTaskCfg.extra_obs`)."""
SCENE_ENTITY = "table"
"""Entity holding the floor, the table and the cameras."""
FINGERTIP_SENSOR = "fingertip_contact"
OBJECT_CONTACT_SENSOR = "fingertip_object_contact"
"""Contact sensor of the fingertips against the object only (`GraspTaskCfg.object_contact_sensor`)."""
PALM_CONTACT_SENSOR = "palm_object_contact"
"""Contact sensor of the palm against the object only (with `OBJECT_CONTACT_SENSOR`)."""
SUCCESS_TERM = "success"
"""Termination term of a held success (`GraspEnv` reads its state)."""
TRAIN_HOLD_S = 10.0
"""Hold that ends a training episode with a success: the paper's ADR runs (its Table 2) reset once the object
has been held 10 s, so in a 10 s episode a teacher trains the full episode, as DextrAH's."""
EVAL_HOLD_S = 2.0
"""Hold that counts as a success in distillation, eval and play: the paper's and DextrAH's distillation (2 s)."""
CURL_POSE = (0.0, 0.0, 0.0, 0.0) * 3 + (1.5, 0.60147215, 0.33795027, 0.60845138)
"""DextrAH's finger-curl reference (`curled_q`), `HAND_JOINTS` order: fingers straight, the thumb opposed (its
base joint is clamped to this hand's range, 1.396 at most)."""


@dataclass
class TableCfg:
  """The fixed table, the goal and the workspace, in each env's frame."""

  center: tuple[float, float] = (0.5, 0.0)
  """Table-top centre (x, y) [m]."""
  size: tuple[float, float] = (0.6, 0.9)
  """Table-top extent (x, y) [m]."""
  top: float = 0.25
  """Table-top height [m]."""
  drop_height: float = 0.1
  """Height above the table top at which the object is dropped [m] (DextrAH: 0.25, from which round objects
  roll and the scripted grasp misses more: see the README)."""
  goal: tuple[float, float, float] = (0.5, 0.0, 0.75)
  """The fixed lift goal, 0.5 m above the table top [m]."""
  workspace_lo: tuple[float, float, float] = (0.15, -0.5, 0.2)
  """Lower corner of the box the object must stay in [m] (below the top: it fell off)."""
  workspace_hi: tuple[float, float, float] = (0.85, 0.5, 1.2)
  """Upper corner of the box the object must stay in [m]."""


@dataclass
class RewardsCfg:
  """DextrAH-G reward terms; each weight is multiplied by `scale`."""

  reach_weight: float = 1.0
  """Weight of exp(-reach_scale * d_hand), d_hand the largest palm/fingertip distance to the object."""
  reach_scale: float = 10.0
  goal_weight: float = 5.0
  """Weight of exp(-goal_scale * d_goal)."""
  goal_scale: float = 15.0
  lift_weight: float = 5.0
  """Weight of exp(-lift_scale * |z_goal - z_obj|) at ADR level 0 (DextrAH: 5)."""
  lift_scale: float = 8.5
  lift_weight_terminal: float = 0.0
  """lift_weight at full ADR progress: ADR anneals it linearly (DextrAH: 5 -> 0)."""
  goal_scale_terminal: float = 20.0
  """goal_scale at full ADR progress: ADR sharpens the object-to-goal term linearly (DextrAH: 15 -> 20)."""
  goal_scale_start: float | None = None
  """goal_scale at a task curriculum's first level (--learner.curriculum.kind gravity or demo), sharpened
  linearly to goal_scale, the paper's, at its last: a wider object-to-goal kernel that pays for carrying a
  lifted object toward the goal from further away; None: goal_scale throughout."""
  finger_curl_weight: float = -0.01
  """Weight of the squared finger deviation from `curl_pose` at ADR level 0 (DextrAH: -0.01)."""
  finger_curl_weight_terminal: float = -0.01
  """finger_curl_weight at full ADR progress, reached linearly (DextrAH's training command holds -0.01; its
  config's default relaxes it to -0.005)."""
  curl_pose: tuple[float, ...] = CURL_POSE
  """The finger-curl term's reference joint angles, `HAND_JOINTS` order [rad] (DextrAH's `curled_q`)."""
  action_weight: float = 0.0
  """Weight of the squared action norm (DextrAH has none; 0 leaves the term out)."""
  scale: float = 1.0
  """Overall reward scale."""
  success_threshold: float = 0.1
  """Success: the object within this distance of the goal [m]."""
  hold_s: float | None = None
  """A success counts (and the episode resets) once the object has stayed at the goal this long [s]; None:
  the command's own (train: 10, the paper's ADR runs; distill, eval and play: 2, its distillation's)."""

  def __post_init__(self) -> None:
    if self.success_threshold <= 0:
      raise ValueError(f"--env.rewards.success-threshold {self.success_threshold}: must be > 0")
    if self.goal_scale_start is not None and self.goal_scale_start <= 0:
      raise ValueError(f"--env.rewards.goal-scale-start {self.goal_scale_start}: must be > 0 (or None: no "
                       "curriculum of the object-to-goal sharpness)")
    if self.hold_s is not None and self.hold_s <= 0:
      raise ValueError(f"--env.rewards.hold-s {self.hold_s}: must be > 0")
    if len(self.curl_pose) != 16:
      raise ValueError(f"--env.rewards.curl-pose {self.curl_pose}: needs 16 angles (HAND_JOINTS order)")

  @property
  def hold(self) -> float:
    """`hold_s`, or the training default where the command left it unset."""
    return TRAIN_HOLD_S if self.hold_s is None else self.hold_s


@dataclass
class GraspTaskCfg:
  """Every knob of the Kuka-Allegro grasp-and-lift task."""

  kind: TaskKind = "depth"
  """Which sensors the policy gets: 'state', 'depth' or 'stereo_rgb'."""
  action: Literal["joint", "palm"] = "palm"
  """'joint': 23-D relative joint targets; 'palm': DextrAH's 11-D palm pose + synergies."""
  physics_dt: float = 1.0 / 120.0
  """Physics time step [s]."""
  decimation: int = 2
  """Physics steps per policy step (60 Hz policy)."""
  episode_length_s: float = 10.0
  """Episode length [s]."""
  robot: RobotCfg = field(default_factory=RobotCfg)
  table: TableCfg = field(default_factory=TableCfg)
  objects: ObjectsCfg = field(default_factory=ObjectsCfg)
  camera: CameraCfg = field(default_factory=CameraCfg)
  rewards: RewardsCfg = field(default_factory=RewardsCfg)
  randomization: RandomizationCfg = field(default_factory=RandomizationCfg)
  joint_action: JointActionCfg = field(default_factory=JointActionCfg)
  palm_action: PalmActionCfg = field(default_factory=PalmActionCfg)
  extra_obs: tuple[str, ...] = ()
  """Observation groups beyond the kind's own, so that one env renders what a distillation's teacher and
  student each see: 'depth' (the depth camera), 'object' (the state teacher's noisy object view),
  'object_pos' (the exact object position [3], the student's auxiliary target)."""
  observed_velocity_scale: float = 0.0
  """Factor on the joint velocities the actor observes (DextrAH's observation annealing: 0, the policy sees
  none; the critic always sees them exact, in `privileged`)."""
  viewer_camera: bool = False
  """Add an RGB camera that no policy observes, for videos of tasks without cameras."""
  object_contact_sensor: bool = False
  """Add sensors of the fingertips' and the palm's contact force against the object alone (the table's filtered
  out), that no policy observes: the contact stage and the cage's forces of `benchmarks/grasp_stages.py`."""
  nconmax: int | None = None
  """Contacts (and broadphase pairs) per world the solver allocates, pooled over the batch's worlds; None:
  the device's default (CPU 24, measured; CUDA 64)."""
  njmax: int | None = None
  """Constraint rows per world the solver allocates; None: the device's default (CPU 128, measured; CUDA 400)."""
  jacobian: Literal["auto", "dense", "sparse"] | None = None
  """The constraint Jacobian's layout; None: the device's default (CPU sparse, CUDA mjlab's 'auto')."""
  gravity_start: float = 0.0
  """Fraction of g on the object at the gravity curriculum's first level (it reaches 1, the paper's task, at
  the last); used only under `--learner.curriculum.kind gravity`."""
  demo_starts: str | None = None
  """A file of start states recorded from the scripted grasp (`benchmarks/record_demo_starts.py`); read only
  under `--learner.curriculum.kind demo`."""
  demo_start_fraction: float = 0.5
  """Share of resets that start from --env.demo-starts at the demo curriculum's first level (it falls to 0,
  the paper's task, at the last)."""
  carry_assist_gain: float = 0.0
  """Gain [1/s] of the carry assist at a task curriculum's first level (`tasks/grasp/carry_assist.py`: a shift
  of the palm's x, y actions that walks a lifted object over the goal), falling linearly to none, the paper's
  task, at the last level; 0: no assist."""
  carry_assist_height: float = 0.25
  """Height of the object's centre above the table top [m] from which the carry assist walks the palm (the
  cuboid rests at 0.045: from 0.15 the example policy's grasp, still closing, dropped it on the way in every
  episode; from 0.2 or 0.25 it held it to the goal in every one)."""
  cpu_graph: bool = True
  """On CPU, replay MuJoCo Warp's step, forward, reset and render as captured Warp graphs: the same
  physics, bitwise, without Python launching each kernel."""
  backend: Literal["warp", "mujoco"] = "warp"
  """The physics: 'warp' (MuJoCo Warp, CPU or CUDA, all tasks) or 'mujoco' (classic MuJoCo on a CPU thread
  pool via mjbatch; tasks without cameras: State)."""
  backend_threads: int = 0
  """Threads that step the worlds under --env.backend mujoco (0: the cores this process may use: its share
  of the machine under `disagg train --sims`, OMP_NUM_THREADS)."""

  def __post_init__(self) -> None:
    if self.decimation < 1:
      raise ValueError(f"--decimation {self.decimation}: must be >= 1")
    if self.physics_dt <= 0:
      raise ValueError(f"--physics-dt {self.physics_dt}: must be > 0")
    for name, value in (("nconmax", self.nconmax), ("njmax", self.njmax)):
      if value is not None and value < 1:
        raise ValueError(f"--env.{name} {value}: must be >= 1 (or unset for the device's default)")
    if not 0.0 <= self.gravity_start <= 1.0:
      raise ValueError(f"--env.gravity-start {self.gravity_start}: must lie in [0, 1] (a fraction of g)")
    if not 0.0 < self.demo_start_fraction <= 1.0:
      raise ValueError(f"--env.demo-start-fraction {self.demo_start_fraction}: must lie in (0, 1] (a share of resets)")
    if self.carry_assist_gain < 0:
      raise ValueError(f"--env.carry-assist-gain {self.carry_assist_gain}: must be >= 0 (0: no assist)")
    if not self.carry_assist_height > 0:
      raise ValueError(f"--env.carry-assist-height {self.carry_assist_height}: must be > 0 (m above the table top)")
    if self.backend not in BACKENDS:
      raise ValueError(f"--env.backend {self.backend!r}: must be one of {', '.join(BACKENDS)}")
    if self.backend_threads < 0:
      raise ValueError(f"--env.backend-threads {self.backend_threads}: must be >= 1 (or 0: every core it may use)")
    for name in self.extra_obs:
      if name not in EXTRA_OBS:
        raise ValueError(f"--env.extra-obs {name}: must be among {', '.join(EXTRA_OBS)}")

  def check_backend(self) -> None:
    """Refuse, by name, what the chosen backend cannot run (called once the task's kind is settled)."""
    cameras = self.camera_kinds + (("viewer",) if self.viewer_camera else ())
    if self.backend == "mujoco" and cameras:
      raise ValueError(f"--env.backend mujoco: the {self.kind} task renders cameras ({', '.join(cameras)}), "
                       "which MuJoCo Warp draws from its own data; use --env.backend warp (State runs on either)")

  def emits(self, group: str) -> bool:
    """Whether the env has observation group `group` among those `extra_obs` may add."""
    own = {"state": "object", "depth": "depth"}.get(self.kind)
    return group == own or group in self.extra_obs

  @property
  def rgb_images(self) -> bool:
    """Whether a policy sees RGB images: then the env randomizes their colours, texture and light."""
    return self.kind == "stereo_rgb"

  @property
  def camera_kinds(self) -> tuple[str, ...]:
    """The camera sets the env renders: its kind's, and the depth camera when another kind adds depth."""
    kinds = () if self.kind == "state" else (self.kind,)
    return kinds + (("depth",) if self.kind != "depth" and "depth" in self.extra_obs else ())


def scene_spec(task: GraspTaskCfg, textures: list[np.ndarray] | None = None) -> mujoco.MjSpec:
  """Floor, table (with `textures`, a texturable top), the key light and the task's cameras."""
  t = task.table
  spec = mujoco.MjSpec()
  add_key_light(spec)
  spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=(3.0, 3.0, 0.05),
                          rgba=(0.35, 0.35, 0.4, 1.0))
  add_table(spec, t.center, t.size, t.top, textures)
  for kind in task.camera_kinds:
    add_cameras(spec, task.camera, kind)
  if task.viewer_camera:
    add_cameras(spec, task.camera, "viewer")
  return spec


def _joint_noise(r: RandRanges, which: str) -> dict:
  """The actor's joint-state noise parameters (`mdp.noisy_joint_state`)."""
  return {"which": which, "noise": getattr(r, f"joint_{which}_noise"), "bias": getattr(r, f"joint_{which}_bias")}


def _object_pose_noise(r: RandRanges) -> dict[str, float]:
  """The teacher's object-view noise parameters (`mdp.noisy_object_pose`)."""
  return {"pos_noise": r.object_pos_noise, "pos_bias": r.object_pos_bias, "rot_noise": r.object_rot_noise,
          "rot_bias": r.object_rot_bias}


def _observations(task: GraspTaskCfg, sizes: tuple[float, ...], env_offset: int, noise: bool) -> dict:
  goal = task.table.goal
  ranges = task.randomization.initial if noise else nominal()
  identity = {"num_objects": len(sizes), "env_offset": env_offset}
  scale = {"sizes": sizes, "env_offset": env_offset}

  proprio = {
    "joint_pos": ObservationTermCfg(func=mdp.noisy_joint_state, params=_joint_noise(ranges, "pos")),
    "joint_vel": ObservationTermCfg(func=mdp.noisy_joint_state, params=_joint_noise(ranges, "vel"),
                                    scale=task.observed_velocity_scale),
    "hand_points": ObservationTermCfg(func=mdp.hand_points_flat),
    "last_action": ObservationTermCfg(func=mjlab_mdp.last_action),
    "goal": ObservationTermCfg(func=mdp.goal_pos, params={"goal": goal}),
  }
  if task.action == "palm":  # the rate-limited targets lag the command: actor and critic see them
    proprio["palm_tracking"] = ObservationTermCfg(func=mdp.palm_tracking)
  # The critic sees proprio and this group: the noiseless joint state here makes that the whole state.
  privileged = {
    "joint_pos": ObservationTermCfg(func=mdp.joint_pos),
    "joint_vel": ObservationTermCfg(func=mdp.joint_vel),
    "object_pose_vel": ObservationTermCfg(func=mdp.object_pose_vel),
    "object_onehot": ObservationTermCfg(func=mdp.object_onehot, params=identity),
    "object_scale": ObservationTermCfg(func=mdp.object_scale, params=scale),
    "fingertip_forces": ObservationTermCfg(func=mdp.fingertip_forces, params={"sensor_name": FINGERTIP_SENSOR}),
    "joint_torques": ObservationTermCfg(func=mdp.joint_torques),
  }
  groups = {
    "proprio": ObservationGroupCfg(proprio, enable_corruption=False),  # its noise: `mdp.noisy_joint_state`
    "privileged": ObservationGroupCfg(privileged, enable_corruption=False),
  }
  if task.emits("object"):  # DextrAH's teacher: what a vision policy would have to infer from its images
    pose = ObservationTermCfg(func=mdp.noisy_object_pose, params=_object_pose_noise(ranges))
    groups["object"] = ObservationGroupCfg({
      "pose": pose,
      "onehot": ObservationTermCfg(func=mdp.object_onehot, params=identity),
      "scale": ObservationTermCfg(func=mdp.object_scale, params=scale),
    }, enable_corruption=False)
  if task.emits("object_pos"):  # a student's auxiliary target, never a policy's input
    groups["object_pos"] = ObservationGroupCfg({"pos": ObservationTermCfg(func=mdp.object_pos)},
                                               enable_corruption=False)
  cam = task.camera
  if task.emits("depth"):
    term = ObservationTermCfg(func=mdp.depth_mm, params={"sensor_name": DEPTH_CAMERA, "near": cam.near,
                                                         "far": cam.far, "noise": cam.noise})
    groups["depth"] = ObservationGroupCfg({"depth": term}, concatenate_terms=False, nan_policy="disabled")
  if task.kind == "stereo_rgb":
    term = ObservationTermCfg(func=mdp.stereo_rgb, params={"sensor_names": STEREO_CAMERAS})
    groups["stereo_rgb"] = ObservationGroupCfg({"stereo_rgb": term}, concatenate_terms=False,
                                               nan_policy="disabled")
  return groups


def _annealed(r: RewardsCfg, alpha: float) -> tuple[float, float, float]:
  """The lift weight, the object-to-goal sharpness and the finger-curl weight at ADR progress `alpha`
  (DextrAH's `reward_weights`: each linear from its level-0 value to its terminal one)."""
  return (r.lift_weight + alpha * (r.lift_weight_terminal - r.lift_weight),
          r.goal_scale + alpha * (r.goal_scale_terminal - r.goal_scale),
          r.finger_curl_weight + alpha * (r.finger_curl_weight_terminal - r.finger_curl_weight))


def curriculum_goal_scale(r: RewardsCfg, level: int, increments: int, adr_progress: float) -> float:
  """The object-to-goal sharpness at task-curriculum level `level` of `increments`: `goal_scale_start` at
  level 0 rising linearly to the paper's at the last level, where it is exactly ADR's own at `adr_progress`
  (without a `goal_scale_start`, ADR's own at every level)."""
  paper = _annealed(r, adr_progress)[1]
  if r.goal_scale_start is None or level == increments:
    return paper
  return r.goal_scale_start + (paper - r.goal_scale_start) * level / increments


def _rewards(task: GraspTaskCfg) -> dict[str, RewardTermCfg]:
  r, goal = task.rewards, task.table.goal
  lift_weight, goal_scale, curl_weight = _annealed(r, 0.0)
  terms = {
    "reach": RewardTermCfg(func=mdp.reach, weight=r.scale * r.reach_weight, params={"scale": r.reach_scale}),
    "object_to_goal": RewardTermCfg(func=mdp.object_to_goal, weight=r.scale * r.goal_weight,
                                    params={"goal": goal, "scale": goal_scale}),
    "lift": RewardTermCfg(func=mdp.lift, weight=r.scale * lift_weight, params={"goal": goal, "scale": r.lift_scale}),
    "finger_curl": RewardTermCfg(func=mdp.finger_curl, weight=r.scale * curl_weight,
                                 params={"pose": r.curl_pose}),
  }
  if r.action_weight != 0:
    terms["action"] = RewardTermCfg(func=mdp.action_l2, weight=r.scale * r.action_weight)
  return terms


def _events(task: GraspTaskCfg, ranges: RandRanges, randomize: bool) -> dict[str, EventTermCfg]:
  """The task's event terms at `ranges` (camera jitter only when `randomize`)."""
  t = task.table
  spawn = (t.center[0], t.center[1], t.top + t.drop_height)
  camera_names = tuple(name for kind in task.camera_kinds
                       for name in ((DEPTH_CAMERA,) if kind == "depth" else STEREO_CAMERAS))
  jitter = (task.camera.pos_jitter, math.radians(task.camera.rot_jitter_deg)) if randomize else (0.0, 0.0)
  table = {"center": t.center, "size": t.size, "top": t.top}
  events = randomization_events(ranges, task.randomization, spawn, jitter, camera_names, SCENE_ENTITY, table)
  if task.rgb_images and randomize:
    events.update(appearance_events(ranges, SCENE_ENTITY, textured=True))
  return events


def apply_adr(env, task: GraspTaskCfg, alpha: float) -> RandRanges:
  """Set a built env's randomization to `task.randomization.ranges_at(alpha)` and anneal its rewards.

  The live term configs of mjlab's managers are what their terms read on every call, so: the per-step
  terms (the disturbance, observation noise, the reward weights and sharpness) change from the next step,
  the reset-time events (physics, spawn pose, joint offsets, per-episode biases) at each env's next reset.
  Returns the ranges set."""
  r = task.randomization.ranges_at(alpha)
  for name, term in _events(task, r, randomize=True).items():
    live = env.event_manager.get_term_cfg(name)
    # the entity selections were resolved to indices when the env was built: keep those
    live.params.update({k: v for k, v in term.params.items() if not isinstance(v, SceneEntityCfg)})
  obs = env.observation_manager
  for which in ("pos", "vel"):
    obs.get_term_cfg("proprio", f"joint_{which}").params.update(_joint_noise(r, which))
  if task.emits("object"):
    obs.get_term_cfg("object", "pose").params.update(_object_pose_noise(r))
  lift_weight, goal_scale, curl_weight = _annealed(task.rewards, alpha)
  rewards = env.reward_manager
  rewards.get_term_cfg("lift").weight = task.rewards.scale * lift_weight
  rewards.get_term_cfg("object_to_goal").params["scale"] = goal_scale
  rewards.get_term_cfg("finger_curl").weight = task.rewards.scale * curl_weight
  return r


def make_env_cfg(task: GraspTaskCfg, num_envs: int, play: bool = False, env_offset: int = 0,
                 device: str = "cpu") -> ManagerBasedRlEnvCfg:
  """The mjlab env config of `task` with `num_envs` worlds on `device` (play: no randomization, endless
  episodes); its first world is env `env_offset` of the run, which decides the objects its worlds hold."""
  if num_envs < 1:
    raise ValueError(f"--num-envs {num_envs}: must be >= 1")
  if env_offset < 0:
    raise ValueError(f"env offset {env_offset}: must be >= 0")
  textures = load_textures(task.camera.textures) if task.rgb_images else None
  objects = load_objects(task.objects)
  sizes = tuple(obj.size for obj in objects)
  randomize = task.randomization.enabled and not play
  ranges = task.randomization.initial if randomize else nominal()
  t = task.table
  events = _events(task, ranges, randomize)
  fingertips = ContactSensorCfg(
    name=FINGERTIP_SENSOR,
    primary=ContactMatch(mode="body", pattern=FINGERTIP_BODIES, entity="robot"),
    fields=("found", "force"), reduce="netforce")
  sensors = (fingertips,)
  if task.object_contact_sensor:
    sensors += (ContactSensorCfg(
      name=OBJECT_CONTACT_SENSOR,
      primary=ContactMatch(mode="body", pattern=FINGERTIP_BODIES, entity="robot"),
      secondary=ContactMatch(mode="body", pattern=OBJECT_BODY, entity="object"),
      fields=("found", "force"), reduce="netforce"), ContactSensorCfg(
      name=PALM_CONTACT_SENSOR,
      primary=ContactMatch(mode="body", pattern=(PALM_BODY,), entity="robot"),
      secondary=ContactMatch(mode="body", pattern=OBJECT_BODY, entity="object"),
      fields=("found", "force"), reduce="netforce"))
  for kind in task.camera_kinds:
    sensors += camera_sensor_cfgs(task.camera, kind, SCENE_ENTITY, textures=task.rgb_images)
  if task.viewer_camera:
    sensors += camera_sensor_cfgs(task.camera, "viewer", SCENE_ENTITY, textures=task.rgb_images)
  solver = solver_settings(device, task.nconmax, task.njmax, task.jacobian)
  action = (joint_action_term(task.joint_action) if task.action == "joint"
            else palm_action_term(task.palm_action, t.top))
  return ManagerBasedRlEnvCfg(
    scene=SceneCfg(
      num_envs=num_envs,
      env_spacing=0.0,
      entities={
        SCENE_ENTITY: EntityCfg(spec_fn=lambda: scene_spec(task, textures)),
        "robot": kuka_allegro_cfg(task.robot),
        "object": objects_entity_cfg(objects, task.objects.density, env_offset),
      },
      sensors=sensors,
    ),
    observations=_observations(task, sizes, env_offset, noise=randomize),
    actions={mdp.ACTION_TERM: action},
    events=events,
    rewards=_rewards(task),
    terminations={
      "time_out": TerminationTermCfg(func=mjlab_mdp.time_out, time_out=True),
      "object_out": TerminationTermCfg(func=mdp.object_out_of_workspace,
                                       params={"lo": t.workspace_lo, "hi": t.workspace_hi}),
      # A held success ends the episode as a time limit does (DextrAH's distillation: a time-out): the
      # value bootstraps, so ending early on success costs the policy no return it would have had.
      SUCCESS_TERM: TerminationTermCfg(func=mdp.success_hold, time_out=True,
                                       params={"goal": t.goal, "threshold": task.rewards.success_threshold,
                                               "hold_s": task.rewards.hold}),
    },
    sim=SimulationCfg(nconmax=solver.nconmax, njmax=solver.njmax,
                      mujoco=MujocoCfg(timestep=task.physics_dt, cone="elliptic", impratio=10.0,
                                       jacobian=solver.jacobian)),
    decimation=task.decimation,
    episode_length_s=1e9 if play else task.episode_length_s,
  )
