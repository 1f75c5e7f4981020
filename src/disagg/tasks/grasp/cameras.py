"""The depth camera and the stereo RGB pair: placement, rendering settings, and pixel post-processing.

Placement follows DextrAH's: beside the table (the robot's right), about 0.95 m from the grasp area, 0.2 m
above the table top, looking across it, 48 degrees of horizontal field of view, the image turned a quarter (image left
is up) so that its wide axis spans the table top and the goal 0.5 m above it: a lifted object stays in view. Depth leaves the simulator as uint16 millimetres,
clipped to the working range, with misses reading as far; RGB leaves as uint8.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np
import torch
from mjlab.sensor import CameraSensorCfg

RESOLUTIONS = {"80x60": (80, 60), "160x120": (160, 120), "320x240": (320, 240)}
"""Supported `--resolution` values, as (width, height)."""
DEPTH_CAMERA = "depth_cam"
"""Sensor name of the depth camera."""
STEREO_CAMERAS = ("left_cam", "right_cam")
"""Sensor names of the stereo pair, left then right."""
VIEWER_CAMERA = "viewer_cam"
"""Sensor name of the unobserved RGB camera used for videos."""
RENDER_GROUPS = (0, 1, 2)
"""Geom groups the cameras see: scene and object (0), robot visuals (2); collision shapes (3) stay hidden."""


def parse_resolution(resolution: str) -> tuple[int, int]:
  """'160x120' -> (160, 120); anything else is refused with the accepted values."""
  if resolution not in RESOLUTIONS:
    raise ValueError(f"--resolution {resolution}: must be one of {', '.join(RESOLUTIONS)}")
  return RESOLUTIONS[resolution]


@dataclass
class DepthNoiseCfg:
  """DextrAH's depth-image corruptions; every probability 0 turns that corruption off."""

  dropout_prob: float = 0.0
  """Probability that a pixel drops out (reads as far)."""
  random_pixel_prob: float = 0.0
  """Probability that a pixel reads a uniformly random depth."""
  correlated_std: float = 0.0
  """Std of the low-frequency additive noise field [m]."""
  correlated_cell: int = 8
  """Side of one cell of the low-frequency noise grid [px]."""
  stick_prob: float = 0.0
  """Probability that an image gets stick artifacts (thin lines of one random depth)."""
  num_sticks: int = 2
  """Sticks drawn into an image that gets them."""
  stick_max_length: float = 0.3
  """Longest stick, as a fraction of the image width."""
  stick_width: float = 1.0
  """Half-width of a stick [px]."""

  @property
  def enabled(self) -> bool:
    return (self.dropout_prob > 0 or self.random_pixel_prob > 0 or self.correlated_std > 0
            or self.stick_prob > 0)


@dataclass
class CameraCfg:
  """Where the cameras sit, what they see, and how depth is encoded."""

  resolution: str = "160x120"
  """Image size, WIDTHxHEIGHT: one of 80x60, 160x120, 320x240."""
  pos: tuple[float, float, float] = (0.5, -0.95, 0.45)
  """Camera position in the env frame [m] (the table centre is at (0.5, 0, 0.25), the goal at (0.5, 0, 0.75))."""
  look_at: tuple[float, float, float] = (0.5, 0.0, 0.5)
  """Point the camera looks at [m]: midway between the table top and the goal."""
  roll_deg: float = -90.0
  """Turn of the image about the optical axis [deg]: 0 keeps image up as world up; -90 (DextrAH's) puts
  world up at image left, so the image's wide axis frames the table-to-goal height."""
  horizontal_fov_deg: float = 48.0
  """Horizontal field of view [deg]."""
  stereo_baseline: float = 0.065
  """Distance between the two stereo cameras [m]."""
  near: float = 0.5
  """Depth clip minimum [m]."""
  far: float = 1.3
  """Depth clip maximum [m]; rays that hit nothing read this."""
  pos_jitter: float = 0.005
  """Per-reset camera position jitter, +/- per axis [m]."""
  rot_jitter_deg: float = 1.0
  """Per-reset camera roll/pitch/yaw jitter, +/- [deg]."""
  noise: DepthNoiseCfg = field(default_factory=DepthNoiseCfg)
  """Depth corruptions (off by default)."""
  textures: Path | None = None
  """Folder of PNG textures the RGB task draws its table top from at each reset (how often:
  `--env.randomization.*.table-texture`); None: the set shipped in disagg/tasks/grasp/assets/textures."""

  def __post_init__(self) -> None:
    parse_resolution(self.resolution)
    if not 0 < self.near < self.far:
      raise ValueError(f"--near {self.near} --far {self.far}: must satisfy 0 < near < far")
    if self.far * 1000 > np.iinfo(np.uint16).max:
      raise ValueError(f"--far {self.far}: must be below 65.5 m to fit uint16 millimetres")

  @property
  def size(self) -> tuple[int, int]:
    return parse_resolution(self.resolution)

  @property
  def fovy_deg(self) -> float:
    """MuJoCo's vertical field of view for the horizontal one and the aspect ratio."""
    width, height = self.size
    half = math.radians(self.horizontal_fov_deg) / 2
    return math.degrees(2 * math.atan(math.tan(half) * height / width))


def look_at_frame(pos: np.ndarray, target: np.ndarray, roll_deg: float = 0.0) -> np.ndarray:
  """Rotation (columns: camera x right, y up, z backward, as MuJoCo cameras) looking from pos to target,
  the image turned by `roll_deg` about the optical axis (positive: counter-clockwise as the image shows)."""
  back = pos - target
  back = back / np.linalg.norm(back)
  right = np.cross(np.array([0.0, 0.0, 1.0]), back)
  right = right / np.linalg.norm(right)
  up = np.cross(back, right)
  c, s = math.cos(math.radians(roll_deg)), math.sin(math.radians(roll_deg))
  return np.stack([c * right + s * up, c * up - s * right, back], axis=1)


def project(pos, quat, fovy_deg: float, size: tuple[int, int], points: np.ndarray) -> np.ndarray:
  """[M, 3] pixel column, pixel row (from the top-left corner) and depth along the optical axis [m] of
  world points [M, 3] seen by a camera at `pos` with orientation `quat` (w, x, y, z) and image `size`."""
  from scipy.spatial.transform import Rotation

  w, x, y, z = quat
  rot = Rotation.from_quat([x, y, z, w]).as_matrix()
  cam = (np.asarray(points, dtype=float) - np.asarray(pos)) @ rot  # [M, 3] in the camera frame
  depth = -cam[:, 2]
  width, height = size
  focal = (height / 2) / math.tan(math.radians(fovy_deg) / 2)
  return np.stack([width / 2 + focal * cam[:, 0] / depth, height / 2 - focal * cam[:, 1] / depth, depth], axis=1)


def _quat_from_matrix(rot: np.ndarray) -> tuple[float, float, float, float]:
  from scipy.spatial.transform import Rotation

  x, y, z, w = Rotation.from_matrix(rot).as_quat()
  return (float(w), float(x), float(y), float(z))


def camera_poses(cfg: CameraCfg, kind: str) -> dict[str, tuple[tuple[float, ...], tuple[float, ...]]]:
  """Camera name -> (position, quaternion w-x-y-z) for 'depth' or 'viewer' (one camera), 'stereo_rgb' (two)."""
  pos = np.asarray(cfg.pos, dtype=float)
  # the viewer films for people: upright
  rot = look_at_frame(pos, np.asarray(cfg.look_at, dtype=float), 0.0 if kind == "viewer" else cfg.roll_deg)
  quat = _quat_from_matrix(rot)
  if kind in ("depth", "viewer"):
    return {DEPTH_CAMERA if kind == "depth" else VIEWER_CAMERA: (tuple(pos), quat)}
  offsets = (-cfg.stereo_baseline / 2, cfg.stereo_baseline / 2)
  return {name: (tuple(pos + offset * rot[:, 0]), quat) for name, offset in zip(STEREO_CAMERAS, offsets)}


def add_cameras(spec: mujoco.MjSpec, cfg: CameraCfg, kind: str) -> None:
  """Add the task's cameras to `spec`'s worldbody (they belong to the scene entity, so DR can jitter them)."""
  width, height = cfg.size
  for name, (pos, quat) in camera_poses(cfg, kind).items():
    spec.worldbody.add_camera(name=name, pos=pos, quat=quat, fovy=cfg.fovy_deg, resolution=[width, height])


def camera_sensor_cfgs(cfg: CameraCfg, kind: str, entity: str, textures: bool = False) -> tuple[CameraSensorCfg, ...]:
  """Sensors rendering the cameras `add_cameras` put into entity `entity` (`textures`: with the
  materials' textures; MuJoCo Warp's render context has one setting for all of a model's cameras)."""
  width, height = cfg.size
  data_type = "depth" if kind == "depth" else "rgb"
  return tuple(
    CameraSensorCfg(name=name, camera_name=f"{entity}/{name}", width=width, height=height,
                    data_types=(data_type,), enabled_geom_groups=RENDER_GROUPS, use_shadows=False,
                    use_textures=textures)
    for name in camera_poses(cfg, kind)
  )


def metres_to_millimetres(depth: torch.Tensor, near: float, far: float) -> torch.Tensor:
  """Float metres -> uint16 millimetres in [near, far]; misses (<= 0, inf, nan) read far."""
  miss = ~torch.isfinite(depth) | (depth <= 0)
  depth = torch.where(miss, torch.full_like(depth, far), depth).clamp_(near, far)
  return torch.round(depth * 1000.0).to(torch.uint16)


def _stick_mask(num: int, height: int, width: int, cfg: DepthNoiseCfg, device) -> torch.Tensor:
  """[num, H, W] bool: thin segments of random position, direction and length."""
  ys = torch.arange(height, device=device, dtype=torch.float32).view(1, 1, height, 1)
  xs = torch.arange(width, device=device, dtype=torch.float32).view(1, 1, 1, width)
  shape = (num, cfg.num_sticks, 1, 1)
  x0 = torch.rand(shape, device=device) * width
  y0 = torch.rand(shape, device=device) * height
  angle = torch.rand(shape, device=device) * math.pi
  length = torch.rand(shape, device=device) * cfg.stick_max_length * width
  dx, dy = torch.cos(angle), torch.sin(angle)
  along = ((xs - x0) * dx + (ys - y0) * dy).clamp(min=0)
  along = torch.minimum(along, length)
  dist = torch.hypot(xs - (x0 + along * dx), ys - (y0 + along * dy))
  return (dist <= cfg.stick_width).any(dim=1)


def corrupt_depth(depth: torch.Tensor, cfg: DepthNoiseCfg, near: float, far: float) -> torch.Tensor:
  """Apply DextrAH's depth corruptions to float metres [N, 1, H, W]; returns a new tensor."""
  num, _, height, width = depth.shape
  device = depth.device
  depth = depth.clone()
  if cfg.correlated_std > 0:
    cells = (num, 1, max(1, height // cfg.correlated_cell) + 1, max(1, width // cfg.correlated_cell) + 1)
    coarse = torch.randn(cells, device=device) * cfg.correlated_std
    depth += torch.nn.functional.interpolate(coarse, size=(height, width), mode="bilinear",
                                             align_corners=True)
  if cfg.stick_prob > 0:
    sticks = _stick_mask(num, height, width, cfg, device).unsqueeze(1)
    sticks &= (torch.rand(num, 1, 1, 1, device=device) < cfg.stick_prob)
    stick_depth = near + torch.rand(num, 1, 1, 1, device=device) * (far - near)
    depth = torch.where(sticks, stick_depth.expand_as(depth), depth)
  if cfg.random_pixel_prob > 0:
    random_px = torch.rand_like(depth) < cfg.random_pixel_prob
    depth = torch.where(random_px, near + torch.rand_like(depth) * (far - near), depth)
  if cfg.dropout_prob > 0:
    depth = torch.where(torch.rand_like(depth) < cfg.dropout_prob, torch.full_like(depth, far), depth)
  return depth
