"""Does PPO learn the grasp task? A State-teacher run at ADR level 0, sized for a 2-core CPU.

The protocol: `disagg train` of the State teacher (object pose, one-hot, scale) with palm actions, the
task's defaults (ADR on, so level 0: no randomization; the envs' first episodes spread over their length),
the simulator on `--sims` ranks of their own (the sims step while the learner infers, so both cores work),
MLP actor and critic instead of the paper's 2x1024 LSTM (whose update alone ran at 26 env-steps/s here),
an object subset (`--objects`, the first K of the procedural set; 1: the 9.1 cm cuboid), and an initial
action std of 0.15 (`--init-std`; DextrAH's is 1): the scripted grasp, run through the same actions with
that much Gaussian noise added, still lifts (`benchmarks/grasp_stages.py --action-noise`: success 0.25 at
0.15, none at 0.37 or 1), so the lift's reward is there to be found. At that std the observation
normalizer's drift over a rollout is a KL of its own (0.95 in the first update), so the protocol recomputes
the rollout's action means before each update (`--refresh-rollout-policy`; 0.038 then) and the KL and the
clip see only the update's own steps. The synergies start at std 0.37 (`--init-std-fingers`: the scripted
grasp still lifts with that much noise on them alone). Each update is one mini-batch of 16384 samples
(`--horizon 64` x 256 envs, DextrAH's mini-batch size): with the default 4 mini-batches of 1024, Adam's
smallest steps already met the KL target, the adaptive rate sat at its floor, and the reach term rose, then
fell back (with and without the finger-curl term); with 16384 the rate moves between 4e-5 and 3.4e-4. It runs for a wall-time budget, stops
with Ctrl-C as a user would (it checkpoints), and can go on in later parts (`--resume`: from the log
folder's last.pt, the curve stays whole). It then reads the TensorBoard scalars back and prints, per
iteration, the mean of every reward term, the episode return and the success rates, as a table
(table.md), a PNG plot (learning.png), and plays the final policy (`disagg play --checkpoint`:
OUT/play/frames.png and video.mp4).
`--task depth` runs the paper's depth teacher (`--resolution`, default 80x60) under the same protocol: the
task's CNN encoder in front of the same MLPs.
Whatever it shows is the figure: nothing here is tuned to make it look good.

  python benchmarks/grasp_learning.py --minutes 100 --out out/grasp_learning
  python benchmarks/grasp_learning.py --task depth --minutes 60 --out out/grasp_learning_depth
  python benchmarks/grasp_learning.py --minutes 60 --out out/grasp_learning --resume   # a second part
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

TASKS = {"state": "Disagg-Grasp-KukaAllegro-State", "depth": "Disagg-Grasp-KukaAllegro-Depth"}
"""--task -> the registered task: the State teacher, or the paper's depth teacher (its CNN, then the MLPs)."""
COLUMNS = ("episode/return", "episode/length", "success/instant", "episode/success", "curriculum/gravity",
           "curriculum/demo_fraction", "curriculum/goal_scale", "curriculum/carry_assist", "adr/level")
"""Scalars shown besides every `reward_terms/*`."""
PALM_POSE_DIMS, SYNERGY_DIMS = 6, 5
"""The palm actions: the palm pose (xyz, rpy), then the finger synergies."""


def train_command(args: argparse.Namespace, log_dir: Path) -> list[str]:
  """The `disagg train` command line of the protocol (after `python -m disagg.cli`)."""
  cmd = ["train", "--task", TASKS[args.task], "--action", "palm", "--device", args.device,
         "--num-envs", str(args.num_envs), "--sims", str(args.sims), "--iterations", str(args.iterations),
         "--seed", str(args.seed), "--log-dir", str(log_dir), "--env.objects.num-objects", str(args.objects),
         "--learner.model.init-log-std", repr(math.log(args.init_std)),
         "--learner.model.init-log-std-dims", *[repr(math.log(std)) for std in initial_stds(args)],
         "--learner.ppo.refresh-rollout-policy", str(args.refresh_rollout_policy),
         "--learner.curriculum.kind", args.curriculum, "--env.gravity-start", repr(args.gravity_start),
         "--learner.ppo.horizon", str(args.horizon), "--learner.ppo.num-minibatches", str(args.num_minibatches),
         "--learner.model.actor-rnn-hidden", "0", "--learner.model.critic-rnn-hidden", "0",
         "--learner.model.actor-mlp", *map(str, args.actor_mlp), "--learner.model.critic-mlp",
         *map(str, args.critic_mlp)]
  if args.curriculum == "demo":
    cmd += ["--env.demo-starts", str(args.demo_starts), "--env.demo-start-fraction", repr(args.demo_start_fraction)]
  if args.task == "depth":
    cmd += ["--resolution", args.resolution]
  if args.resume:
    last = log_dir / "last.pt"
    if not last.is_file():
      sys.exit(f"--resume: {last} does not exist (run a first part without --resume)")
    cmd += ["--resume", str(last)]
  return cmd + args.extra


def play_command(args: argparse.Namespace) -> list[str]:
  """The `disagg play` command line that shows the final policy (after `python -m disagg.cli`)."""
  return ["play", "--task", TASKS[args.task], "--action", "palm", "--device", args.device,
          "--env.objects.num-objects", str(args.objects), "--checkpoint", str(args.out / "run" / "last.pt"),
          "--num-envs", "4", "--grid-worlds", "4", "--steps", str(args.video_steps), "--out", str(args.out / "play")]


def train(args: argparse.Namespace, log_dir: Path) -> int:
  cmd = [sys.executable, "-m", "disagg.cli", *train_command(args, log_dir)]
  print(" ".join(cmd), file=sys.stderr, flush=True)
  proc = subprocess.Popen(cmd, env={**os.environ, "MJLAB_WARP_QUIET": "1"})
  try:
    return proc.wait(timeout=args.minutes * 60)
  except subprocess.TimeoutExpired:
    proc.send_signal(signal.SIGINT)  # the run checkpoints and stops, as on a user's Ctrl-C
    return proc.wait()


def initial_stds(args: argparse.Namespace) -> list[float]:
  """The palm actions' initial std per dim: --init-std on the palm pose, --init-std-fingers on the synergies."""
  return [args.init_std] * PALM_POSE_DIMS + [args.init_std_fingers] * SYNERGY_DIMS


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


def plot(scalars: dict[str, list[tuple[int, float]]], path: Path, curriculum: str) -> None:
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  terms = sorted(t for t in scalars if t.startswith("reward_terms/"))
  fig, axes = plt.subplots(1, 4, figsize=(20, 4))
  for tag in terms:
    steps, values = zip(*scalars[tag])
    axes[0].plot(steps, values, label=tag.split("/", 1)[1])
  axes[0].set_title("reward terms (mean per env-step)")
  for ax, tags, title in ((axes[1], ("episode/return",), "episode return"),
                          (axes[2], ("success/instant", "episode/success"), "success"),
                          (axes[3], ("curriculum/level", "curriculum/gravity", "curriculum/demo_fraction", "adr/level"),
                           f"task: curriculum {curriculum}")):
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


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--task", choices=list(TASKS), default="state",
                      help="the State teacher, or the depth teacher (CNN -> MLP) at --resolution")
  parser.add_argument("--resolution", default="80x60", help="the depth teacher's image size (WxH)")
  parser.add_argument("--num-envs", type=int, default=128, help="parallel envs per sim (as many as the machine allows)")
  parser.add_argument("--sims", type=int, default=2, help="simulator ranks beside the learner (0: colocated)")
  parser.add_argument("--objects", type=int, default=1,
                      help="object subset: the first K procedural objects (1: the 9.1 cm cuboid)")
  parser.add_argument("--init-std", type=float, default=0.15,
                      help="the policy's initial action std (the largest at which the scripted grasp still lifts "
                           "through the same actions: benchmarks/grasp_stages.py --action-noise; DextrAH's is 1)")
  parser.add_argument("--init-std-fingers", type=float, default=0.37,
                      help="the synergies' initial std (the scripted grasp still lifts with std 0.37 on the "
                           "synergies alone, never with it on the palm pose)")
  parser.add_argument("--refresh-rollout-policy", type=lambda v: {"true": True, "false": False}[v.lower()],
                      default=True, metavar="{True,False}",
                      help="recompute the rollout's means and log-probs before the update (PPO's "
                           "--learner.ppo.refresh-rollout-policy): at std 0.15 the normalizer's drift over a "
                           "rollout is a KL of its own")
  parser.add_argument("--horizon", type=int, default=64,
                      help="steps per env per iteration: 64 x 256 envs = 16384 samples per update, DextrAH's "
                           "mini-batch size (the default 16 with 4 mini-batches gave 1024 and a learner that "
                           "rose, then fell back)")
  parser.add_argument("--num-minibatches", type=int, default=1, help="mini-batches per epoch")
  parser.add_argument("--actor-mlp", type=int, nargs="+", default=[256, 256, 128], help="actor MLP (no LSTM: sized for a CPU)")
  parser.add_argument("--critic-mlp", type=int, nargs="+", default=[512, 256], help="critic MLP (no LSTM)")
  parser.add_argument("--curriculum", choices=("none", "gravity", "demo"), default="none",
                      help="none: the paper's task throughout; gravity: the object's gravity rises to g with success; "
                           "demo: a share of resets start from --demo-starts, falling to none with success")
  parser.add_argument("--demo-starts", type=Path, default=Path("examples/demo_starts/cuboid.pt"),
                      help="with --curriculum demo: the recorded start states (benchmarks/record_demo_starts.py)")
  parser.add_argument("--demo-start-fraction", type=float, default=0.5,
                      help="with --curriculum demo: the share of resets from --demo-starts at its first level")
  parser.add_argument("--gravity-start", type=float, default=0.0,
                      help="with --curriculum gravity: the fraction of g the object starts at")
  parser.add_argument("--resume", action="store_true", help="go on from the log folder's last.pt")
  parser.add_argument("--video-steps", type=int, default=240,
                      help="steps of `disagg play` of the final policy (frames.png, video.mp4 in OUT/play; 0: none)")
  parser.add_argument("--minutes", type=float, default=40.0, help="wall-time budget; the run is then interrupted")
  parser.add_argument("--iterations", type=int, default=100000, help="stop earlier after this many iterations")
  parser.add_argument("--device", default="cpu")
  parser.add_argument("--seed", type=int, default=0)
  parser.add_argument("--out", type=Path, default=Path("out/grasp_learning"), help="log folder, table and plot")
  parser.add_argument("--every", type=int, default=5, help="print every N-th iteration")
  parser.add_argument("--extra", nargs=argparse.REMAINDER, default=[], help="more `disagg train` flags (last)")
  args = parser.parse_args(argv)
  if not args.init_std > 0 or not args.init_std_fingers > 0:
    parser.error(f"--init-std {args.init_std}, --init-std-fingers {args.init_std_fingers}: must be > 0")
  if (args.num_envs < 1 or args.minutes <= 0 or args.every < 1 or args.objects < 1 or args.sims < 0
      or args.horizon < 1 or args.num_minibatches < 1):
    parser.error("--num-envs, --objects, --every, --horizon and --num-minibatches must be >= 1, --sims >= 0 "
                 "and --minutes > 0")
  return args


def main() -> None:
  args = parse_args()
  from disagg.eval.logs import read_scalars

  start = time.perf_counter()
  code = train(args, args.out / "run")
  scalars = read_scalars(args.out / "run") if (args.out / "run").is_dir() else {}
  if not scalars:
    sys.exit(f"grasp_learning: the run wrote no scalars (exit {code})")
  iterations = len(scalars.get("perf/env_steps_per_s", []))
  rate = [v for _, v in scalars.get("perf/env_steps_per_s", [])][1:]
  print(f"\n{TASKS[args.task]}" + (f" {args.resolution}" if args.task == "depth" else "") + f", palm actions, {args.sims} sims x {args.num_envs} envs, {args.objects} objects, on {args.device} "
        f"({os.cpu_count()} cores), seed {args.seed}, curriculum {args.curriculum}, "
        f"{iterations} iterations in {(time.perf_counter() - start) / 60:.1f} min"
        + (f", {sum(rate) / len(rate):.0f} env-steps/s" if rate else "") + f", train exit {code}")
  text = table(scalars, args.every)
  print(text)
  (args.out / "table.md").write_text(text + "\n")
  plot(scalars, args.out / "learning.png", args.curriculum)
  print(f"plot: {args.out / 'learning.png'}")
  if args.video_steps > 0:  # the final policy, as a user would watch it
    subprocess.run([sys.executable, "-m", "disagg.cli", *play_command(args)], check=False,
                   env={**os.environ, "MJLAB_WARP_QUIET": "1"})


if __name__ == "__main__":
  main()
