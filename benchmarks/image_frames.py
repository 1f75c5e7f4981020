"""Write frames.png: randomized stereo RGB pairs (left | right) of several worlds of the StereoRGB task,
as its student sees them after a reset, with the default image randomization (DextrAH's, at every ADR level).

Run: python benchmarks/image_frames.py [--worlds 8] [--resets 2] [--resolution 80x60] [--out docs/figures/frames.png]
Each row of the picture is one reset; each tile one world's pair.
"""

from __future__ import annotations

import argparse
import platform
from pathlib import Path

import numpy as np

from disagg.eval import frames as fr
from disagg.tasks import make_env, task_cfg

TASK = "Disagg-Grasp-KukaAllegro-StereoRGB"


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--worlds", type=int, default=8)
  parser.add_argument("--resets", type=int, default=2)
  parser.add_argument("--resolution", default="80x60")
  parser.add_argument("--textures", type=Path, default=None, help="--env.camera.textures (default: the shipped set)")
  parser.add_argument("--out", type=Path, default=Path("docs/figures/frames.png"))
  args = parser.parse_args()
  cfg = task_cfg(TASK)
  cfg.camera.resolution = args.resolution
  cfg.camera.textures = args.textures
  env = make_env(TASK, args.worlds, cfg=cfg, seed=0)
  tiles = []
  for _ in range(args.resets):
    obs, _ = env.reset()
    pairs = obs["stereo_rgb"]["stereo_rgb"].cpu().numpy()  # [N, 2, 3, H, W] uint8
    for world in pairs:
      gap = np.full((world.shape[2], 1, 3), 255, dtype=np.uint8)
      tiles.append(fr.upscale(np.concatenate([fr.chw_to_hwc(world[0]), gap, fr.chw_to_hwc(world[1])], axis=1), 2))
  args.out.parent.mkdir(parents=True, exist_ok=True)
  fr.write_png(args.out, fr.grid(tiles, columns=min(4, args.worlds)))
  print(f"wrote {args.out}: {args.resets} resets x {args.worlds} worlds, {args.resolution} stereo pairs; "
        f"{platform.machine()}, {env.device}")


if __name__ == "__main__":
  main()
