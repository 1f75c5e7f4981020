"""The student's image augmentation during distillation (NVlabs/DEXTRAH `distillation/rgb_augs.py`,
`depth_augs.py`), on the learner's device, per env, from its own seeded generator; never at eval or export
(only the distiller holds an `Augmenter`; `Student.deploy_step` sees the frames as rendered).

RGB, in DEXTRAH's order: per env, drawn at each episode start with probability `color_prob`, a saturation,
a contrast, a brightness factor and a hue shift (each clamped as DEXTRAH's kernels do, to [0, the image's
own per-channel maximum]); then per env and step with probability `blur_prob` a motion blur (a line kernel
of a random size, angle and direction, blended 0.7 / 0.3 with the frame). Both views of an env share its
colour parameters (one camera pair); the blur is drawn per view, as DEXTRAH draws it per image.
Depth (uint16 mm): stereo-like correlated noise (a random sub-pixel shift per pixel and disparity
quantization), then pixel dropout and random-value blobs, then random sticks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F


@dataclass
class AugmentCfg:
  """The student's image augmentation in distillation (DextrAH-RGB's values)."""

  rgb: bool = True
  """Augment the student's uint8 RGB groups (DEXTRAH's `--data_aug`; its README trains without it)."""
  depth: bool = True
  """Augment the student's uint16 depth groups (DEXTRAH's `aug_depth`), if it reads any."""
  color_prob: float = 1.0
  """Probability that an episode gets colour jitter."""
  saturation: float = 0.5
  """Saturation factor in 1 +- this."""
  contrast: float = 0.5
  """Contrast factor in 1 +- this."""
  brightness: float = 0.5
  """Brightness factor in 1 +- this."""
  hue: float = 0.15
  """Hue shift in +- this (a fraction of the colour circle)."""
  blur_prob: float = 0.1
  """Probability per view and step of a motion blur."""
  blur_alpha: float = 0.7
  """Weight of the blurred frame in the blend."""
  dropout_prob: float = 0.0125 / 4
  """Depth: probability per pixel of a dropout (0) and, again, of a random-depth 2x2 blob."""
  stick_prob: float = 0.001 / 4
  """Depth: probability per pixel that a random stick (up to 18 px long, 3 px wide) starts there."""
  sigma_shift: float = 0.5
  """Depth: std of the per-pixel sub-pixel shift [px] of the correlated noise."""
  sigma_disparity: float = 1.0 / 6.0
  """Depth: std of the disparity noise before quantization."""
  near_m: float = 0.5
  """Depth: random values are drawn in [near, far] [m]."""
  far_m: float = 1.3
  """Depth: see near_m."""

  def __post_init__(self) -> None:
    for name in ("color_prob", "blur_prob", "blur_alpha", "dropout_prob", "stick_prob"):
      if not 0.0 <= getattr(self, name) <= 1.0:
        raise ValueError(f"--distill.augment.{name.replace('_', '-')} {getattr(self, name)}: must lie in [0, 1]")
    for name in ("saturation", "contrast", "brightness", "hue", "sigma_shift", "sigma_disparity"):
      if getattr(self, name) < 0:
        raise ValueError(f"--distill.augment.{name.replace('_', '-')} {getattr(self, name)}: must be >= 0")
    if not 0 <= self.near_m < self.far_m:
      raise ValueError(f"--distill.augment.near-m {self.near_m}, far-m {self.far_m}: need 0 <= near < far")


BLUR_SIZES = (9, 11, 13, 15, 17)
"""DEXTRAH's motion-blur kernel sizes."""
DISPARITY_BASELINE, DISPARITY_STEP = 35130.0, 8.0
"""DEXTRAH's correlated-noise constants (depth in m -> disparity units, quantization step)."""


def _gray(x: torch.Tensor) -> torch.Tensor:
  return (0.299 * x[:, 0] + 0.587 * x[:, 1] + 0.114 * x[:, 2]).unsqueeze(1)


def rgb_to_hsv(x: torch.Tensor) -> torch.Tensor:
  r, g, b = x.unbind(1)
  maxc, minc = x.amax(1), x.amin(1)
  span = maxc - minc
  s = span / torch.where(maxc > 0, maxc, torch.ones_like(maxc))
  d = torch.where(span > 0, span, torch.ones_like(span))
  h = torch.where(maxc == r, (g - b) / d, torch.where(maxc == g, 2.0 + (b - r) / d, 4.0 + (r - g) / d))
  h = torch.where(span > 0, (h / 6.0) % 1.0, torch.zeros_like(h))
  return torch.stack([h, s, maxc], 1)


def hsv_to_rgb(x: torch.Tensor) -> torch.Tensor:
  """The closed form f(n) = v - v s max(0, min(k, 4 - k, 1)), k = (n + 6 h) mod 6; (r, g, b) = f(5, 3, 1)."""
  h, s, v = x.unbind(1)

  def f(n: float) -> torch.Tensor:
    k = (n + 6.0 * h) % 6.0
    return v - v * s * torch.minimum(torch.minimum(k, 4.0 - k), torch.ones_like(k)).clamp(min=0.0)

  return torch.stack([f(5.0), f(3.0), f(1.0)], 1).clamp(0, 1)


def motion_kernel(size: int, angle: float, direction: float, device) -> torch.Tensor:
  """DEXTRAH's `get_motion_blur_kernel2d`: a horizontal line of weights ramping from d to 1 - d (d =
  (direction + 1) / 2), rotated by `angle` degrees (nearest neighbour), normalized to sum 1."""
  d = (min(max(direction, -1.0), 1.0) + 1.0) / 2.0
  line = torch.tensor([d + (1 - 2 * d) / (size - 1) * i for i in range(size)], dtype=torch.float64)
  kernel = torch.zeros(size, size, dtype=torch.float64)
  kernel[size // 2] = line
  c = (size - 1) / 2
  a = math.radians(angle)
  ys, xs = torch.meshgrid(torch.arange(size, dtype=torch.float64), torch.arange(size, dtype=torch.float64),
                          indexing="ij")
  # inverse rotation about the centre, as DEXTRAH's `rotate` samples its source pixel
  sx = math.cos(a) * (xs - c) - math.sin(a) * (ys - c) + c
  sy = math.sin(a) * (xs - c) + math.cos(a) * (ys - c) + c
  sx = (sx + 0.5).floor().clamp(0, size - 1).long()
  sy = (sy + 0.5).floor().clamp(0, size - 1).long()
  out = kernel[sy, sx]
  return (out / out.sum()).float().to(device)


class Augmenter:
  """Augments the student's image groups of `spec` for `num_envs` envs; `reset(starts)` draws new colour
  parameters for the envs whose episodes begin."""

  def __init__(self, cfg: AugmentCfg, spec, groups: tuple[str, ...], device, seed: int) -> None:
    self.cfg, self.device = cfg, torch.device(device)
    images = [g for g in groups if spec.group(g).is_image]
    self.rgb = tuple(g for g in images if spec.group(g).dtype == "uint8") if cfg.rgb else ()
    self.depth = tuple(g for g in images if spec.group(g).dtype == "uint16") if cfg.depth else ()
    self.generator = torch.Generator(device=self.device).manual_seed(seed)
    n = spec.num_envs
    self.color = torch.ones(n, 4, device=self.device)  # saturation, contrast, brightness factors; hue shift
    self.color[:, 3] = 0.0
    self.jitter = torch.zeros(n, dtype=torch.bool, device=self.device)

  @property
  def active(self) -> bool:
    return bool(self.rgb or self.depth)

  def _rand(self, *shape: int) -> torch.Tensor:
    return torch.rand(shape, generator=self.generator, device=self.device)

  def reset(self, starts: torch.Tensor) -> None:
    """New colour parameters for the envs where `starts` [N] is true."""
    if not self.rgb:
      return
    c, n = self.cfg, starts.shape[0]
    draw = self._rand(n, 5)
    jitter = draw[:, 0] < c.color_prob
    spans = torch.tensor([c.saturation, c.contrast, c.brightness, c.hue], device=self.device)
    centre = torch.tensor([1.0, 1.0, 1.0, 0.0], device=self.device)
    params = centre + spans * (2.0 * draw[:, 1:] - 1.0)
    self.jitter = torch.where(starts, jitter, self.jitter)
    self.color = torch.where((starts & jitter).unsqueeze(-1), params, torch.where(starts.unsqueeze(-1), centre,
                                                                                  self.color))

  def __call__(self, obs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The student's observations with its image groups augmented (a new dict; the others as they are)."""
    out = dict(obs)
    for g in self.rgb:
      out[g] = self._rgb(obs[g].to(self.device))
    for g in self.depth:
      out[g] = self._depth(obs[g].to(self.device))
    return out

  def _rgb(self, frames: torch.Tensor) -> torch.Tensor:
    shape = frames.shape  # [N, (V,) 3, H, W] uint8
    n = self.color.shape[0]
    x = frames.reshape(n, -1, 3, *shape[-2:]).float() / 255.0
    views = x.shape[1]
    x = x.flatten(0, 1)  # [N * V, 3, H, W]
    p = self.color.repeat_interleave(views, 0)
    top = x.amax(dim=(-2, -1), keepdim=True)  # DEXTRAH clamps each channel to its own maximum
    # saturation, contrast, brightness: DEXTRAH's kernels, each clamped to [0, top]
    gray = _gray(x)
    x = torch.minimum(gray + p[:, 0, None, None, None] * (x - gray), top).clamp(min=0)
    mean = _gray(x).mean(dim=(-2, -1), keepdim=True)
    x = torch.minimum(mean + p[:, 1, None, None, None] * (x - mean), top).clamp(min=0)
    x = torch.minimum(x * p[:, 2, None, None, None], top).clamp(min=0)
    hsv = rgb_to_hsv(x)
    hsv = torch.cat([((hsv[:, :1] + p[:, 3, None, None, None]) % 1.0), hsv[:, 1:]], 1)
    jittered = hsv_to_rgb(hsv)
    x = torch.where(self.jitter.repeat_interleave(views).view(-1, 1, 1, 1), jittered, x)
    x = self._blur(x)
    return (x * 255.0).round().clamp(0, 255).to(torch.uint8).reshape(shape)

  def _blur(self, x: torch.Tensor) -> torch.Tensor:
    c = self.cfg
    picked = (self._rand(x.shape[0]) < c.blur_prob).nonzero().flatten().tolist()
    if not picked:
      return x
    draw = self._rand(3).tolist()
    size = BLUR_SIZES[min(int(draw[0] * len(BLUR_SIZES)), len(BLUR_SIZES) - 1)]
    kernel = motion_kernel(size, draw[1] * 180.0, 2.0 * (draw[2] - 0.5), x.device)  # one kernel a step, as DEXTRAH
    sel = x[picked]
    padded = F.pad(sel, (size // 2,) * 4, mode="replicate")  # DEXTRAH clamps its indices at the border
    blurred = F.conv2d(padded.flatten(0, 1).unsqueeze(1), kernel.view(1, 1, size, size)).view_as(sel)
    x = x.clone()
    x[picked] = c.blur_alpha * blurred.clamp(0, 1) + (1 - c.blur_alpha) * sel
    return x

  def _depth(self, frames: torch.Tensor) -> torch.Tensor:
    c, shape = self.cfg, frames.shape
    d = frames.reshape(-1, *shape[-2:]).float() / 1000.0  # [B, H, W] m
    b, h, w = d.shape
    valid = d > 0
    # correlated noise: bilinear read at a random sub-pixel offset, then disparity quantization
    ys, xs = torch.meshgrid(torch.arange(h, device=d.device), torch.arange(w, device=d.device), indexing="ij")
    gen = self.generator
    u = xs + c.sigma_shift * torch.randn(b, h, w, generator=gen, device=d.device)
    v = ys + c.sigma_shift * torch.randn(b, h, w, generator=gen, device=d.device)
    u0, v0 = u.floor(), v.floor()
    fu, fv = u - u0, v - v0
    u0, v0 = u0.long(), v0.long()
    u1, v1 = (u0 + 1).clamp(0, w - 1), (v0 + 1).clamp(0, h - 1)
    u0, v0 = u0.clamp(0, w - 1), v0.clamp(0, h - 1)
    flat = d.flatten(1)
    at = lambda yy, xx: flat.gather(1, (yy * w + xx).flatten(1)).view(b, h, w)  # noqa: E731
    shifted = (at(v0, u0) * (1 - fu) * (1 - fv) + at(v1, u0) * (1 - fu) * fv + at(v0, u1) * fu * (1 - fv)
               + at(v1, u1) * fu * fv)  # DEXTRAH's weights, its w_01 / w_10 swap kept
    disparity = DISPARITY_BASELINE / shifted.clamp(min=1e-6) + c.sigma_disparity * torch.randn(
      b, h, w, generator=gen, device=d.device) + 0.5
    d = torch.where(valid & (shifted > 0), DISPARITY_BASELINE / ((disparity / DISPARITY_STEP).round()
                                                                  * DISPARITY_STEP).clamp(min=1e-6), 0.0)
    # dropout, then random-depth 2x2 blobs (each of the 4 pixels with probability 0.25)
    d = torch.where(self._rand(b, h, w) <= c.dropout_prob, 0.0, d)
    seeds = self._rand(b, h, w) <= c.dropout_prob
    value = c.near_m + (c.far_m - c.near_m) * self._rand(b, h, w)
    blob = F.max_pool2d(F.pad((seeds * value).unsqueeze(1), (1, 0, 1, 0)), 2, 1).squeeze(1)
    d = torch.where((blob > 0) & ((self._rand(b, h, w) < 0.25) | seeds), blob, d)
    d = self._sticks(d)
    return (d * 1000.0).round().clamp(0, 65535).to(torch.uint16).reshape(shape)

  def _sticks(self, d: torch.Tensor) -> torch.Tensor:
    """Random sticks: from each start pixel a line of up to 18 px at a random angle, up to 3 px wide, at one
    random depth."""
    c = self.cfg
    b, h, w = d.shape
    starts = (self._rand(b, h, w) <= c.stick_prob).nonzero()
    if not len(starts):
      return d
    k = len(starts)
    length = (self._rand(k) * 18.0 + 1.0).round().long()
    width = (self._rand(k) * 3.0).long().clamp(min=1)
    angle = self._rand(k) * 2 * math.pi
    depth = c.near_m + (c.far_m - c.near_m) * self._rand(k)
    i = torch.arange(19, device=d.device)
    j = torch.arange(3, device=d.device)
    steep = (angle > math.pi / 4) & (angle < 3 * math.pi / 4) | (angle > 5 * math.pi / 4) & (angle < 7 * math.pi / 4)
    col = starts[:, 2, None, None] + i[None, :, None] + torch.where(steep, 0, 1)[:, None, None] * j[None, None, :]
    row = (starts[:, 1, None, None] + (i[None, :, None] * angle.sin()[:, None, None]).floor().long()
           + torch.where(steep, 1, 0)[:, None, None] * j[None, None, :])
    keep = (i[None, :, None] < length[:, None, None]) & (j[None, None, :] < width[:, None, None])
    row, col = row.clamp(0, h - 1), col.clamp(0, w - 1)
    env = starts[:, 0, None, None].expand_as(row)
    d = d.clone()
    d[env[keep], row[keep], col[keep]] = depth[:, None, None].expand_as(row)[keep]
    return d
