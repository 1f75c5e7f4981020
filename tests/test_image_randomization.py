"""Image randomization of the stereo RGB task: what each term writes, read back from the model; what the
images show of it; none at ADR level 0 when the ranges say so; textures refused by name."""

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from disagg.tasks import make_env, task_cfg
from disagg.tasks.grasp import mdp
from disagg.tasks.grasp.appearance import TABLE_TOP, TEXTURES_DIR, load_textures
from disagg.tasks.grasp.cameras import STEREO_CAMERAS, camera_poses, project
from disagg.tasks.grasp.env_cfg import make_env_cfg
from disagg.tasks.grasp.randomization import IMAGE_FIELDS, RandomizationCfg, nominal

STEREO = "Disagg-Grasp-KukaAllegro-StereoRGB"
NUM_ENVS = 4
IMAGE_TERMS = ("object_color", "robot_color", "table_color", "table_texture", "light_pos", "light_intensity")
"""The event terms of the image randomization."""


def _cfg():
  """One object and no physics randomization, fixed cameras: the worlds differ only as the image
  randomization makes them; its ranges widen from none (ADR level 0) to the default terminal ones."""
  cfg = task_cfg(STEREO)
  cfg.camera.resolution = "80x60"
  cfg.camera.pos_jitter = cfg.camera.rot_jitter_deg = 0.0
  cfg.objects.num_objects = 1
  full = RandomizationCfg().terminal
  cfg.randomization.initial = nominal()
  cfg.randomization.terminal = replace(nominal(), **{name: getattr(full, name) for name in IMAGE_FIELDS})
  return cfg


@pytest.fixture(scope="module")
def env():
  return make_env(STEREO, NUM_ENVS, cfg=_cfg(), seed=0)


def _default(env, field: str) -> torch.Tensor:
  value = env.sim.get_default_field(field)
  return value if field in env.sim.per_world_default_fields else value.expand(env.num_envs, *value.shape)


def _image_fields(env) -> dict[str, torch.Tensor]:
  m = env.sim.model
  return {name: getattr(m, name).clone() for name in ("geom_rgba", "mat_rgba", "mat_texid", "light_pos",
                                                       "light_diffuse")}


def _left_images(env, only: str | None = None) -> torch.Tensor:
  """[N, 3, H, W] int16 left images after a reset that applies every image term, or only `only`."""
  events = env.event_manager
  saved = {name: dict(events.get_term_cfg(name).params) for name in IMAGE_TERMS}
  if only is not None:
    off = {"strength": 0.0, "prob": 0.0, "ranges": (0.0, 0.0), "scale": (1.0, 1.0)}
    for name in IMAGE_TERMS:
      if name != only:
        params = events.get_term_cfg(name).params
        params.update({k: v for k, v in off.items() if k in params})
  try:
    obs, _ = env.reset()
  finally:
    for name, params in saved.items():
      events.get_term_cfg(name).params.update(params)
  return obs["stereo_rgb"]["stereo_rgb"][:, 0].to(torch.int16)


def _changed(images: torch.Tensor) -> torch.Tensor:
  """[H, W] bool: pixels where some world's image differs from world 0's."""
  return (images[1:] != images[:1]).any(dim=1).any(dim=0)


def _box_mask(points: np.ndarray, shape, margin: int) -> torch.Tensor:
  """[H, W] bool: the pixel box around the left camera's projections of world `points` [M, 3]."""
  cfg = _cfg().camera
  pos, quat = camera_poses(cfg, "stereo_rgb")[STEREO_CAMERAS[0]]
  u, v, _ = project(pos, quat, cfg.fovy_deg, cfg.size, points).T
  mask = torch.zeros(shape, dtype=torch.bool)
  mask[max(0, int(v.min()) - margin):int(math.ceil(v.max())) + margin + 1,
       max(0, int(u.min()) - margin):int(math.ceil(u.max())) + margin + 1] = True
  return mask


def test_default_image_ranges_are_dextrahs_whatever_the_adr_level():
  r = RandomizationCfg()
  for alpha in (0.0, 0.5, 1.0):
    ranges = r.ranges_at(alpha)
    for name in IMAGE_FIELDS:
      assert getattr(ranges, name) == getattr(r.terminal, name), (name, alpha)
  assert r.terminal.object_color == 1.0 and r.terminal.table_texture == 1.0
  none = nominal()
  assert all(getattr(none, name) in (0.0, (1.0, 1.0)) for name in IMAGE_FIELDS)
  with pytest.raises(ValueError, match=r"object-color 1.5: must lie in \[0, 1\]"):
    replace(none, object_color=1.5)


def test_only_envs_whose_policy_sees_rgb_randomize_images():
  for name, play, has in ((STEREO, False, True), (STEREO, True, False),
                          ("Disagg-Grasp-KukaAllegro-Depth", False, False)):
    cfg = task_cfg(name)
    cfg.objects.num_objects = 1
    events = make_env_cfg(cfg, 2, play=play).events
    assert all((term in events) == has for term in IMAGE_TERMS), (name, play)


def test_a_bad_textures_folder_is_refused_by_name(tmp_path):
  cfg = task_cfg(STEREO)
  cfg.camera.textures = tmp_path / "missing"
  with pytest.raises(ValueError, match=r"--env.camera.textures .*missing: not a folder"):
    make_env_cfg(cfg, 1)
  with pytest.raises(ValueError, match=r"--env.camera.textures .*: holds no .png textures"):
    load_textures(tmp_path)
  (tmp_path / "broken.png").write_bytes(b"not a png")
  with pytest.raises(ValueError, match=r"cannot read broken.png"):
    load_textures(tmp_path)
  shipped = load_textures(None)
  assert len(shipped) == len(list(TEXTURES_DIR.glob("*.png"))) >= 4
  assert all(t.dtype == np.uint8 and t.shape[-1] == 3 for t in shipped)


def test_nothing_changes_at_adr_level_0_when_the_ranges_start_at_none(env):
  env.set_adr_progress(0.0)
  obs, _ = env.reset()
  for name, value in _image_fields(env).items():
    assert torch.equal(value, _default(env, name).to(value.dtype)), name
  images = obs["stereo_rgb"]["stereo_rgb"]
  assert torch.equal(images, images[:1].expand_as(images)), "identical worlds render identical images"


def test_colours_texture_and_light_differ_across_worlds_and_change_across_resets(env):
  env.set_adr_progress(1.0)
  r = _cfg().randomization.terminal
  env.reset()
  first = _image_fields(env)
  scene, robot, obj = env.scene["table"], env.scene["robot"], env.scene["object"]
  rgb = first["geom_rgba"][..., :3]
  object_rgb = rgb[:, obj.indexing.geom_ids]
  assert object_rgb.std(dim=0).min() > 0.05, "object colours differ between worlds"
  robot_mats = robot.indexing.mat_ids.long()
  base = _default(env, "mat_rgba")[:, robot_mats, :3]
  blend = (first["mat_rgba"][:, robot_mats, :3] - (1 - r.robot_color) * base) / r.robot_color
  assert ((blend >= -1e-5) & (blend <= 1 + 1e-5)).all(), "robot colours are a blend with strength robot_color"
  assert first["mat_rgba"][:, robot_mats, :3].std(dim=0).min() > 0.01
  table_geom = scene.indexing.geom_ids[scene.geom_names.index("table")]
  top_mat = scene.indexing.mat_ids[scene.material_names.index(TABLE_TOP)]
  assert torch.allclose(rgb[:, table_geom], first["mat_rgba"][:, top_mat, :3]), "box and top share a colour"
  texids = first["mat_texid"][:, top_mat, 1]
  assert set(texids.tolist()) <= set(scene.indexing.tex_ids.tolist()) and len(set(texids.tolist())) > 1
  light = scene.indexing.light_ids.long()
  offset = first["light_pos"][:, light] - _default(env, "light_pos")[:, light]
  assert offset.abs().max() <= r.light_pos + 1e-5 and offset.std(dim=0).min() > 0.05
  factor = first["light_diffuse"][:, light] / _default(env, "light_diffuse")[:, light]
  assert torch.allclose(factor, factor[..., :1].expand_as(factor)), "one factor on the three channels"
  lo, hi = r.light_intensity
  assert ((factor >= lo - 1e-5) & (factor <= hi + 1e-5)).all() and factor.std() > 0.05
  env.reset()
  second = _image_fields(env)
  for name in first:
    assert not torch.equal(first[name], second[name]), f"{name} is drawn again at each reset"


def test_the_images_of_two_worlds_differ_where_the_randomization_says(env):
  env.set_adr_progress(1.0)
  t = _cfg().table
  size = _cfg().objects.size_range[1]
  obj = mdp.object_pos(env)[0].cpu().numpy()
  corners = np.array([(t.center[0] + sx * t.size[0] / 2, t.center[1] + sy * t.size[1] / 2, t.top)
                      for sx in (-1, 1) for sy in (-1, 1)])
  shape = _left_images(env, "object_color").shape[-2:]
  object_box = _box_mask(obj + size * np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1)
                                               for sz in (-1, 1)]), shape, margin=1)
  table_box = _box_mask(corners, shape, margin=1)
  changed = _changed(_left_images(env, "object_color"))
  assert changed.any() and not (changed & ~object_box).any(), "object colour: only object pixels change"
  changed = _changed(_left_images(env, "table_texture"))
  assert changed.sum() > 0.1 * changed.numel() and not (changed & ~table_box).any(), "texture: the table top"
  images = _left_images(env, "light_intensity")
  lit = (images[0] > 0).any(dim=0)
  assert _changed(images)[lit].float().mean() > 0.5, "light: most of what is lit"
  assert _changed(_left_images(env, "robot_color")).any()
