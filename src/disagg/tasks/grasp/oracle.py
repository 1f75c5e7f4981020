"""A scripted grasp through the task's own 11-D palm action space, from privileged state.

It shows that the task can be solved through its actions: shape the hand as a claw (fingers and thumb
pointing down on either side), move it above the object, descend until the fingertips are just above the
table, close the thumb and then the fingers (they push the object against the thumb and squeeze it from
the opposite side along the finger direction), carry the object to the goal on a minimum-jerk path and hold
it there. It reads the object's pose and its collision mesh from the simulator (the shape's vertices in
the world give its bottom, top, centre and long horizontal axis) and turns each desired palm pose into
the action that commands it, inverting the action's boxes. Each world's script runs on its own episode
clock, so a world that resets (time-out, object out, held success) starts over; a world whose object is
not up once the lift is under way (missed, slipped or dropped) opens the hand and tries again.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from disagg.tasks.grasp import mdp
from disagg.tasks.grasp.actions import SYNERGY_NAMES, PalmSynergyAction
from disagg.tasks.grasp.binpack import slot_name

THUMB_SYNERGIES = ("thumb_opposition", "thumb_rotation")
"""The synergies that move the thumb alone (`actions.SYNERGIES`)."""


@dataclass
class OracleCfg:
  """Timing and geometry of the scripted grasp."""

  approach_s: float = 1.0
  """Time to move the open hand above the object [s]."""
  descend_s: float = 0.8
  """Time to lower the open hand onto the object [s]."""
  close_s: float = 0.8
  """Time to close the fingers before lifting [s]."""
  lift_s: float = 1.5
  """Time to carry the object to the goal; then the hand holds still [s]."""
  smooth_carry: bool = True
  """Carry on a minimum-jerk profile (it starts and stops at rest) instead of at constant speed, whose
  jolts at the start and at the goal shake the object out of the claw."""
  approach_height: float = 0.12
  """Height of the palm above its grasp height while approaching [m]."""
  palm_height: float = 0.115
  """Palm origin above the object's bottom at the grasp: the claw's tips just clear the table [m]."""
  close_descent: float = 0.03
  """How far the palm sinks while the claw closes, so the tips stay low as they curl [m]."""
  palm_thickness: float = 0.03
  """Distance from the palm frame's origin down to the palm's surface when facing down [m]."""
  top_gap: float = 0.01
  """Least gap between the palm surface and the object's top at the grasp (tall objects) [m]."""
  finger_offset: float = 0.03
  """How far from the knuckles toward the fingertips the object's centre sits at the grasp: midway
  between the claw's fingertips and thumb tip [m]."""
  thumb_lead_s: float = 0.3
  """The thumb closes this long before the fingers (within `close_s`): it stands as a wall the fingers
  then push the object against, instead of both sides meeting it at once, which pushed small objects
  5-25 cm away [s]."""
  lift_check_s: float = 0.6
  """This long after the lift starts (and from then on), an object that is not above the table starts a
  new attempt: the hand opens and the script begins again from the approach [s]."""
  lift_check_height: float = 0.03
  """How far the object's bottom must be above its height at the grasp to count as lifted [m]."""
  round_below: float = 0.2
  """Objects whose horizontal spread is rounder than this ((l1 - l2) / (l1 + l2) of its covariance) are
  grasped at zero yaw: their long axis is noise."""
  open_hand: tuple[float, float, float, float, float] = (-0.5, 0.0, 0.0, 0.25, 1.0)
  """Synergy actions of the open claw ([-1, 1], `SYNERGY_NAMES` order): fingertips 12 cm from the thumb."""
  closed_hand: tuple[float, float, float, float, float] = (0.5, -0.25, 0.0, -0.25, -0.5)
  """Synergy actions of the closed claw: fingertips past the thumb tip, which stays low."""

  def __post_init__(self) -> None:
    for name in ("approach_s", "descend_s", "close_s", "lift_s", "lift_check_s", "lift_check_height"):
      if getattr(self, name) <= 0:
        raise ValueError(f"OracleCfg.{name} {getattr(self, name)}: must be > 0")
    if not 0 <= self.thumb_lead_s < self.close_s:
      raise ValueError(f"OracleCfg.thumb_lead_s {self.thumb_lead_s}: must be in [0, close_s {self.close_s})")
    for name in ("open_hand", "closed_hand"):
      values = getattr(self, name)
      if len(values) != len(SYNERGY_NAMES) or any(abs(v) > 1 for v in values):
        raise ValueError(f"OracleCfg.{name} {values}: needs {len(SYNERGY_NAMES)} values in [-1, 1]")


class GraspOracle:
  """Actions [N, 11] for every world of a palm-action grasp env, one call per step."""

  def __init__(self, env, goal: tuple[float, float, float], cfg: OracleCfg | None = None) -> None:
    self.env, self.cfg = env, cfg or OracleCfg()
    term = env.action_manager.get_term(mdp.ACTION_TERM)
    if not isinstance(term, PalmSynergyAction):
      raise ValueError("the grasp oracle acts through the palm action space: use --action palm")
    self.term, dev, n = term, env.device, env.num_envs
    palm = term.cfg.palm
    self._pos_lo, self._pos_hi = torch.tensor(palm.pos_lo, device=dev), torch.tensor(palm.pos_hi, device=dev)
    self._euler_lo = torch.tensor(palm.euler_lo, device=dev)
    self._euler_hi = torch.tensor(palm.euler_hi, device=dev)
    self._open = torch.tensor(self.cfg.open_hand, device=dev).expand(n, -1)
    self._closed = torch.tensor(self.cfg.closed_hand, device=dev).expand(n, -1)
    thumb = torch.tensor([name in THUMB_SYNERGIES for name in SYNERGY_NAMES], device=dev)
    self._thumb_closed = torch.where(thumb, self._closed, self._open)  # [N, 5] thumb closed, fingers open
    self._vertices, self._geoms, self._valid = self._object_vertices("object")
    c = self.cfg
    self._t_descend, self._t_close = c.approach_s, c.approach_s + c.descend_s
    self._t_lift = self._t_close + c.close_s
    self._goal = torch.tensor(goal, device=dev)
    self._grasp_pos = torch.zeros(n, 3, device=dev)  # [N, 3] float32 palm target at the grasp, env frame
    self._grasp_top = torch.zeros(n, device=dev)  # [N] float32 object top at the grasp
    self._lift_palm = torch.zeros(n, 3, device=dev)  # [N, 3] float32 palm where the lift starts
    self._lift_obj = torch.zeros(n, 3, device=dev)  # [N, 3] float32 object centre where the lift starts
    self._lifting = torch.zeros(n, dtype=torch.bool, device=dev)  # [N] the lift's start is frozen
    self._yaw = torch.zeros(n, device=dev)  # [N] float32 hand yaw, chosen while approaching
    self._closing = torch.zeros(n, dtype=torch.bool, device=dev)  # [N] the grasp pose is frozen
    self._grasp_bottom = torch.zeros(n, device=dev)  # [N] float32 object bottom at the grasp
    self._attempt_start = torch.zeros(n, device=dev)  # [N] float32 episode time the current attempt began

  def _object_vertices(self, entity: str, width: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Each world's mesh vertices of object entity `entity` in their geoms' frames [N, V, 3], the geom of
    each [N, V], and which entries are real [N, V] (worlds hold meshes of different sizes); V is at least
    `width`."""
    env = self.env
    mj = env.sim.mj_model
    geom_ids = env.scene[entity].indexing.geom_ids.tolist()
    dataid = env.sim.model.geom_dataid[:, geom_ids].cpu()  # [N, G] int mesh id per world
    rows = []
    for world in range(env.num_envs):
      verts, owners = [], []
      for k, gid in enumerate(geom_ids):
        mesh = int(dataid[world, k])
        if mesh < 0 or mj.geom_contype[gid] == 0 and mj.geom_conaffinity[gid] == 0:
          continue
        adr, num = mj.mesh_vertadr[mesh], mj.mesh_vertnum[mesh]
        verts.append(torch.from_numpy(mj.mesh_vert[adr:adr + num].copy()))
        owners.append(torch.full((num,), gid, dtype=torch.long))
      rows.append((torch.cat(verts), torch.cat(owners)))
    width = max(width, *(len(v) for v, _ in rows))
    vertices = torch.zeros(env.num_envs, width, 3)
    geoms = torch.full((env.num_envs, width), geom_ids[0], dtype=torch.long)
    valid = torch.zeros(env.num_envs, width, dtype=torch.bool)
    for world, (v, g) in enumerate(rows):
      vertices[world, :len(v)], geoms[world, :len(v)], valid[world, :len(v)] = v, g, True
    dev = env.device
    return vertices.to(dev), geoms.to(dev), valid.to(dev)

  def _object_shape(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The object's bounding-box centre [N, 3], bottom and top heights [N] (env frame) and the hand yaw [N]
    that lays the knuckle line along its long horizontal axis."""
    data = self.env.sim.data
    pos = data.geom_xpos.gather(1, self._geoms.unsqueeze(-1).expand(-1, -1, 3))  # [N, V, 3]
    rot = data.geom_xmat.gather(1, self._geoms.view(*self._geoms.shape, 1, 1).expand(-1, -1, 3, 3))
    world = pos + (rot @ self._vertices.unsqueeze(-1)).squeeze(-1)  # [N, V, 3] float32
    world = world - self.env.scene.env_origins.unsqueeze(1)
    big = torch.finfo(world.dtype).max
    lo = torch.where(self._valid.unsqueeze(-1), world, big).amin(dim=1)
    hi = torch.where(self._valid.unsqueeze(-1), world, -big).amax(dim=1)
    centre = 0.5 * (lo + hi)
    xy = torch.where(self._valid.unsqueeze(-1), world[..., :2] - centre[:, None, :2], 0.0)
    cov = xy.transpose(1, 2) @ xy  # [N, 2, 2] horizontal spread
    yaw = 0.5 * torch.atan2(2 * cov[:, 0, 1], cov[:, 0, 0] - cov[:, 1, 1])  # long axis, in (-pi/2, pi/2]
    spread = torch.hypot(cov[:, 0, 0] - cov[:, 1, 1], 2 * cov[:, 0, 1]) / (cov[:, 0, 0] + cov[:, 1, 1])
    # The claw squeezes along the finger direction: lay the knuckle line (the hand's y) along the long axis.
    hand_yaw = torch.remainder(yaw, math.pi) - math.pi / 2
    return centre, lo[:, 2], hi[:, 2], torch.where(spread < self.cfg.round_below, 0.0, hand_yaw)

  def _pose_action(self, pos: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """[N, 6] the action commanding palm position `pos` (env frame), palm down, turned by `yaw` about z."""
    zeros = torch.zeros_like(yaw)
    euler = torch.stack([zeros, zeros, yaw], dim=-1)
    unbox = lambda x, lo, hi: (2 * (x - lo) / (hi - lo) - 1).clamp(-1.0, 1.0)  # noqa: E731
    return torch.cat([unbox(pos, self._pos_lo, self._pos_hi), unbox(euler, self._euler_lo, self._euler_hi)], -1)

  def _palm_over(self, centre: torch.Tensor, bottom: torch.Tensor, top: torch.Tensor,
                 yaw: torch.Tensor) -> torch.Tensor:
    """[N, 3] palm origin for the grasp: the object's centre `finger_offset` out along the fingers,
    the claw's tips just above the table (or the palm just above a tall object's top)."""
    c = self.cfg
    # At zero yaw the fingers point toward -x (the robot): the wrist side is +x.
    wrist = torch.stack([torch.cos(yaw), torch.sin(yaw)], dim=-1)
    z = torch.maximum(bottom + c.palm_height, top + c.palm_thickness + c.top_gap)
    return torch.cat([centre[:, :2] + wrist * c.finger_offset, z.unsqueeze(-1)], dim=-1)

  def _latch(self, flag: torch.Tensor, due: torch.Tensor) -> torch.Tensor:
    """[N] bool: worlds where `due` just became true (`flag` remembers; a world whose clock restarted forgets)."""
    fresh = due & ~flag
    flag.copy_(due & (flag | fresh))
    return fresh

  @torch.no_grad()
  def __call__(self) -> torch.Tensor:
    env, c = self.env, self.cfg
    episode_t = env.episode_length_buf.float() * env.step_dt  # [N] each world's episode clock
    # A new episode starts a new attempt; so does an object that is not up once the lift is under way.
    self._attempt_start = torch.where(episode_t < self._attempt_start, 0.0, self._attempt_start)
    centre, bottom, top, yaw = self._object_shape()
    t = episode_t - self._attempt_start  # [N] the attempt's clock
    missed = (t >= self._t_lift + c.lift_check_s) & (bottom < self._grasp_bottom + c.lift_check_height)
    self._attempt_start = torch.where(missed, episode_t, self._attempt_start)
    t = torch.where(missed, 0.0, t)
    self._yaw = torch.where(t < self._t_descend, yaw, self._yaw)  # turn while approaching, then keep still
    grasp = self._palm_over(centre, bottom, top, self._yaw)
    # The grasp pose freezes when the claw starts closing, the lift's start when the lift starts.
    frozen = self._latch(self._closing, t >= self._t_close)
    self._grasp_pos[frozen], self._grasp_top[frozen] = grasp[frozen], top[frozen]
    self._grasp_bottom[frozen] = bottom[frozen]
    palm = mdp.hand_points(env)[:, 0]  # [N, 3] float32 env frame
    lifting = self._latch(self._lifting, t >= self._t_lift)
    self._lift_palm[lifting], self._lift_obj[lifting] = palm[lifting], centre[lifting]
    above = grasp + torch.tensor([0.0, 0.0, c.approach_height], device=env.device)
    descend = ((t - self._t_descend) / c.descend_s).clamp(0.0, 1.0).unsqueeze(-1)
    sink = ((t - self._t_close) / c.close_s).clamp(0.0, 1.0)
    sunk = self._grasp_pos.clone()
    sunk[:, 2] = torch.maximum(sunk[:, 2] - sink * c.close_descent, self._grasp_top + c.palm_thickness + c.top_gap)
    # Carry the object to the goal, then servo the palm on the object's error from the goal.
    carry = ((t - self._t_lift) / c.lift_s).clamp(0.0, 1.0).unsqueeze(-1)
    progress = carry * carry * carry * (10.0 - 15.0 * carry + 6.0 * carry * carry) if c.smooth_carry else carry
    carried = self._lift_palm + progress * (self._goal - self._lift_obj)
    lifted = torch.where(carry < 1.0, carried, palm + (self._goal - centre))
    pos = torch.where((t < self._t_close).unsqueeze(-1), above + descend * (grasp - above),
                      torch.where((t < self._t_lift).unsqueeze(-1), sunk, lifted))
    hand = torch.where((t < self._t_close).unsqueeze(-1), self._open,
                       torch.where((t < self._t_close + c.thumb_lead_s).unsqueeze(-1), self._thumb_closed,
                                   self._closed))
    return torch.cat([self._pose_action(pos, self._yaw), hand], dim=-1)


class BinpackOracle(GraspOracle):
  """The scripted grasp of each world's target object in the bin-packing scene (`binpack.BinpackEnv`):
  `retarget` after the env's targets change; a world's script restarts with its episode clock."""

  def __init__(self, env, goal: tuple[float, float, float], cfg: OracleCfg | None = None) -> None:
    super().__init__(env, goal, cfg)
    tables = [self._object_vertices(slot_name(k)) for k in range(env.num_slots)]
    width = max(v.shape[1] for v, _, _ in tables)
    tables = [self._object_vertices(slot_name(k), width) for k in range(env.num_slots)]
    self._slot_vertices, self._slot_geoms, self._slot_valid = (torch.stack(t) for t in zip(*tables))
    self.retarget()

  def retarget(self) -> None:
    """Grasp each world's current target (`env.binpack_target.slot`): call after the targets change."""
    rows, slot = torch.arange(self.env.num_envs, device=self.env.device), self.env.binpack_target.slot
    self._vertices, self._geoms = self._slot_vertices[slot, rows], self._slot_geoms[slot, rows]
    self._valid = self._slot_valid[slot, rows]
