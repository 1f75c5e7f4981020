"""The object set: procedural shapes, folders of meshes, and clear errors for bad ones."""

import numpy as np
import pytest
import trimesh

from disagg.tasks.grasp.objects import (
  SHAPES, ObjectsCfg, ObjectSetError, load_objects, object_spec, procedural_objects)


def test_procedural_set_is_seeded_sized_and_cycles_shapes():
  cfg = ObjectsCfg(num_objects=140, seed=3)
  objects = procedural_objects(cfg)
  assert len(objects) == 140
  assert [o.name.split("_", 1)[1] for o in objects[: len(SHAPES)]] == list(SHAPES)
  extents = np.array([o.visual.extents.max() for o in objects])
  assert extents.min() >= 0.04 - 1e-9 and extents.max() <= 0.12 + 1e-9
  again = procedural_objects(cfg)
  assert all(np.allclose(a.visual.vertices, b.visual.vertices) for a, b in zip(objects, again))
  other = procedural_objects(ObjectsCfg(num_objects=140, seed=4))
  assert not np.allclose(objects[0].visual.vertices, other[0].visual.vertices)


def test_every_object_compiles_with_the_configured_density():
  for obj in procedural_objects(ObjectsCfg(num_objects=12)):
    model = object_spec(obj, density=500.0).compile()
    volume = obj.collision[0].volume
    assert model.body_mass[1] == pytest.approx(500.0 * volume, rel=1e-3)


def _write(folder, name, mesh):
  mesh.export(folder / name)


def test_folder_meshes_are_rescaled_into_the_size_range(tmp_path):
  _write(tmp_path, "big_box.obj", trimesh.creation.box(extents=(1.0, 2.0, 3.0)))
  _write(tmp_path, "ring.stl", trimesh.creation.annulus(r_min=0.2, r_max=0.5, height=0.1))
  (tmp_path / "notes.txt").write_text("not a mesh")
  objects = load_objects(ObjectsCfg(objects_dir=tmp_path))
  assert [o.name for o in objects] == ["big_box", "ring"]
  for obj in objects:
    assert 0.04 <= obj.visual.extents.max() <= 0.12
    assert obj.size == pytest.approx(obj.visual.extents.max())
  ring = objects[1]
  assert ring.collision[0].volume > ring.visual.volume, "a ring collides as its convex hull"


def test_empty_folder_is_refused(tmp_path):
  with pytest.raises(ObjectSetError, match="holds no"):
    load_objects(ObjectsCfg(objects_dir=tmp_path))


def test_missing_folder_is_refused(tmp_path):
  with pytest.raises(ObjectSetError, match="not a folder"):
    load_objects(ObjectsCfg(objects_dir=tmp_path / "nope"))


def test_unreadable_mesh_is_named(tmp_path):
  _write(tmp_path, "good.obj", trimesh.creation.box(extents=(1, 1, 1)))
  (tmp_path / "broken.stl").write_bytes(b"\x00\x01garbage")
  with pytest.raises(ObjectSetError, match="broken.stl"):
    load_objects(ObjectsCfg(objects_dir=tmp_path))


def test_flat_mesh_is_named_as_degenerate(tmp_path):
  flat = trimesh.Trimesh(vertices=[[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], faces=[[0, 1, 2], [1, 3, 2]])
  _write(tmp_path, "flat.obj", flat)
  with pytest.raises(ObjectSetError, match="degenerate mesh .*flat.obj"):
    load_objects(ObjectsCfg(objects_dir=tmp_path))


def test_bad_object_counts_and_sizes_are_refused():
  with pytest.raises(ValueError, match="--num-objects 0"):
    ObjectsCfg(num_objects=0)
  with pytest.raises(ValueError, match="--size-range"):
    ObjectsCfg(size_range=(0.1, 0.05))


def test_mesh_too_thin_for_the_size_range_is_named(tmp_path):
  _write(tmp_path, "sheet.obj", trimesh.creation.box(extents=(1.0, 1.0, 0.02)))
  with pytest.raises(ObjectSetError, match=r"sheet.obj cannot be scaled into --size-range \(0.04, 0.12\)"):
    load_objects(ObjectsCfg(objects_dir=tmp_path))
  with pytest.raises(ValueError, match="--min-thickness 0.05"):
    ObjectsCfg(min_thickness=0.05)
