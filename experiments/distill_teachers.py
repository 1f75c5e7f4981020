"""The paper's teacher comparison as a protocol: stereo RGB students distilled from depth teachers against
students of state teachers, N seeds each, compared by the students' success rate (and the teachers' on
the same envs, and the object-position error of the students' aux head), with the students' SR curves in
one plot.

Every run is a normal command with its own folder: the teachers `disagg train` (OUT/teachers/<kind>/seed<k>,
or your own checkpoints with --depth-teachers / --state-teachers, one per seed), the students `disagg distill
--teacher ...` (OUT/students/<kind>/seed<k>), the two kinds one flag apart. The table is aggregated from the
students' summary.json files (printed, and written to OUT/table.md and OUT/table.json), the plot drawn from
their TensorBoard scalars (OUT/students.png), so --report-only redoes both from finished runs.

  python experiments/distill_teachers.py --seeds 0 1 2 --teacher-iterations 5000 --iterations 2000 --device cuda
  python experiments/distill_teachers.py --smoke        # CPU: the PixelReachDistill toy, one seed, 2 iterations
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
from pathlib import Path

from table2 import _mean_std

KINDS = ("depth", "state")
TEACHER_TASKS = {"depth": "Disagg-Grasp-KukaAllegro-Depth", "state": "Disagg-Grasp-KukaAllegro-State"}
STUDENT_TASK = "Disagg-Grasp-KukaAllegro-StereoRGB"
TOY = "Disagg-Toy-PixelReachDistill"
SMOKE = {"seeds": [0], "teacher_iterations": 2, "iterations": 2, "num_envs": 8, "device": "cpu",
         "tags": ["distill/return_student", "distill/object_pos_error_cm"]}
"""--smoke: the toy (no success rate: the students' return is plotted), one seed, 2 iterations of each run."""
SMOKE_TEACHERS = {"depth": ["--learner.actor-groups", "proprio", "depth"],
                  "state": ["--learner.actor-groups", "proprio", "object"]}
"""--smoke's teachers on the toy: one reads the depth image, the other the target vector (the state)."""
SMOKE_FLAGS = ["--learner.ppo.horizon", "8", "--learner.ppo.seq-len", "8", "--learner.ppo.num-minibatches", "1",
               "--learner.critic-groups", "proprio", "privileged"]


def run_dir(out: Path, role: str, kind: str, seed: int) -> Path:
  return out / role / kind / f"seed{seed}"


def _run(cmd: list[str], what: str) -> None:
  print(f"[distill_teachers] {what}: {' '.join(cmd[2:])}", flush=True)
  done = subprocess.run(cmd, capture_output=True, text=True)
  if done.returncode != 0:
    raise RuntimeError(f"{what} failed ({done.returncode}): {done.stderr[-2000:]}")


def teacher(args, kind: str, seed: int) -> Path:
  """The seed's teacher checkpoint of `kind`: given, or trained now."""
  given = getattr(args, f"{kind}_teachers")
  if given:
    return Path(given[args.seeds.index(seed)])
  log_dir = run_dir(args.out, "teachers", kind, seed)
  if args.smoke:
    task, flags = TOY, [*SMOKE_TEACHERS[kind], *SMOKE_FLAGS]
  else:
    task, flags = TEACHER_TASKS[kind], [*args.resolution_flags, *args.extra_train]
  _run([sys.executable, "-m", "disagg.cli", "train", "--task", task, *flags, "--seed", str(seed), "--iterations",
        str(args.teacher_iterations), "--num-envs", str(args.num_envs), "--device", args.device, "--log-dir",
        str(log_dir)], f"{kind} teacher seed {seed}")
  return log_dir / "last.pt"


def student(args, kind: str, seed: int, teacher_path: Path) -> None:
  task = TOY if args.smoke else STUDENT_TASK
  flags = ["--distill.schedule", "buffer", "--distill.horizon", "8", "--distill.seq-len", "8",
           "--distill.num-minibatches", "1"] if args.smoke else \
    [*args.resolution_flags, *args.extra_distill]
  _run([sys.executable, "-m", "disagg.cli", "distill", "--task", task, "--teacher", str(teacher_path), *flags,
        "--seed", str(seed), "--iterations", str(args.iterations), "--num-envs", str(args.num_envs), "--device",
        args.device, "--log-dir", str(run_dir(args.out, "students", kind, seed))], f"{kind} student seed {seed}")


def table(args) -> tuple[str, list[dict]]:
  """Per teacher kind: seeds, the students' SR, their teachers' SR on the same envs (where the schedule let
  the teacher drive), the students' object-position error (mean +- std over seeds)."""
  rows, lines = [], ["| teacher | seeds | student SR | teacher SR | object position error [cm] | student return |",
                     "|---|---:|---:|---:|---:|---:|"]
  for kind in KINDS:
    summaries = []
    for seed in args.seeds:
      path = run_dir(args.out, "students", kind, seed) / "summary.json"
      if not path.is_file():
        raise ValueError(f"{path.parent}: no summary.json (the run did not finish; rerun without --report-only)")
      summaries.append(json.loads(path.read_text()))

    def values(key: str) -> list[float]:
      return [s[key] for s in summaries if s.get(key) is not None]

    row = {"teacher": kind, "seeds": len(summaries), **{k: values(k) for k in (
      "success_student", "success_teacher", "object_pos_error_cm", "return_student")}}
    rows.append(row)
    lines.append(f"| {kind} | {len(summaries)} | {_mean_std(row['success_student'])} | "
                 f"{_mean_std(row['success_teacher'])} | {_mean_std(row['object_pos_error_cm'])} | "
                 f"{_mean_std(row['return_student'])} |")
  return "\n".join(lines), rows


def plot(args) -> Path:
  from disagg.config import PlotCfg
  from disagg.eval.plot import run_plot

  runs = tuple(run_dir(args.out, "students", kind, seed) for kind in KINDS for seed in args.seeds)
  groups = tuple(f"{kind}={args.out / 'students' / kind}/*" for kind in KINDS)
  return run_plot(PlotCfg(run_dirs=runs, out=args.out / "students.png", group=groups, tags=tuple(args.tags),
                          title="students of depth vs state teachers (mean, min..max over seeds)"))


def parse(argv: list[str] | None = None):
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
  parser.add_argument("--teacher-iterations", type=int, default=5000)
  parser.add_argument("--iterations", type=int, default=2000, help="distillation iterations per student")
  parser.add_argument("--num-envs", type=int, default=256)
  parser.add_argument("--resolution", default="160x120")
  parser.add_argument("--device", default="cuda")
  parser.add_argument("--depth-teachers", nargs="+", default=[], help="depth teacher checkpoints, one per seed")
  parser.add_argument("--state-teachers", nargs="+", default=[], help="state teacher checkpoints, one per seed")
  parser.add_argument("--tags", nargs="+", default=["success/student", "success/teacher", "distill/object_pos_error_cm"])
  parser.add_argument("--out", type=Path, default=Path("runs/distill_teachers"))
  parser.add_argument("--smoke", action="store_true", help="the CPU-sized toy version (a smoke run)")
  parser.add_argument("--report-only", action="store_true", help="aggregate finished runs, run nothing")
  parser.add_argument("--extra-train", type=shlex.split, default=[],
                      help="more `disagg train` flags for the teachers, one quoted string")
  parser.add_argument("--extra-distill", type=shlex.split, default=[],
                      help="more `disagg distill` flags for the students, one quoted string")
  args = parser.parse_args(argv)
  if args.smoke:
    for name, value in SMOKE.items():
      setattr(args, name, value)
  for kind in KINDS:
    given = getattr(args, f"{kind}_teachers")
    if given and len(given) != len(args.seeds):
      raise SystemExit(f"--{kind}-teachers: give {len(args.seeds)} checkpoints, one per seed ({args.seeds})")
  args.resolution_flags = ["--resolution", args.resolution]
  return args


def main(argv: list[str] | None = None) -> int:
  args = parse(argv)
  if not args.report_only:
    for kind in KINDS:
      for seed in args.seeds:
        student(args, kind, seed, teacher(args, kind, seed))
  text, rows = table(args)
  print(text)
  from disagg.eval.logs import write_table

  md, js = write_table(args.out, text, rows)
  print(f"[distill_teachers] wrote {md}, {js} and {plot(args)}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
