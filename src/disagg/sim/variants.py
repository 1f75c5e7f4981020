"""What classic MuJoCo needs of mjlab's per-world object variants, which are built for MuJoCo Warp: every
variant's mesh with a convex hull, a body bounding box that holds every world's variant, and no world
without a mesh in a mesh geom."""

from __future__ import annotations

import mujoco
import numpy as np

HULL_BODY = "disagg_mesh_hulls"
"""A static body that holds one geom per mesh no geom of the compiled scene uses (the variant objects'
meshes but the template's): MuJoCo compiles a mesh's convex hull only for a mesh a colliding geom uses, and
collides a mesh geom through its hull, so without it a world holding another variant collides a mesh that
has none (found: an object resting 1.5 cm into the table). Its geoms collide with nothing (their contact
bits are cleared after compiling); the body is the last, so no other body's or geom's index moves."""


def with_hulls(spec: mujoco.MjSpec) -> mujoco.MjSpec:
  """A copy of `spec` in which every mesh is used by a colliding geom (on `HULL_BODY`), so each has a hull."""
  spec = spec.copy()
  used = {g.meshname for g in spec.geoms if g.type == mujoco.mjtGeom.mjGEOM_MESH}
  unused = [mesh.name for mesh in spec.meshes if mesh.name not in used]
  if unused:
    body = spec.worldbody.add_body(name=HULL_BODY, pos=(0.0, 0.0, -100.0))
    for name in unused:
      body.add_geom(type=mujoco.mjtGeom.mjGEOM_MESH, meshname=name, contype=1, conaffinity=1, group=5)
  return spec


def _box_in_body(aabb: np.ndarray, pos: np.ndarray, quat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """The (low, high) corners [3] of the body-frame box around a geom's box `aabb` (centre, half sizes; geom
  frame) placed at `pos`, `quat` in its body."""
  signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T  # [8, 3]
  corners = aabb[:3] + signs * aabb[3:]
  rot = np.zeros(9)
  mujoco.mju_quat2Mat(rot, quat)
  world = corners @ rot.reshape(3, 3).T + pos
  return world.min(0), world.max(0)


def variant_bvh(model: mujoco.MjModel, per_world: dict[str, np.ndarray]) -> np.ndarray:
  """[nbvh, 6] `bvh_aabb` that holds every world's geoms: classic MuJoCo culls a body's geoms by its
  bounding-volume hierarchy, compiled for the template variant's meshes (MuJoCo Warp does not use it, so
  mjlab's variants leave it alone, and mjbatch keeps it as asset data, one for all worlds); a world holding
  a larger variant would miss contacts until the geom sinks into what it touches (found: 1.3 cm into the
  table). A node of a body with variant geoms gets the box around its geom's boxes in every world (an
  inner node: around all the body's geoms); a larger box culls less, never misses a contact, and each
  geom's own per-world box and radius still cull exactly."""
  nworld = per_world["geom_dataid"].shape[0]
  low_all = model.bvh_aabb[:, :3] - model.bvh_aabb[:, 3:]
  high_all = model.bvh_aabb[:, :3] + model.bvh_aabb[:, 3:]
  touched = np.zeros(model.nbvh, dtype=bool)
  varies = np.zeros(model.ngeom, dtype=bool)
  for name in ("geom_dataid", "geom_size", "geom_aabb", "geom_pos", "geom_quat"):
    values = per_world[name].reshape(nworld, model.ngeom, -1)
    varies |= (values != values[:1]).any(axis=(0, 2))
  for body in np.unique(model.geom_bodyid[varies]):
    geoms = np.flatnonzero(model.geom_bodyid == body)
    start, count = int(model.body_bvhadr[body]), int(model.body_bvhnum[body])
    for w in range(nworld):
      boxes = {int(g): _box_in_body(per_world["geom_aabb"][w, g].reshape(6), per_world["geom_pos"][w, g],
                                    per_world["geom_quat"][w, g]) for g in geoms}
      low = np.min([b[0] for b in boxes.values()], axis=0)
      high = np.max([b[1] for b in boxes.values()], axis=0)
      for node in range(start, start + count):
        lo, hi = boxes.get(int(model.bvh_nodeid[node]), (low, high))
        if not touched[node]:
          low_all[node], high_all[node], touched[node] = lo, hi, True
        low_all[node], high_all[node] = np.minimum(low_all[node], lo), np.maximum(high_all[node], hi)
  return np.concatenate([(low_all + high_all) / 2, (high_all - low_all) / 2], axis=1)


def check_variants(model: mujoco.MjModel, dataid: np.ndarray) -> None:
  """Refuse per-world meshes classic MuJoCo cannot hold: a mesh geom without a mesh in some world."""
  mesh = model.geom_type == mujoco.mjtGeom.mjGEOM_MESH
  empty = (dataid[:, mesh] < 0)
  if empty.any():
    world, slot = map(int, np.argwhere(empty)[0])
    geom = int(np.flatnonzero(mesh)[slot])
    raise ValueError(f"--env.backend mujoco: world {world} has no mesh in geom "
                     f"{mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, geom)!r} (its object has "
                     "fewer geoms than another); classic MuJoCo needs every world's objects to fill the same "
                     "geoms: use --env.backend warp")
