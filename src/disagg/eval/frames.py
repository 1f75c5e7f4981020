"""Turning observation images into pictures: depth colormaps, frame grids, videos."""

from __future__ import annotations

from pathlib import Path

import imageio.v2 as imageio
import numpy as np
from matplotlib import colormaps


def depth_to_rgb(depth_mm: np.ndarray, near: float, far: float) -> np.ndarray:
  """[H, W] uint16 millimetres -> [H, W, 3] uint8, near bright, far dark (turbo colormap)."""
  unit = (depth_mm.astype(np.float32) / 1000.0 - near) / (far - near)
  return (colormaps["turbo"](1.0 - np.clip(unit, 0.0, 1.0))[..., :3] * 255).astype(np.uint8)


def chw_to_hwc(image: np.ndarray) -> np.ndarray:
  """[3, H, W] -> [H, W, 3]."""
  return np.ascontiguousarray(np.moveaxis(image, 0, -1))


def grid(tiles: list[np.ndarray], columns: int, pad: int = 2) -> np.ndarray:
  """Lay equally sized [H, W, 3] uint8 tiles out in rows of `columns`, separated by white padding."""
  height, width, _ = tiles[0].shape
  rows = -(-len(tiles) // columns)
  out = np.full((rows * (height + pad) + pad, columns * (width + pad) + pad, 3), 255, dtype=np.uint8)
  for i, tile in enumerate(tiles):
    r, c = divmod(i, columns)
    y, x = pad + r * (height + pad), pad + c * (width + pad)
    out[y:y + height, x:x + width] = tile
  return out


def upscale(image: np.ndarray, factor: int) -> np.ndarray:
  """Nearest-neighbour enlargement, so small frames stay readable."""
  return image.repeat(factor, axis=0).repeat(factor, axis=1) if factor > 1 else image


def write_png(path: Path, image: np.ndarray) -> None:
  imageio.imwrite(path, image)


def write_video(path: Path, frames: list[np.ndarray], fps: int) -> None:
  """H.264 MP4 through the ffmpeg binary that imageio-ffmpeg ships."""
  even = [f[: f.shape[0] // 2 * 2, : f.shape[1] // 2 * 2] for f in frames]
  imageio.mimwrite(path, even, fps=fps, macro_block_size=1)
