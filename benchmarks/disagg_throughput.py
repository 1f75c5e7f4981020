"""Env-steps/s of S simulator ranks + 1 learner against colocated training with the same total envs.

Both run `disagg train` for the same iterations; env-steps/s is the mean of TensorBoard's
perf/env_steps_per_s after the first iteration (which compiles kernels). On one CPU machine the ranks
share its cores, so this measures the runtime's overhead, not the multi-GPU gain.

  python benchmarks/disagg_throughput.py --task Disagg-Grasp-KukaAllegro-Depth --resolution 80x60 \\
      --sims 2 --envs-per-sim 16 --iterations 4 --pipelines 1 2
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path


def steps_per_s(log_dir: Path) -> tuple[float, float]:
  from disagg.eval.logs import read_scalars

  perf = read_scalars(log_dir, "perf/")
  later = [v for _, v in perf["perf/env_steps_per_s"]][1:]
  collect = [v for _, v in perf["perf/collect_s"]][1:]
  return sum(later) / len(later), sum(collect) / len(collect)


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--task", default="Disagg-Grasp-KukaAllegro-Depth")
  parser.add_argument("--resolution", default="80x60")
  parser.add_argument("--sims", type=int, nargs="+", default=[2])
  parser.add_argument("--envs-per-sim", type=int, default=16)
  parser.add_argument("--pipelines", type=int, nargs="+", default=[1, 2], help="--pipeline values to run")
  parser.add_argument("--iterations", type=int, default=4, help=">= 2: the first is not counted")
  parser.add_argument("--device", default="cpu")
  parser.add_argument("--extra", nargs=argparse.REMAINDER, default=["--learner.ppo.epochs", "1",
                      "--learner.ppo.num-minibatches", "1"], help="more `disagg train` flags (last)")
  args = parser.parse_args()
  common = ["--task", args.task, "--iterations", str(args.iterations), "--device", args.device]
  if args.task.startswith("Disagg-Grasp"):
    common += ["--resolution", args.resolution]
  print(f"{args.task} on {args.device} ({os.cpu_count()} cores), {args.envs_per_sim} envs per sim, "
        f"{args.iterations} iterations (first not counted), flags {' '.join(args.extra)}")
  print("| layout | total envs | env-steps/s | rollout s / iteration |")
  print("|---|---|---|---|")
  for s in args.sims:
    total = s * args.envs_per_sim
    runs = {f"{s} sims + 1 learner" + (f", --pipeline {k}" if k > 1 else ""):
            ["--sims", str(s), "--num-envs", str(args.envs_per_sim), "--pipeline", str(k)] for k in args.pipelines}
    runs["colocated, 1 process"] = ["--num-envs", str(total)]
    for name, flags in runs.items():
      with tempfile.TemporaryDirectory() as log_dir:
        cmd = [sys.executable, "-m", "disagg.cli", "train", *common, *flags, "--log-dir", log_dir, *args.extra]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
          print(f"| {name} | {total} | failed: {proc.stderr[-300:]!r} | |")
          continue
        sps, collect = steps_per_s(Path(log_dir))
        print(f"| {name} | {total} | {sps:.1f} | {collect:.2f} |", flush=True)


if __name__ == "__main__":
  main()
