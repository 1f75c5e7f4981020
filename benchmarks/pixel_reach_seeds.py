"""PixelReach over learner seeds 0-4 with the test's PPO config (tests run two of them to stay fast).

Prints, per seed, the mean episode return of the last 3 of 40 iterations (the test asks for > -3.0; an
image-blind policy scores about -6.1) and the wall-clock of the run.

  python benchmarks/pixel_reach_seeds.py --seeds 0 1 2 3 4
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from test_ppo import PIXEL_REACH_PPO, small_model  # noqa: E402

from disagg.rl import Learner, LearnerCfg  # noqa: E402
from disagg.tasks.toy import PixelReachEnvs  # noqa: E402

THRESHOLD = -3.0
"""The test's pass mark for the final return."""


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
  parser.add_argument("--iterations", type=int, default=40)
  parser.add_argument("--num-envs", type=int, default=256)
  args = parser.parse_args()
  print(f"Disagg-Toy-PixelReach on cpu ({platform.machine()}, {os.cpu_count()} cores): {args.num_envs} envs, "
        f"{args.iterations} iterations, the test's PPO config")
  print("| learner seed | final return (last 3 iterations) | passes (> -3.0) | s |")
  print("|---|---|---|---|")
  for seed in args.seeds:
    learner = Learner(PixelReachEnvs(args.num_envs, seed=0), LearnerCfg(ppo=PIXEL_REACH_PPO, model=small_model()),
                      "cpu", seed=seed)
    start, returns = time.perf_counter(), []
    for _ in range(args.iterations):
      returns.append(learner.iterate(args.iterations).get("episode/return", float("nan")))
    final = sum(returns[-3:]) / 3
    print(f"| {seed} | {final:.2f} | {'yes' if final > THRESHOLD else 'no'} | {time.perf_counter() - start:.0f} |",
          flush=True)


if __name__ == "__main__":
  main()
