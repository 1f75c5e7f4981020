"""The object set: a seeded procedural set of convex shapes, or a folder of OBJ/STL meshes.

Every object is a mesh (primitives included) so that mjlab's per-world variants can swap one object for
another in each world; worlds take objects round-robin over the run's global env index (env g holds
object g mod K), so S simulators of E envs each cover the whole set once S * E >= K.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Literal

import mujoco
import numpy as np
import trimesh
from mjlab.entity import EntityCfg
from mjlab.entity.variants import VariantEntityCfg

SHAPES = ("cuboid", "cylinder", "sphere", "capsule", "ellipsoid", "hull")
"""Procedural shape families, taken in turn."""
MESH_SUFFIXES = (".obj", ".stl")
"""File types `--objects` loads."""
OBJECT_BODY = "object"
"""Name of the object's body inside its entity."""
CONTACT_PRIORITY = 1
"""Contact priority of the object's geoms: above the table's and the robot's (0), so MuJoCo gives every
contact of the object the object's own friction instead of the larger of the two geoms' values."""


class ObjectSetError(ValueError):
  """A bad object folder or mesh; the message names the path."""


@dataclass
class ObjectsCfg:
  """Which objects the worlds hold."""

  num_objects: int = 140
  """Size of the procedural set (ignored when `objects_dir` is set)."""
  objects_dir: Path | None = None
  """A folder of OBJ/STL meshes to use instead of the procedural set."""
  seed: int = 0
  """Seed of the procedural shapes and of the sizes given to folder meshes."""
  size_range: tuple[float, float] = (0.04, 0.12)
  """Largest extent of an object [m]; folder meshes are rescaled into it."""
  density: float = 500.0
  """Object density [kg/m^3]."""
  collision: Literal["hull", "coacd"] = "hull"
  """Collision geometry of folder meshes: one convex hull, or a CoACD convex decomposition."""
  coacd_threshold: float = 0.08
  """CoACD concavity threshold (smaller: more, tighter parts)."""
  max_hull_points: int = 16
  """Points sampled for a procedural random convex hull."""
  min_volume: float = 1e-9
  """Convex-hull volume [m^3] under which a mesh counts as degenerate (flat or a line)."""
  min_thickness: float = 0.003
  """Thinnest extent [m] a mesh may have at the smallest size of `size_range` (thinner: no grasp)."""

  def __post_init__(self) -> None:
    if self.num_objects < 1:
      raise ValueError(f"--num-objects {self.num_objects}: must be >= 1")
    lo, hi = self.size_range
    if not 0 < lo <= hi:
      raise ValueError(f"--size-range {self.size_range}: must satisfy 0 < min <= max")
    if self.density <= 0:
      raise ValueError(f"--density {self.density}: must be > 0")
    if not 0 <= self.min_thickness <= lo:
      raise ValueError(f"--min-thickness {self.min_thickness}: must lie in [0, {lo}] (the smallest size)")


@dataclass
class ObjectMesh:
  """One object: a render mesh, its collision parts, and its largest extent."""

  name: str
  visual: trimesh.Trimesh
  collision: list[trimesh.Trimesh]
  size: float


def _procedural_mesh(shape: str, size: float, rng: np.random.Generator, hull_points: int) -> trimesh.Trimesh:
  aspect = rng.uniform(0.5, 1.0, size=3)
  if shape == "cuboid":
    mesh = trimesh.creation.box(extents=aspect)
  elif shape == "cylinder":
    mesh = trimesh.creation.cylinder(radius=aspect[0] / 2, height=aspect[1], sections=24)
  elif shape == "sphere":
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
  elif shape == "capsule":
    mesh = trimesh.creation.capsule(height=aspect[1], radius=aspect[0] / 2, count=(12, 12))
  elif shape == "ellipsoid":
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
    mesh.apply_scale(aspect)
  else:  # points on a stretched sphere: an irregular but stocky convex blob
    directions = rng.normal(size=(hull_points, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    mesh = trimesh.PointCloud(0.5 * directions * aspect).convex_hull
  return _normalize(mesh, size)


def _normalize(mesh: trimesh.Trimesh, size: float) -> trimesh.Trimesh:
  """Centre the mesh's bounding box at the origin and scale its largest extent to `size`."""
  mesh = mesh.copy()
  mesh.apply_translation(-mesh.bounds.mean(axis=0))
  mesh.apply_scale(size / float(np.max(mesh.extents)))
  return mesh


def procedural_objects(cfg: ObjectsCfg) -> list[ObjectMesh]:
  """`cfg.num_objects` convex shapes, cycling through `SHAPES`, reproducible from `cfg.seed`."""
  rng = np.random.default_rng(cfg.seed)
  objects = []
  for i in range(cfg.num_objects):
    shape = SHAPES[i % len(SHAPES)]
    size = float(rng.uniform(*cfg.size_range))
    mesh = _procedural_mesh(shape, size, rng, cfg.max_hull_points)
    objects.append(ObjectMesh(f"{i:03d}_{shape}", mesh, [mesh], size))
  return objects


def _load_mesh(path: Path, cfg: ObjectsCfg) -> trimesh.Trimesh:
  try:
    mesh = trimesh.load(path, force="mesh")
  except Exception as err:
    raise ObjectSetError(f"cannot read mesh {path}: {err}") from err
  if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
    raise ObjectSetError(f"degenerate mesh {path}: it has no triangles")
  if not np.all(np.isfinite(mesh.vertices)):
    raise ObjectSetError(f"degenerate mesh {path}: it has non-finite vertices")
  extent = float(np.max(mesh.extents))
  if extent <= 0:
    raise ObjectSetError(f"degenerate mesh {path}: all its vertices coincide")
  try:
    hull_volume = mesh.convex_hull.volume / extent**3
  except Exception as err:
    raise ObjectSetError(f"degenerate mesh {path}: no convex hull ({err})") from err
  if hull_volume * cfg.size_range[0] ** 3 < cfg.min_volume:
    raise ObjectSetError(f"degenerate mesh {path}: it is flat (convex hull has no volume)")
  thinnest = float(np.min(mesh.extents)) / extent * cfg.size_range[0]
  if thinnest < cfg.min_thickness:
    raise ObjectSetError(
      f"mesh {path} cannot be scaled into --size-range {cfg.size_range}: at {cfg.size_range[0]} m its "
      f"thinnest extent is {thinnest * 1000:.1f} mm, under --min-thickness {cfg.min_thickness} m")
  return mesh


def _decompose(mesh: trimesh.Trimesh, path: Path, cfg: ObjectsCfg) -> list[trimesh.Trimesh]:
  if cfg.collision == "hull":
    return [mesh.convex_hull]
  try:
    import coacd
  except ImportError as err:
    raise ObjectSetError("--collision coacd needs the coacd package: pip install 'disagg[decomp]'") from err
  parts = coacd.run_coacd(coacd.Mesh(mesh.vertices, mesh.faces), threshold=cfg.coacd_threshold)
  hulls = [trimesh.Trimesh(v, f).convex_hull for v, f in parts]
  if not hulls:
    raise ObjectSetError(f"degenerate mesh {path}: convex decomposition returned no parts")
  return hulls


def folder_objects(cfg: ObjectsCfg, dir_flag: str = "--objects") -> list[ObjectMesh]:
  """Every OBJ/STL mesh in `cfg.objects_dir`, sorted by name, rescaled into `cfg.size_range`; `dir_flag`: the
  command's flag that named the folder."""
  folder = Path(cfg.objects_dir)
  if not folder.is_dir():
    raise ObjectSetError(f"{dir_flag} {folder}: not a folder")
  paths = sorted(p for p in folder.iterdir() if p.suffix.lower() in MESH_SUFFIXES)
  if not paths:
    raise ObjectSetError(f"{dir_flag} {folder}: holds no {'/'.join(MESH_SUFFIXES)} meshes")
  rng = np.random.default_rng(cfg.seed)
  objects = []
  for path in paths:
    size = float(rng.uniform(*cfg.size_range))
    mesh = _normalize(_load_mesh(path, cfg), size)
    objects.append(ObjectMesh(path.stem, mesh, _decompose(mesh, path, cfg), size))
  return objects


def load_objects(cfg: ObjectsCfg, dir_flag: str = "--objects") -> list[ObjectMesh]:
  """The object set `cfg` names, validated (errors name the offending file, or `dir_flag` and the folder)."""
  return folder_objects(cfg, dir_flag) if cfg.objects_dir is not None else procedural_objects(cfg)


def _add_mesh(spec: mujoco.MjSpec, name: str, mesh: trimesh.Trimesh) -> None:
  spec.add_mesh(name=name, uservert=mesh.vertices.astype(np.float32).ravel().tolist(),
                userface=mesh.faces.astype(np.int32).ravel().tolist())


def object_spec(obj: ObjectMesh, density: float) -> mujoco.MjSpec:
  """A free body with the object's meshes: convex parts collide, the render mesh is seen by cameras."""
  spec = mujoco.MjSpec()
  body = spec.worldbody.add_body(name=OBJECT_BODY)
  body.add_freejoint(name="object_joint")
  single = len(obj.collision) == 1 and obj.collision[0] is obj.visual
  if not single:
    _add_mesh(spec, f"{obj.name}_visual", obj.visual)
    body.add_geom(name="visual", type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"{obj.name}_visual",
                  contype=0, conaffinity=0, density=0.0, group=0, rgba=(0.8, 0.4, 0.2, 1.0))
  for k, part in enumerate(obj.collision):
    _add_mesh(spec, f"{obj.name}_c{k}", part)
    body.add_geom(name=f"collision_{k}", type=mujoco.mjtGeom.mjGEOM_MESH,
                  meshname=f"{obj.name}_c{k}", density=density, group=0 if single else 3,
                  rgba=(0.8, 0.4, 0.2, 1.0), condim=4, priority=CONTACT_PRIORITY)
  return spec


def object_indices(num_envs: int, num_objects: int, env_offset: int = 0) -> list[int]:
  """The object of each of `num_envs` worlds whose first is env `env_offset` of the run: (offset + i) mod K."""
  return [(env_offset + i) % num_objects for i in range(num_envs)]


def round_robin(num_objects: int, env_offset: int = 0) -> Callable[[int], list[int]]:
  """World i holds object (env_offset + i) mod `num_objects`."""
  return lambda num_envs: object_indices(num_envs, num_objects, env_offset)


def objects_entity_cfg(objects: list[ObjectMesh], density: float, env_offset: int = 0) -> EntityCfg:
  """One object entity whose mesh differs per world (mjlab `VariantEntityCfg`)."""
  variants = {obj.name: (lambda o=obj: object_spec(o, density)) for obj in objects}
  return VariantEntityCfg(variants=variants, assignment=round_robin(len(objects), env_offset))
