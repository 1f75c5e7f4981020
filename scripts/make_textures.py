"""Write the small texture set the stereo RGB env draws table tops from (`--env.camera.textures`).

Six 64x64 RGB PNGs, reproducible from the seed: wood grain, planks, checker, stripes, speckle, marble.
They are light (values mostly above 0.5), since MuJoCo multiplies a texture by its material's colour,
which the randomization tints. Run: python scripts/make_textures.py [OUT_DIR]
"""

from __future__ import annotations

import sys
from pathlib import Path

import imageio.v2 as imageio
import numpy as np

SIZE = 64
DEFAULT_OUT = Path(__file__).resolve().parents[1] / "src/disagg/tasks/grasp/assets/textures"


def _smooth_noise(rng: np.random.Generator, cells: int) -> np.ndarray:
  """[SIZE, SIZE] in [0, 1]: a bilinearly upsampled, tileable grid of random values."""
  grid = rng.random((cells, cells))
  t = np.arange(SIZE) * cells / SIZE
  i0, f = np.floor(t).astype(int), t - np.floor(t)
  i1 = (i0 + 1) % cells
  rows = grid[i0] * (1 - f)[:, None] + grid[i1] * f[:, None]
  return rows[:, i0] * (1 - f)[None, :] + rows[:, i1] * f[None, :]


def textures(seed: int = 0) -> dict[str, np.ndarray]:
  """Name -> [SIZE, SIZE, 3] float in [0, 1]."""
  rng = np.random.default_rng(seed)
  y, x = np.mgrid[0:SIZE, 0:SIZE] / SIZE
  wood = 0.5 + 0.5 * np.sin(2 * np.pi * (6 * x + 1.5 * _smooth_noise(rng, 4)))
  planks = (np.floor(y * 4) % 2) * 0.15 + 0.7 + 0.15 * np.sin(2 * np.pi * 20 * x + 3 * _smooth_noise(rng, 8))
  checker = 0.55 + 0.4 * ((np.floor(x * 8) + np.floor(y * 8)) % 2)
  stripes = 0.6 + 0.35 * (np.sin(2 * np.pi * 8 * (x + y)) > 0)
  speckle = 0.6 + 0.4 * rng.random((SIZE, SIZE))
  marble = 0.75 + 0.25 * np.sin(2 * np.pi * (3 * x + 4 * _smooth_noise(rng, 4)))
  tint = {"wood": (1.0, 0.8, 0.55), "planks": (0.95, 0.85, 0.7), "checker": (1.0, 1.0, 1.0),
          "stripes": (0.8, 0.9, 1.0), "speckle": (1.0, 0.95, 0.9), "marble": (0.95, 0.95, 1.0)}
  gray = {"wood": 0.4 + 0.6 * wood, "planks": planks, "checker": checker, "stripes": stripes,
          "speckle": speckle, "marble": marble}
  return {name: np.clip(gray[name][..., None] * np.asarray(tint[name]), 0, 1) for name in gray}


def main() -> None:
  out = Path(sys.argv[1]) if len(sys.argv) > 1 else DEFAULT_OUT
  out.mkdir(parents=True, exist_ok=True)
  for name, image in textures().items():
    imageio.imwrite(out / f"{name}.png", (image * 255).round().astype(np.uint8))
  print(f"wrote {len(textures())} textures to {out}")


if __name__ == "__main__":
  main()
