"""Does PPO learn the grasp task? A State-teacher run with the task's and the learner's defaults.

Runs `disagg train` (State task, palm actions) for a wall-time budget, stops it with Ctrl-C as a user
would (it checkpoints), then reads its TensorBoard scalars back and prints, per iteration, the mean of
every reward term, the episode return and the instantaneous success rate, as a table, and saves them as
a PNG plot. Whatever it shows is the figure: nothing here is tuned to make it look good.

  python benchmarks/grasp_learning.py --num-envs 128 --minutes 40 --out out/grasp_learning
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

TASK = "Disagg-Grasp-KukaAllegro-State"
COLUMNS = ("episode/return", "episode/length", "success/instant", "episode/success")
"""Scalars shown besides every `reward_terms/*`."""


def train(args: argparse.Namespace, log_dir: Path) -> int:
  cmd = [sys.executable, "-m", "disagg.cli", "train", "--task", TASK, "--action", "palm", "--device", args.device,
         "--num-envs", str(args.num_envs), "--iterations", str(args.iterations), "--seed", str(args.seed),
         "--log-dir", str(log_dir), *args.extra]
  print(" ".join(cmd), file=sys.stderr, flush=True)
  proc = subprocess.Popen(cmd, env={**os.environ, "MJLAB_WARP_QUIET": "1"})
  try:
    return proc.wait(timeout=args.minutes * 60)
  except subprocess.TimeoutExpired:
    proc.send_signal(signal.SIGINT)  # the run checkpoints and stops, as on a user's Ctrl-C
    return proc.wait()


def table(scalars: dict[str, list[tuple[int, float]]], every: int) -> str:
  tags = sorted(t for t in scalars if t.startswith("reward_terms/")) + [t for t in COLUMNS if t in scalars]
  steps = sorted({s for t in tags for s, _ in scalars[t]})
  values = {t: dict(scalars[t]) for t in tags}
  lines = ["| iteration | " + " | ".join(t.split("/", 1)[1] if t.startswith("reward_terms/") else t for t in tags) + " |",
           "|---" * (len(tags) + 1) + "|"]
  for step in steps[::every] + ([steps[-1]] if steps and (len(steps) - 1) % every else []):
    cells = [f"{values[t][step]:.4g}" if step in values[t] else "-" for t in tags]
    lines.append(f"| {step} | " + " | ".join(cells) + " |")
  return "\n".join(lines)


def plot(scalars: dict[str, list[tuple[int, float]]], path: Path) -> None:
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  terms = sorted(t for t in scalars if t.startswith("reward_terms/"))
  fig, axes = plt.subplots(1, 3, figsize=(15, 4))
  for tag in terms:
    steps, values = zip(*scalars[tag])
    axes[0].plot(steps, values, label=tag.split("/", 1)[1])
  axes[0].set_title("reward terms (mean per env-step)")
  for ax, tags, title in ((axes[1], ("episode/return",), "episode return"),
                          (axes[2], ("success/instant", "episode/success"), "success")):
    for tag in tags:
      if tag in scalars:
        steps, values = zip(*scalars[tag])
        ax.plot(steps, values, label=tag)
    ax.set_title(title)
  for ax in axes:
    ax.set_xlabel("iteration")
    ax.legend(fontsize=7)
  fig.tight_layout()
  fig.savefig(path, dpi=110)


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--num-envs", type=int, default=128, help="parallel envs (as many as the machine allows)")
  parser.add_argument("--minutes", type=float, default=40.0, help="wall-time budget; the run is then interrupted")
  parser.add_argument("--iterations", type=int, default=100000, help="stop earlier after this many iterations")
  parser.add_argument("--device", default="cpu")
  parser.add_argument("--seed", type=int, default=0)
  parser.add_argument("--out", type=Path, default=Path("out/grasp_learning"), help="log folder, table and plot")
  parser.add_argument("--every", type=int, default=5, help="print every N-th iteration")
  parser.add_argument("--extra", nargs=argparse.REMAINDER, default=[], help="more `disagg train` flags (last)")
  args = parser.parse_args()
  if args.num_envs < 1 or args.minutes <= 0 or args.every < 1:
    parser.error("--num-envs and --every must be >= 1 and --minutes > 0")
  from disagg.eval.logs import read_scalars

  start = time.perf_counter()
  code = train(args, args.out / "run")
  scalars = read_scalars(args.out / "run")
  if not scalars:
    sys.exit(f"grasp_learning: the run wrote no scalars (exit {code})")
  iterations = len(scalars.get("perf/env_steps_per_s", []))
  rate = [v for _, v in scalars.get("perf/env_steps_per_s", [])][1:]
  print(f"\n{TASK}, palm actions, {args.num_envs} envs on {args.device} ({os.cpu_count()} cores), seed {args.seed}, "
        f"{iterations} iterations in {(time.perf_counter() - start) / 60:.1f} min"
        + (f", {sum(rate) / len(rate):.0f} env-steps/s" if rate else "") + f", train exit {code}")
  text = table(scalars, args.every)
  print(text)
  (args.out / "table.md").write_text(text + "\n")
  plot(scalars, args.out / "learning.png")
  print(f"plot: {args.out / 'learning.png'}")


if __name__ == "__main__":
  main()
