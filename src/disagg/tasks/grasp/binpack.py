"""The bin-packing scene: N objects on the table and a bin beside it, in every world.

Every object slot is its own entity (slot 0 is entity "object", the one the grasp task's terms were built
around; slot k > 0 is "object_k"), so one world holds N different meshes at once; slot k of world w holds
object (w * N + k) mod K of the set, so the N objects of a world are distinct and different worlds hold
different groups. The objects rest on a grid over the part of the table the palm's box reaches, one per
cell (cells as wide as the set's largest object, plus a gap), in a seeded random choice of cells, turned
about z at random.

The policy observes one object, the world's current *target*: `TargetObject` gathers each world's
target slot into the views the task's terms read (`mdp._object`, `mdp.object_index`), so a teacher's
privileged object pose, its one-hot and scale, and the `object_pos` group follow the target.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from types import SimpleNamespace

import mujoco
import torch
from mjlab.entity.variants import VariantEntityCfg
from mjlab.managers.termination_manager import TerminationTermCfg

from disagg.tasks.grasp import mdp
from disagg.tasks.grasp.env import GraspEnv
from disagg.tasks.grasp.env_cfg import SCENE_ENTITY, SUCCESS_TERM, GraspTaskCfg, make_env_cfg, scene_spec
from disagg.tasks.grasp.objects import ObjectMesh, load_objects, object_spec
from disagg.tasks.grasp.sim_settings import solver_settings

SIZE_RANGE = (0.04, 0.075)
"""Object sizes of the bin-packing scene by default [m]: 30 objects of the grasp task's sizes (up to 0.12 m)
do not fit the reachable table; at most 0.075 m, 35 do."""


def slot_name(k: int) -> str:
  """The entity holding object slot k."""
  return "object" if k == 0 else f"object_{k}"


@dataclass
class BinCfg:
  """The bin and where the objects lie, env frame (the table top's centre is at (0.5, 0, 0.25))."""

  center: tuple[float, float] = (0.35, 0.63)
  """Bin centre (x, y) [m]: beside the table's +y edge (0.45), on the far side from the camera."""
  inner: tuple[float, float] = (0.28, 0.28)
  """Inside extent of the bin (x, y) [m]."""
  floor: float = 0.12
  """Height of the bin's floor (it stands on the ground) [m]."""
  wall_height: float = 0.14
  """Wall height above the floor [m]."""
  wall: float = 0.01
  """Wall thickness [m]."""
  area_lo: tuple[float, float] = (0.28, -0.32)
  """Lower corner (x, y) of the table area the objects are laid out on [m] (inside the palm's box)."""
  area_hi: tuple[float, float] = (0.72, 0.32)
  """Upper corner (x, y) of that area [m]."""
  gap: float = 0.01
  """Space between neighbouring cells' largest objects [m]."""
  contacts_per_object: int = 10
  """Contacts per world allocated per object, on top of the grasp task's `nconmax` (30 objects at rest
  measured ~50 contacts per world, but the oracle's grasp among them overflowed 4 per object: 283 needed
  with 2 worlds; see docs/binpack.md)."""
  rows_per_object: int = 48
  """Constraint rows per world allocated per object, on top of the grasp task's `njmax` (30 objects at rest
  measured ~260 rows per world; raised with the contacts, ~4 rows per elliptic contact)."""

  def __post_init__(self) -> None:
    if min(self.inner) <= 0:
      raise ValueError(f"--bin.inner {self.inner}: both extents must be > 0")
    if any(lo >= hi for lo, hi in zip(self.area_lo, self.area_hi)):
      raise ValueError(f"--bin.area-lo {self.area_lo} / --bin.area-hi {self.area_hi}: each lo must be < its hi")
    if self.wall_height <= 0 or self.wall <= 0 or self.floor < 0:
      raise ValueError(f"--bin: wall-height {self.wall_height} and wall {self.wall} must be > 0, floor "
                       f"{self.floor} >= 0")

  def top(self) -> float:
    """Height of the walls' top [m]."""
    return self.floor + self.wall_height


def grid_cells(cfg: BinCfg, largest: float) -> list[tuple[float, float]]:
  """The centres (x, y) of the layout grid's cells for objects no wider than `largest` [m]."""
  cell = largest + cfg.gap
  counts = [int((hi - lo) // cell) for lo, hi in zip(cfg.area_lo, cfg.area_hi)]
  starts = [lo + ((hi - lo) - n * cell + cell) / 2 for lo, hi, n in zip(cfg.area_lo, cfg.area_hi, counts)]
  return [(starts[0] + i * cell, starts[1] + j * cell) for i in range(counts[0]) for j in range(counts[1])]


def slot_objects(num_envs: int, num_slots: int, set_size: int) -> list[list[int]]:
  """[W][N] the set index of each world's slots: (w * N + k) mod K."""
  return [[(w * num_slots + k) % set_size for k in range(num_slots)] for w in range(num_envs)]


def check_binpack(task: GraspTaskCfg, bin_cfg: BinCfg, num_objects: int) -> list[ObjectMesh]:
  """The object set, after refusing a scene that cannot be built (errors name the flag)."""
  if num_objects < 1:
    raise ValueError(f"--objects {num_objects}: must be >= 1")
  if task.action != "palm":
    raise ValueError(f"--action {task.action}: bin packing's state machine drives the palm action space ('palm')")
  objects = load_objects(task.objects, dir_flag="--objects-dir")
  if num_objects > len(objects):
    raise ValueError(f"--objects {num_objects}: the object set holds only {len(objects)} (a world's objects are "
                     "distinct): lower --objects or use a larger set")
  largest = max(obj.size for obj in objects)
  cells = len(grid_cells(bin_cfg, largest))
  if num_objects > cells:
    raise ValueError(f"--objects {num_objects}: at most {cells} fit on the table ({largest + bin_cfg.gap:.3f} m "
                     f"cells, the set's largest object {largest:.3f} m plus --bin.gap, over --bin.area-lo "
                     f"{bin_cfg.area_lo} to --bin.area-hi {bin_cfg.area_hi}); lower --objects or "
                     "--env.objects.size-range")
  return objects


def _scene_with_bin(task: GraspTaskCfg, b: BinCfg) -> mujoco.MjSpec:
  spec = scene_spec(task)
  (cx, cy), (ix, iy), t = b.center, b.inner, b.wall
  rgba = (0.3, 0.5, 0.8, 1.0)
  body = spec.worldbody
  body.add_geom(name="bin_floor", type=mujoco.mjtGeom.mjGEOM_BOX, size=(ix / 2 + t, iy / 2 + t, b.floor / 2),
                pos=(cx, cy, b.floor / 2), rgba=rgba)
  z = b.floor + b.wall_height / 2
  for name, size, pos in (("bin_wall_x0", (t / 2, iy / 2 + t, b.wall_height / 2), (cx - ix / 2 - t / 2, cy, z)),
                          ("bin_wall_x1", (t / 2, iy / 2 + t, b.wall_height / 2), (cx + ix / 2 + t / 2, cy, z)),
                          ("bin_wall_y0", (ix / 2, t / 2, b.wall_height / 2), (cx, cy - iy / 2 - t / 2, z)),
                          ("bin_wall_y1", (ix / 2, t / 2, b.wall_height / 2), (cx, cy + iy / 2 + t / 2, z))):
    body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX, size=size, pos=pos, rgba=rgba)
  return spec


def _slot_entity(objects: list[ObjectMesh], used: list[int], density: float) -> VariantEntityCfg:
  """Entity of one slot: only the objects its worlds hold (`used`, world order) are its variants."""
  names = sorted(set(used))
  variants = {objects[i].name: (lambda o=objects[i]: object_spec(o, density)) for i in names}
  order = {i: n for n, i in enumerate(names)}
  return VariantEntityCfg(variants=variants, assignment=lambda num_envs: [order[i] for i in used[:num_envs]])


def make_binpack_env_cfg(task: GraspTaskCfg, bin_cfg: BinCfg, num_envs: int, num_objects: int,
                         device: str = "cpu"):
  """The play-mode env config of `task` (no randomization, endless episodes) with `num_objects` object
  slots, the bin, and contact buffers sized for them; nothing ends an episode (a held success would reset
  every object of the world)."""
  objects = check_binpack(task, bin_cfg, num_objects)
  cfg = make_env_cfg(task, num_envs, play=True, device=device)
  table = slot_objects(num_envs, num_objects, len(objects))
  entities = cfg.scene.entities
  entities[SCENE_ENTITY].spec_fn = lambda: _scene_with_bin(task, bin_cfg)
  for k in range(num_objects):
    entities[slot_name(k)] = _slot_entity(objects, [row[k] for row in table], task.objects.density)
  del cfg.events["wrench"]  # no disturbance in deployment (and it was built for slot 0 alone)
  never = {**cfg.terminations[SUCCESS_TERM].params, "hold_s": math.inf}
  cfg.terminations = {"time_out": cfg.terminations["time_out"],
                      SUCCESS_TERM: TerminationTermCfg(func=mdp.success_hold, time_out=True, params=never)}
  base = solver_settings("cuda", task.nconmax, task.njmax)  # the grasp task's pre-tuning sizes: its arm and hand
  cfg.sim.nconmax = base.nconmax + bin_cfg.contacts_per_object * num_objects
  cfg.sim.njmax = base.njmax + bin_cfg.rows_per_object * num_objects
  return cfg


class TargetObject:
  """Each world's target slot, read as one entity: `data.root_link_*_w` [W, ...] gathered over the slots."""

  def __init__(self, env: BinpackEnv) -> None:
    self.env = env
    self.slot = torch.zeros(env.num_envs, dtype=torch.long, device=env.device)  # [W] int64

  @property
  def data(self) -> SimpleNamespace:
    env, rows = self.env, torch.arange(self.env.num_envs, device=self.env.device)
    fields = ("root_link_pos_w", "root_link_quat_w", "root_link_lin_vel_w", "root_link_ang_vel_w")
    stacked = {f: torch.stack([getattr(e.data, f) for e in env.slots], dim=1)[rows, self.slot] for f in fields}
    return SimpleNamespace(**stacked)

  @property
  def object_index(self) -> torch.Tensor:
    """[W] int64 the set index of each world's target."""
    return self.env.slot_index.gather(1, self.slot.unsqueeze(1)).squeeze(1)


class BinpackEnv(GraspEnv):
  """The grasp env over the bin-packing scene: `slots` (the N object entities), `slot_index` [W, N] (their
  set indices), `binpack_target` (each world's target slot: the policy's observed object), `object_positions`,
  `in_bin`, `on_table`. Every reset lays its worlds' objects out anew."""

  def __init__(self, cfg, device: str, task: GraspTaskCfg, bin_cfg: BinCfg, num_objects: int,
               seed: int = 0) -> None:
    if task.backend != "warp":
      raise ValueError(f"--env.backend {task.backend}: bin packing films its table with the viewer camera, "
                       "which MuJoCo Warp renders; use --env.backend warp")
    self.bin_cfg, self.num_slots = bin_cfg, num_objects
    self._table = task.table
    objects = load_objects(task.objects)
    self._sizes = torch.tensor([o.size for o in objects])
    self._cells = torch.tensor(grid_cells(bin_cfg, float(self._sizes.max())))  # [C, 2]
    self._layout_rng = torch.Generator().manual_seed(seed)
    self.binpack_target = None  # the managers built in super().__init__ read entity "object"
    super().__init__(cfg, device=device, goal=task.table.goal, success_threshold=task.rewards.success_threshold,
                     num_objects=len(objects), cpu_graph=task.cpu_graph)
    self.slots = [self.scene[slot_name(k)] for k in range(num_objects)]
    table = slot_objects(self.num_envs, num_objects, len(objects))
    self.slot_index = torch.tensor(table, device=self.device)  # [W, N] int64
    self.binpack_target = TargetObject(self)
    self.object_index = self.binpack_target.object_index

  def set_target(self, worlds: torch.Tensor, slots: torch.Tensor) -> None:
    """Make slot `slots[i]` the target of world `worlds[i]`."""
    self.binpack_target.slot[worlds] = slots
    self.object_index = self.binpack_target.object_index

  def _reset_idx(self, env_ids: torch.Tensor | None = None) -> None:
    super()._reset_idx(env_ids)
    if getattr(self, "slots", None) is not None:  # not while mjlab builds the env
      self._lay_out(torch.arange(self.num_envs, device=self.device) if env_ids is None else env_ids)

  def _lay_out(self, worlds: torch.Tensor) -> None:
    """Put `worlds`' objects at rest on a random choice of grid cells, each turned about z at random."""
    n, origins = len(worlds), self.scene.env_origins[worlds]
    cells = torch.stack([torch.randperm(len(self._cells), generator=self._layout_rng)[:self.num_slots]
                         for _ in range(n)])  # [n, N]
    yaw = torch.rand(n, self.num_slots, generator=self._layout_rng) * 2 * math.pi
    sizes = self._sizes[self.slot_index[worlds].cpu()]  # [n, N]
    for k, entity in enumerate(self.slots):
      xy = self._cells[cells[:, k]]
      z = self._table.top + sizes[:, k] / 2 + 0.005  # clear of the table at any orientation
      pos = torch.cat([xy, z.unsqueeze(-1)], dim=-1).to(self.device) + origins
      half = yaw[:, k].to(self.device) / 2
      quat = torch.stack([half.cos(), torch.zeros_like(half), torch.zeros_like(half), half.sin()], dim=-1)
      pose = torch.cat([pos, quat, torch.zeros(n, 6, device=self.device)], dim=-1)
      entity.write_root_state_to_sim(pose, env_ids=worlds)

  def object_positions(self) -> torch.Tensor:
    """[W, N, 3] every slot's object position, env frame."""
    return torch.stack([e.data.root_link_pos_w for e in self.slots], dim=1) - self.scene.env_origins.unsqueeze(1)

  def in_bin(self, pos: torch.Tensor) -> torch.Tensor:
    """[...] bool: positions [..., 3] (env frame) inside the bin, below its walls' top."""
    b = self.bin_cfg
    inside = [(pos[..., i] - b.center[i]).abs() < b.inner[i] / 2 for i in range(2)]
    return inside[0] & inside[1] & (pos[..., 2] > b.floor) & (pos[..., 2] < b.top())

  def on_table(self, pos: torch.Tensor) -> torch.Tensor:
    """[...] bool: positions [..., 3] (env frame) resting over the table top (neither fallen nor lifted)."""
    t = self._table
    inside = [(pos[..., i] - t.center[i]).abs() < t.size[i] / 2 for i in range(2)]
    return inside[0] & inside[1] & (pos[..., 2] > t.top) & (pos[..., 2] < t.top + 0.1)


def make_binpack_env(task: GraspTaskCfg, bin_cfg: BinCfg, num_envs: int, num_objects: int, device: str = "cpu",
                     seed: int = 0) -> BinpackEnv:
  """The bin-packing env of `task` (its kind decides the sensors, as in the grasp task)."""
  from disagg.tasks.quiet import building

  with building():
    cfg = make_binpack_env_cfg(task, bin_cfg, num_envs, num_objects, device=device)
    cfg.seed = seed
    return BinpackEnv(cfg, device=device, task=task, bin_cfg=bin_cfg, num_objects=num_objects, seed=seed)


def default_scene_task(task: GraspTaskCfg) -> GraspTaskCfg:
  """`task` with the bin-packing scene's default object sizes (`disagg binpack`'s without --env flags)."""
  return replace(task, objects=replace(task.objects, size_range=SIZE_RANGE))


def make_default_scene(task: GraspTaskCfg, num_envs: int, num_objects: int, device: str = "cpu",
                       seed: int = 0) -> BinpackEnv:
  """The bin-packing scene as `disagg binpack` builds it by default (its object sizes and bin): what
  `benchmarks/env_throughput.py` and `disagg plan --scene binpack` measure."""
  return make_binpack_env(default_scene_task(task), BinCfg(), num_envs, num_objects, device=device, seed=seed)


@dataclass
class MachineCfg:
  """DextrAH's deployment state machine (`kuka_allegro_state_machine.py`), per world."""

  lift_height: float = 0.45
  """The policy hands over once the object's (predicted) height exceeds this, env frame [m] (DextrAH's
  `obj_pos[2] > 0.45`, 0.2 m above its table top at 0.25, as ours)."""
  attempt_s: float = 10.0
  """An attempt whose object is not up this long after the policy engaged counts as not grasped and the
  arm goes home [s] (DextrAH leaves this timeout a TODO; 10 s is its episode length)."""
  carry_height: float = 0.5
  """Palm height where the carry ends, above the bin's centre, env frame [m] (a held object hangs ~0.1 m
  below the palm: clear of the walls' top at 0.26)."""
  release_tolerance: float = 0.03
  """The hand opens once the palm is this close to the carry's end [m] (DextrAH: 0.2, see docs/binpack.md)."""
  release_s: float = 0.6
  """How long the hand opens over the bin before going home [s] (DextrAH: until the index-thumb aperture
  exceeds 0.23 m, which this hand's open claw does not reach)."""
  home_tolerance: float = 0.1
  """The policy engages again once the palm is this close to home [m] (DextrAH's)."""
  settle_s: float = 1.0
  """Least time going home, so that a dropped object has come to rest before it is judged [s]."""
  motion_timeout_s: float = 5.0
  """A carry or return that has not arrived in this long moves on anyway [s]."""
  hand_filter: float = 0.1
  """Weight of each new policy synergy command in the filtered hand command the carry holds (DextrAH's EMA
  alpha)."""
  hold_radius: float = 0.15
  """The object counts as still held when the hand opens if it is this close to the palm [m]."""

  def __post_init__(self) -> None:
    for name in ("attempt_s", "release_tolerance", "release_s", "home_tolerance", "motion_timeout_s",
                 "hold_radius"):
      if not getattr(self, name) > 0:
        raise ValueError(f"--machine.{name.replace('_', '-')} {getattr(self, name)}: must be > 0")
    if not 0 < self.hand_filter <= 1:
      raise ValueError(f"--machine.hand-filter {self.hand_filter}: must be in (0, 1]")
