"""The paper's Table 2 as a protocol: data parallelism (DP) against disaggregation at 160x120 and 320x240,
N seeds each, compared by ADR Inc. (k/K), % Full ADR (the share of seeds with k == K) and the
instantaneous success rate (SR, the run summary's mean over its last iterations).

Every run is a normal `disagg train` with its own log folder, OUT/<resolution>/<mode>/seed<k>; the table
is aggregated from their summary.json files (printed, and written to OUT/table.md and OUT/table.json), so
`--report-only` reprints it from finished runs. On G GPUs, DP runs G colocated ranks (`--sims 0 --learners
G`) and disaggregation G - 1 sims and one learner (`--sims G-1`), each with the total envs its mode fits
(the paper's 4x L40S: 4096 vs 8400 at 160x120, 1024 vs 2100 at 320x240; pass your own from the memory
benchmarks with --dp-envs / --disagg-envs).

  python experiments/table2.py --gpus 4 --seeds 0 1 2 --iterations 5000 --device cuda     # the paper's
  python experiments/table2.py --quick                                                     # CPU smoke run
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

RESOLUTIONS = ("160x120", "320x240")
PAPER_DP_ENVS = (4096, 1024)
"""Total envs DP fits per resolution on the paper's 4x L40S."""
PAPER_DISAGG_ENVS = (8400, 2100)
"""Total envs disaggregation fits per resolution on the paper's 4x L40S."""
MODES = ("dp", "disagg")
QUICK = {"resolutions": ["80x60"], "gpus": 2, "dp_envs": [4], "disagg_envs": [4], "seeds": [0], "iterations": 1,
         "device": "cpu"}
"""--quick: one seed, one tiny resolution, two ranks per mode, 4 envs in all, one iteration, on the CPU."""
QUICK_TRAIN = ["--learner.ppo.horizon", "4", "--learner.ppo.seq-len", "4", "--learner.ppo.epochs", "1",
               "--learner.ppo.num-minibatches", "1", "--learner.model.actor-rnn-hidden", "16",
               "--learner.model.critic-rnn-hidden", "16", "--learner.model.actor-mlp", "16",
               "--learner.model.critic-mlp", "16"]
"""--quick's network and PPO sizes (the paper's would take minutes per iteration on a CPU)."""


def topology(mode: str, total_envs: int, gpus: int) -> list[str]:
  """The `disagg train` flags that run `total_envs` envs in `mode` on `gpus` GPUs."""
  ranks = gpus if mode == "dp" else gpus - 1
  if total_envs % ranks:
    raise ValueError(f"{total_envs} envs in {mode} on {gpus} GPUs: must be divisible by its {ranks} simulating ranks")
  sims = ["--sims", "0", "--learners", str(gpus)] if mode == "dp" else ["--sims", str(gpus - 1)]
  return [*sims, "--num-envs", str(total_envs // ranks)]


def run_dir(out: Path, resolution: str, mode: str, seed: int) -> Path:
  return out / resolution / mode / f"seed{seed}"


def train(args, resolution: str, mode: str, total_envs: int, seed: int) -> None:
  from disagg.tasks import GRASP_TASKS

  log_dir = run_dir(args.out, resolution, mode, seed)
  camera = ["--resolution", resolution] if args.task in GRASP_TASKS else []  # a toy's images have one size
  cmd = [sys.executable, "-m", "disagg.cli", "train", "--task", args.task, *camera,
         *topology(mode, total_envs, args.gpus), "--seed", str(seed), "--iterations", str(args.iterations),
         "--device", args.device, "--log-dir", str(log_dir), *args.extra]
  print(f"[table2] {resolution} {mode} seed {seed}: {' '.join(cmd[2:])}", flush=True)
  done = subprocess.run(cmd, capture_output=True, text=True)
  if done.returncode != 0:
    raise RuntimeError(f"{resolution} {mode} seed {seed} failed ({done.returncode}): {done.stderr[-2000:]}")


def _mean_std(values: list[float]) -> str:
  if not values:
    return "-"
  spread = statistics.stdev(values) if len(values) > 1 else 0.0
  return f"{statistics.mean(values):.3f} +- {spread:.3f}"


def table(args, envs: dict[tuple[str, str], int]) -> tuple[str, list[dict]]:
  """The paper's layout from the runs' summaries: per resolution and mode, envs, seeds, ADR Inc., % Full
  ADR and SR (mean +- standard deviation over seeds)."""
  rows, lines = [], ["| resolution | mode | envs | seeds | ADR Inc. | % Full ADR | SR |",
                     "|---|---|---:|---:|---:|---:|---:|"]
  for (resolution, mode), total in envs.items():
    summaries = []
    for seed in args.seeds:
      path = run_dir(args.out, resolution, mode, seed) / "summary.json"
      if not path.is_file():
        raise ValueError(f"{path.parent}: no summary.json (the run did not finish; rerun without --report-only)")
      summaries.append(json.loads(path.read_text()))
    inc = [s["adr_inc"] for s in summaries]
    full = 100.0 * sum(s["full_adr"] for s in summaries) / len(summaries)
    sr = [s["success_rate"] for s in summaries if s["success_rate"] is not None]
    rows.append({"resolution": resolution, "mode": mode, "envs": total, "seeds": len(summaries), "adr_inc": inc,
                 "full_adr_percent": full, "success_rate": sr})
    lines.append(f"| {resolution} | {mode} | {total} | {len(summaries)} | {_mean_std(inc)} | {full:.0f} | "
                 f"{_mean_std(sr)} |")
  return "\n".join(lines), rows


def parse(argv: list[str] | None = None):
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--task", default="Disagg-Grasp-KukaAllegro-Depth")
  parser.add_argument("--resolutions", nargs="+", default=list(RESOLUTIONS))
  parser.add_argument("--gpus", type=int, default=4, help="GPUs per run: DP ranks, or sims + 1 learner")
  parser.add_argument("--dp-envs", type=int, nargs="+", default=list(PAPER_DP_ENVS),
                      help="total envs DP fits, one per resolution")
  parser.add_argument("--disagg-envs", type=int, nargs="+", default=list(PAPER_DISAGG_ENVS),
                      help="total envs disaggregation fits, one per resolution")
  parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
  parser.add_argument("--iterations", type=int, default=5000)
  parser.add_argument("--device", default="cuda")
  parser.add_argument("--out", type=Path, default=Path("runs/table2"))
  parser.add_argument("--quick", action="store_true", help="tiny CPU settings (a smoke run)")
  parser.add_argument("--report-only", action="store_true", help="aggregate finished runs, train nothing")
  parser.add_argument("--extra", nargs=argparse.REMAINDER, default=[], help="more `disagg train` flags (last)")
  args = parser.parse_args(argv)
  if args.quick:
    for name, value in QUICK.items():
      setattr(args, name, value)
    args.extra = [*QUICK_TRAIN, *args.extra]
  if args.gpus < 2:
    raise SystemExit(f"--gpus {args.gpus}: must be >= 2 (disaggregation needs a sim and a learner)")
  for flag in ("dp_envs", "disagg_envs"):
    if len(getattr(args, flag)) != len(args.resolutions):
      raise SystemExit(f"--{flag.replace('_', '-')} {getattr(args, flag)}: give one per resolution "
                       f"({', '.join(args.resolutions)})")
  return args


def main(argv: list[str] | None = None) -> int:
  args = parse(argv)
  envs = {}
  for i, resolution in enumerate(args.resolutions):
    envs[(resolution, "dp")], envs[(resolution, "disagg")] = args.dp_envs[i], args.disagg_envs[i]
  try:
    for (resolution, mode), total in envs.items():
      topology(mode, total, args.gpus)  # refuse an impossible split before any run
  except ValueError as err:
    raise SystemExit(f"table2: {err}") from err
  if not args.report_only:
    for (resolution, mode), total in envs.items():
      for seed in args.seeds:
        train(args, resolution, mode, total, seed)
  text, rows = table(args, envs)
  print(text)
  from disagg.eval.logs import write_table

  md, js = write_table(args.out, text, rows)
  print(f"[table2] wrote {md} and {js}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
