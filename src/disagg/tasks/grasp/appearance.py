"""Image randomization for the RGB cameras: per-world colours of the object, the table and the robot, a
table-top texture drawn from a folder of PNGs, and the key light's position and intensity.

Each is a reset-time mjlab event writing MuJoCo Warp's per-world model fields (`geom_rgba`, `mat_rgba`,
`mat_texid`, `light_pos`, `light_diffuse`), which its batch renderer reads per world. What it cannot vary
per world (see docs/image_randomization.md): texture pixels (one texture array shared by all worlds: a
world picks among them), textures on geoms without texture coordinates (our meshes and every primitive
but the plane, which is why the table top is a textured plane over the table box), the headlight, the
number and kind of lights, shadows and every other render-context switch.
"""

from __future__ import annotations

from pathlib import Path

import imageio.v2 as imageio
import mujoco
import numpy as np
import torch
from mjlab.managers.event_manager import EventTermCfg, requires_model_fields
from mjlab.managers.scene_entity_config import SceneEntityCfg
from mjlab.envs.mdp import dr

TEXTURES_DIR = Path(__file__).resolve().parent / "assets" / "textures"
"""The shipped texture set (written by scripts/make_textures.py), used when `--env.camera.textures` is unset."""
TABLE_RGBA = (0.55, 0.45, 0.35, 1.0)
"""The table's colour (box and top)."""
TABLE_TOP = "table_top"
"""Name of the visual plane on the table top and of its material: the geom the texture is drawn on."""
TOP_LIFT = 1e-4
"""Height of the textured plane over the table box [m]: above it so that rays hit the plane first, and
under a tenth of the depth image's millimetre."""
KEY_LIGHT = "key"
"""The scene's one light: a point light above the table."""
KEY_LIGHT_POS = (0.5, 0.0, 2.0)
"""Its position in the env frame [m]."""
TEXTURE_PREFIX = "table_tex_"
"""Name prefix of the folder's textures in the model."""
TEXTURES_FLAG = "--env.camera.textures"


def load_textures(folder: Path | None) -> list[np.ndarray]:
  """The folder's PNGs (sorted by name) as [H, W, 3] uint8; None: the shipped set. A missing or empty
  folder, or a PNG that does not read as an image, is refused with the flag and the path."""
  folder = TEXTURES_DIR if folder is None else Path(folder)
  if not folder.is_dir():
    raise ValueError(f"{TEXTURES_FLAG} {folder}: not a folder (it must hold .png textures)")
  paths = sorted(p for p in folder.iterdir() if p.suffix.lower() == ".png")
  if not paths:
    raise ValueError(f"{TEXTURES_FLAG} {folder}: holds no .png textures")
  images = []
  for path in paths:
    try:
      image = np.asarray(imageio.imread(path))
    except Exception as err:
      raise ValueError(f"{TEXTURES_FLAG} {folder}: cannot read {path.name} as an image ({err})") from err
    if image.ndim == 2:
      image = np.repeat(image[..., None], 3, axis=-1)
    if image.ndim != 3 or image.shape[-1] not in (3, 4) or image.dtype != np.uint8:
      raise ValueError(f"{TEXTURES_FLAG} {folder}: {path.name} is {image.shape} {image.dtype}; "
                       f"must be an 8-bit grey, RGB or RGBA image")
    images.append(np.ascontiguousarray(image[..., :3]))
  return images


def add_key_light(spec: mujoco.MjSpec) -> None:
  """A point light above the table: unlike a directional light, its position changes the shading."""
  spec.worldbody.add_light(name=KEY_LIGHT, pos=KEY_LIGHT_POS, type=mujoco.mjtLightType.mjLIGHT_POINT)


def add_table(spec: mujoco.MjSpec, center, size, top: float, textures: list[np.ndarray] | None) -> None:
  """The table box; with `textures`, also the folder's textures and a textured-to-be plane on its top
  (untextured at first, the table's colour: it looks as the box does until a reset draws a texture)."""
  half = (size[0] / 2, size[1] / 2, top / 2)
  spec.worldbody.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_BOX, size=half,
                          pos=(center[0], center[1], top / 2), rgba=TABLE_RGBA)
  if textures is None:
    return
  for k, image in enumerate(textures):
    height, width, _ = image.shape
    tex = spec.add_texture(name=f"{TEXTURE_PREFIX}{k}", type=mujoco.mjtTexture.mjTEXTURE_2D,
                           width=width, height=height, nchannel=3)
    tex.data = image.tobytes()
  spec.add_material(name=TABLE_TOP, rgba=TABLE_RGBA, texrepeat=(2.0, 2.0))
  spec.worldbody.add_geom(name=TABLE_TOP, type=mujoco.mjtGeom.mjGEOM_PLANE, size=(half[0], half[1], 0.01),
                          pos=(center[0], center[1], top + TOP_LIFT), material=TABLE_TOP, contype=0,
                          conaffinity=0, group=0)


def _env_ids(env, env_ids: torch.Tensor | None) -> torch.Tensor:
  return torch.arange(env.num_envs, device=env.device) if env_ids is None else env_ids.to(env.device, torch.long)


def _default(env, field: str, env_ids: torch.Tensor, ids: torch.Tensor) -> torch.Tensor:
  """[n, k, ...] the model's values of `field` before randomization (per world where mjlab keeps them so)."""
  value = env.sim.get_default_field(field)
  if field in env.sim.per_world_default_fields:
    return value[env_ids][:, ids]
  return value[ids].unsqueeze(0).expand(len(env_ids), *value[ids].shape)


_INDEX = {"geom_rgba": ("geom_ids", "geom_ids"), "mat_rgba": ("mat_ids", "material_ids")}
"""Field -> (the entity indexing's global ids, the selection's ids)."""


@requires_model_fields("geom_rgba", "mat_rgba")
def recolor(env, env_ids: torch.Tensor | None, strength: float, fields: tuple[str, ...],
            asset_cfg: SceneEntityCfg, shared: bool = False) -> None:
  """Blend the selected geoms' / materials' RGB toward a uniformly random colour: (1 - s) default + s c.
  s = 0 writes the model's colours back, 1 gives any colour. `shared`: one colour per world for every
  element (in every field); else one per element."""
  env_ids = _env_ids(env, env_ids)
  asset = env.scene[asset_cfg.name]
  colour = None
  for field in fields:
    global_ids, selected = _INDEX[field]
    ids = getattr(asset.indexing, global_ids)[getattr(asset_cfg, selected)].long()
    shape = (len(env_ids), 1 if shared else len(ids), 3)
    if colour is None or not shared:
      colour = torch.rand(shape, device=env.device)
    base = _default(env, field, env_ids, ids)[..., :3]
    grid_env, grid_id = torch.meshgrid(env_ids, ids, indexing="ij")
    getattr(env.sim.model, field)[grid_env, grid_id, :3] = (1 - strength) * base + strength * colour


@requires_model_fields("mat_texid")
def retexture(env, env_ids: torch.Tensor | None, prob: float, asset_cfg: SceneEntityCfg) -> None:
  """Give the selected materials, each with probability `prob`, a texture drawn uniformly from the
  entity's textures (as their RGB role); the others go back to the model's (none)."""
  env_ids = _env_ids(env, env_ids)
  asset = env.scene[asset_cfg.name]
  mats = asset.indexing.mat_ids[asset_cfg.material_ids].long()
  textures = asset.indexing.tex_ids[asset_cfg.texture_ids]
  shape = (len(env_ids), len(mats))
  pick = textures[torch.randint(0, len(textures), shape, device=env.device)]
  role = int(mujoco.mjtTextureRole.mjTEXROLE_RGB)
  base = _default(env, "mat_texid", env_ids, mats)[..., role]
  grid_env, grid_mat = torch.meshgrid(env_ids, mats, indexing="ij")
  textured = torch.rand(shape, device=env.device) < prob
  env.sim.model.mat_texid[grid_env, grid_mat, role] = torch.where(textured, pick.to(base.dtype), base)


@requires_model_fields("light_diffuse")
def light_intensity(env, env_ids: torch.Tensor | None, scale: tuple[float, float], asset_cfg: SceneEntityCfg) -> None:
  """Scale the selected lights' diffuse colour by one factor per world and light, drawn from `scale`
  (the same on the three channels: brighter or dimmer, not another hue)."""
  env_ids = _env_ids(env, env_ids)
  lights = env.scene[asset_cfg.name].indexing.light_ids[asset_cfg.light_ids].long()
  lo, hi = scale
  factor = lo + (hi - lo) * torch.rand(len(env_ids), len(lights), 1, device=env.device)
  grid_env, grid_light = torch.meshgrid(env_ids, lights, indexing="ij")
  env.sim.model.light_diffuse[grid_env, grid_light] = _default(env, "light_diffuse", env_ids, lights) * factor


def appearance_events(r, scene_entity: str, textured: bool) -> dict[str, EventTermCfg]:
  """The reset-time image randomization at ranges `r` (a `RandRanges`); every term is present even when
  its range is none, so that an ADR curriculum widening it finds the term."""
  table = SceneEntityCfg(scene_entity, geom_names=("table",),
                         material_names=(TABLE_TOP,) if textured else None)
  light = SceneEntityCfg(scene_entity, light_names=(KEY_LIGHT,))
  events = {
    "object_color": EventTermCfg(func=recolor, mode="reset", params={
      "strength": r.object_color, "fields": ("geom_rgba",), "asset_cfg": SceneEntityCfg("object", geom_names=(".*",))}),
    "robot_color": EventTermCfg(func=recolor, mode="reset", params={
      "strength": r.robot_color, "fields": ("mat_rgba",), "asset_cfg": SceneEntityCfg("robot", material_names=(".*",))}),
    "table_color": EventTermCfg(func=recolor, mode="reset", params={
      "strength": r.table_color, "fields": ("geom_rgba", "mat_rgba") if textured else ("geom_rgba",),
      "asset_cfg": table, "shared": True}),
    "light_pos": EventTermCfg(func=dr.light_pos, mode="reset", params={
      "ranges": (-r.light_pos, r.light_pos), "operation": "add", "asset_cfg": light}),
    "light_intensity": EventTermCfg(func=light_intensity, mode="reset", params={
      "scale": r.light_intensity, "asset_cfg": light}),
  }
  if textured:
    events["table_texture"] = EventTermCfg(func=retexture, mode="reset", params={
      "prob": r.table_texture,
      "asset_cfg": SceneEntityCfg(scene_entity, material_names=(TABLE_TOP,), texture_names=(f"{TEXTURE_PREFIX}.*",))})
  return events
