"""The scripted grasp (tasks/grasp/oracle.py) on every object: is the task solvable through its actions?

One world per object (world i holds object i), the State task with its palm actions and domain
randomization on, at the initial and at the terminal DR ranges. A world succeeds when its object stays
within the success threshold of the goal for hold_s (2 s) at least once; the hold is timed here from the
env's instantaneous success flag (judged before an auto-reset), so a success-hold reset does not hide it.
Prints the success fraction overall and per object family, and the env's own count of held successes.

  python benchmarks/grasp_oracle.py                       # all 140 objects, initial and terminal ranges
  python benchmarks/grasp_oracle.py --num-envs 12 --ranges initial
  python benchmarks/grasp_oracle.py --ranges initial --backend mujoco    # on classic MuJoCo

`--swap FIELD [FIELD ...]` gives the named randomization fields (`RandRanges`'s names) the other end's
ranges: at `--ranges initial` those fields alone at their terminal ranges (which one defeats the grasp?), at
`--ranges terminal` those fields alone back at their initial ranges (which one, undone, restores it?):

  python benchmarks/grasp_oracle.py --ranges initial --swap object_mass_scale joint_stiffness_scale
"""

from __future__ import annotations

import argparse
import platform
import time
from collections import defaultdict


def swap_ranges(randomization, ranges: str, swap: tuple[str, ...]):
  """The `RandRanges` an oracle run at `ranges` ('initial' or 'terminal') randomizes with, the `swap` fields
  taking the other end's values; a name that is not a `RandRanges` field is refused, naming the valid ones."""
  from dataclasses import fields, replace

  names = [f.name for f in fields(randomization.initial)]
  unknown = [name for name in swap if name not in names]
  if unknown:
    raise ValueError(f"--swap {' '.join(unknown)}: not a randomization field; choose from {', '.join(names)}")
  terminal = randomization.ranges_at(1.0)  # what full ADR randomizes with
  base, other = (randomization.initial, terminal) if ranges == "initial" else (terminal, randomization.initial)
  return replace(base, **{name: getattr(other, name) for name in swap})


def run(num_envs: int, ranges: str, seconds: float | None, seed: int, swap: tuple[str, ...] = (),
        backend: str = "warp") -> dict:
  import torch

  from disagg.tasks import make_env, task_cfg
  from disagg.tasks.grasp.env_cfg import EVAL_HOLD_S
  from disagg.tasks.grasp.objects import load_objects
  from disagg.tasks.grasp.oracle import GraspOracle, OracleCfg

  name = "Disagg-Grasp-KukaAllegro-State"
  cfg = task_cfg(name)
  cfg.action = "palm"
  cfg.backend = backend
  cfg.randomization.initial = swap_ranges(cfg.randomization, ranges, swap)  # what the env randomizes with
  oracle_cfg = OracleCfg()
  hold_s = cfg.rewards.hold_s = EVAL_HOLD_S
  script_s = oracle_cfg.approach_s + oracle_cfg.descend_s + oracle_cfg.close_s + oracle_cfg.lift_s
  seconds = seconds if seconds is not None else cfg.episode_length_s
  if seconds < script_s + hold_s:
    raise SystemExit(f"--seconds {seconds}: the script ({script_s:g} s) and the hold ({hold_s:g} s) need more")
  names = [obj.name for obj in load_objects(cfg.objects)]
  env = make_env(name, num_envs, cfg=cfg, seed=seed)
  env.reset()
  oracle = GraspOracle(env, cfg.table.goal, oracle_cfg)
  steps = round(seconds / env.step_dt)
  held = torch.zeros(num_envs)  # [N] float32 seconds at the goal, this stay
  first = torch.full((num_envs,), -1.0)  # [N] float32 when the first held success completed [s]
  env_successes = torch.zeros(num_envs, dtype=torch.long)  # [N] int64 the env's own held-success resets
  start = time.perf_counter()
  for step in range(steps):
    _, _, _, _, extras = env.step(oracle())
    at_goal = extras["success"].cpu()
    held = torch.where(at_goal, held + env.step_dt, torch.zeros_like(held))
    done = (held >= hold_s - 0.5 * env.step_dt) & (first < 0)
    first[done] = (step + 1) * env.step_dt
    env_successes += extras["episode"]["success"].cpu().long()
  elapsed = time.perf_counter() - start
  objects = env.object_index.cpu().tolist()
  families = defaultdict(list)
  for world, obj in enumerate(objects):
    families[names[obj].split("_", 1)[1] if "_" in names[obj] else names[obj]].append(bool(first[world] >= 0))
  return {"ranges": ranges, "success": float((first >= 0).float().mean()), "families": families,
          "env_success": float((env_successes > 0).float().mean()), "steps": steps, "elapsed_s": elapsed,
          "time_to_success": first[first >= 0].tolist(), "failed": [names[o] for w, o in enumerate(objects)
                                                                     if first[w] < 0]}


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--num-envs", type=int, default=140, help="worlds, one per object (140: the whole set)")
  parser.add_argument("--ranges", nargs="+", choices=("initial", "terminal"), default=["initial", "terminal"])
  parser.add_argument("--seconds", type=float, default=None,
                      help="seconds to run (default: the task's episode length, the time a policy has)")
  parser.add_argument("--seed", type=int, default=0)
  parser.add_argument("--backend", choices=("warp", "mujoco"), default="warp",
                      help="the physics: MuJoCo Warp, or classic MuJoCo (`--env.backend mujoco`)")
  parser.add_argument("--swap", nargs="+", default=[], metavar="FIELD",
                      help="randomization fields given the other end's ranges (see above)")
  args = parser.parse_args()
  if args.num_envs < 1:
    raise SystemExit(f"--num-envs {args.num_envs}: must be >= 1")
  print(f"[grasp_oracle] {args.num_envs} worlds, CPU, {platform.processor() or platform.machine()}, "
        f"backend {args.backend}")
  for ranges in args.ranges:
    try:
      r = run(args.num_envs, ranges, args.seconds, args.seed, tuple(args.swap), args.backend)
    except ValueError as err:
      raise SystemExit(str(err)) from None
    times = sorted(r["time_to_success"])
    median = f"{times[len(times) // 2]:.2f} s" if times else "-"
    swapped = f" with {', '.join(args.swap)} at the other end's" if args.swap else ""
    print(f"\n{ranges} DR ranges{swapped}: success {r['success']:.3f} ({round(r['success'] * args.num_envs)}/{args.num_envs})"
          f", env-reported held successes {r['env_success']:.3f}, median time to a held success {median}, "
          f"{r['steps']} steps in {r['elapsed_s']:.0f} s")
    print(f"  {'family':<10} {'success':>8} {'worlds':>7}")
    for family, wins in sorted(r["families"].items()):
      print(f"  {family:<10} {sum(wins) / len(wins):>8.3f} {len(wins):>7}")
    print(f"  failed: {', '.join(r['failed']) or '-'}")


if __name__ == "__main__":
  main()
