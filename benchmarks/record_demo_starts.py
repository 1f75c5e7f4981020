"""Record start states for the demo-start curriculum from the scripted grasp (tasks/grasp/oracle.py).

The State task with palm actions, its randomization at ADR progress `--adr` (0: level 0, as a run starts, where
every world of one object runs the same grasp; above 0, spawn poses, masses and gains vary, and so do the
states), one episode per world (world i holds object i mod --objects). Each world's state is read at each
`--descend-at` seconds into the script's descent (0: the open hand above the object, where the approach ends:
stage 'descending'), at each `--closing-at` seconds into its close (0: the open hand lowered around the object,
before the fingers move: stage 'closing', where the policy itself must close), at the close's end (the hand
closed on the object, still on the table: stage 'closed') and at each `--lift-at` seconds into the lift (stage
'lifted'; past the lift's end the object is held at the goal); only worlds whose object then reaches the goal
and is held there for the success hold keep their states, so every recorded state lies on a grasp that
succeeds. Writes a small file (`DemoStarts`, with its source: this command, the date, the commit) that `disagg
train --learner.curriculum.kind demo --env.demo-starts FILE` reads. The physics runs with a dense constraint
Jacobian by default (`--jacobian`): on CPU the sparse one that training defaults to rounds differently, and the
scripted grasp then drops the cuboid at 7 cm in every (lockstep) world (docs/benchmarks.md); the states are of
the same model either way.

  python benchmarks/record_demo_starts.py --objects 1 --num-envs 16 --adr 0.2 --descend-at 0.0 0.4 \
    --lift-at 0.4 0.7 1.0 1.3 1.7 2.5 \
    --out examples/demo_starts/cuboid_to_goal.pt
"""

from __future__ import annotations

import argparse
import datetime
from pathlib import Path

from disagg.provenance import commit


def record(args: argparse.Namespace):
  import torch
  from tqdm import tqdm

  from disagg.tasks import make_env, task_cfg
  from disagg.tasks.grasp.demo_starts import DemoStarts, read_state
  from disagg.tasks.grasp.env_cfg import EVAL_HOLD_S
  from disagg.tasks.grasp.oracle import GraspOracle, OracleCfg

  name = "Disagg-Grasp-KukaAllegro-State"
  cfg = task_cfg(name)
  cfg.action, cfg.objects.num_objects, cfg.jacobian = "palm", args.objects, args.jacobian
  cfg.randomization.initial = cfg.randomization.ranges_at(args.adr)  # what the env randomizes with
  hold_s = cfg.rewards.hold_s = EVAL_HOLD_S
  oracle_cfg = OracleCfg()
  closed_s = oracle_cfg.approach_s + oracle_cfg.descend_s + oracle_cfg.close_s
  for t in args.lift_at:
    if not 0 < t < oracle_cfg.lift_s + hold_s:
      raise SystemExit(f"--lift-at {t}: must lie in (0, {oracle_cfg.lift_s + hold_s}) s, within the script's lift "
                       f"({oracle_cfg.lift_s} s) and its hold at the goal ({hold_s} s)")
  for t in args.descend_at:
    if not 0 <= t < oracle_cfg.descend_s:
      raise SystemExit(f"--descend-at {t}: must lie in [0, {oracle_cfg.descend_s}) s, within the script's descent")
  for t in args.closing_at:
    if not 0 <= t < oracle_cfg.close_s:
      raise SystemExit(f"--closing-at {t}: must lie in [0, {oracle_cfg.close_s}) s, within the script's close")
  opened_s = oracle_cfg.approach_s + oracle_cfg.descend_s
  env = make_env(name, args.num_envs, cfg=cfg, seed=args.seed)
  env.reset()
  oracle = GraspOracle(env, cfg.table.goal, oracle_cfg)
  worlds = torch.arange(args.num_envs, device=env.device)
  at = ({round((oracle_cfg.approach_s + t) / env.step_dt): f"descending {t}" for t in args.descend_at}
        | {round((opened_s + t) / env.step_dt): f"closing {t}" for t in args.closing_at}
        | {round(closed_s / env.step_dt): "closed"}
        | {round((closed_s + t) / env.step_dt): f"lifted {t}" for t in args.lift_at})
  taken, rest = {}, None
  held = torch.zeros(args.num_envs)  # [N] s at the goal, this stay
  succeeded = torch.zeros(args.num_envs, dtype=torch.bool)
  done_any = torch.zeros(args.num_envs, dtype=torch.bool)  # the first episode ended (its states are the ones kept)
  steps = round(cfg.episode_length_s / env.step_dt)
  for step in tqdm(range(steps), desc="record demo starts", unit="step"):
    _, _, terminated, truncated, extras = env.step(oracle())
    at_goal = extras["success"].cpu() & ~done_any
    held = torch.where(at_goal, held + env.step_dt, torch.zeros_like(held))
    succeeded |= held >= hold_s - 0.5 * env.step_dt
    done_any |= (terminated | truncated).cpu()
    if step + 1 in at:
      taken[at[step + 1]] = read_state(env, worlds)
      if at[step + 1] == "closed":
        rest = taken["closed"]["object_pose"][:, 2].clone()
  if not bool(succeeded.any()):
    raise SystemExit(f"none of {args.num_envs} scripted grasps succeeded: nothing to record (more --num-envs?)")
  rows = []  # (name, worlds): every state of the grasps that succeeded, of 'lifted' those lifted far enough
  for when in at.values():
    keep = (succeeded & (taken[when]["object_pose"][:, 2] - rest >= args.min_lift) if when.startswith("lifted")
            else succeeded)
    rows.append((when, keep.nonzero().squeeze(-1)))
  states = {k: torch.cat([taken[when][k][ids] for when, ids in rows]) for k in taken["closed"]}
  index = torch.cat([env.object_index.cpu()[ids] for _, ids in rows])
  stage = [when.split()[0] for when, ids in rows for _ in ids.tolist()]
  times = lambda ts: " ".join(map(str, ts))
  command = (f"python benchmarks/record_demo_starts.py --out {args.out} --objects {args.objects} --num-envs "
             f"{args.num_envs} --adr {args.adr} --descend-at {times(args.descend_at)} --closing-at "
             f"{times(args.closing_at)} --lift-at {times(args.lift_at)} --min-lift {args.min_lift} --jacobian "
             f"{args.jacobian} --seed {args.seed}")  # every flag: it records the same again
  source = {"command": command,
            "date": datetime.date.today().isoformat(), "commit": commit(), "task": name, "objects": args.objects,
            "adr": args.adr,
            "descending_s": [oracle_cfg.approach_s + t for t in args.descend_at],
            "closing_s": [opened_s + t for t in args.closing_at], "closed_s": closed_s,
            "lifted_s": [closed_s + t for t in args.lift_at],
            "worlds": args.num_envs, "kept": int(succeeded.sum()), "seed": args.seed, "jacobian": args.jacobian}
  demos = DemoStarts(states, index, stage, source)
  demos.save(args.out)
  return demos, float(succeeded.float().mean())


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--out", type=Path, required=True, help="the file to write")
  parser.add_argument("--objects", type=int, default=1, help="procedural objects (1: the 9.1 cm cuboid)")
  parser.add_argument("--num-envs", type=int, default=16, help="worlds, one scripted grasp each")
  parser.add_argument("--adr", type=float, default=0.0,
                      help="ADR progress in [0, 1] of the randomization while recording (0: none, every world alike)")
  parser.add_argument("--descend-at", type=float, nargs="*", default=[],
                      help="seconds into the script's descent at which 'descending' states are read (0: the open "
                           "hand above the object; none by default)")
  parser.add_argument("--closing-at", type=float, nargs="*", default=[0.0, 0.4],
                      help="seconds into the script's close at which 'closing' states are read (0: the open hand "
                           "around the object; none: no such states)")
  parser.add_argument("--lift-at", type=float, nargs="+", default=[0.4, 0.7, 1.0],
                      help="seconds into the script's lift at which 'lifted' states are read")
  parser.add_argument("--min-lift", type=float, default=0.03,
                      help="least height [m] above its closed-hand height for a 'lifted' state to be kept")
  parser.add_argument("--jacobian", choices=("dense", "sparse"), default="dense",
                      help="the constraint Jacobian's layout while recording (see above)")
  parser.add_argument("--seed", type=int, default=0)
  args = parser.parse_args()
  if args.num_envs < 1 or args.objects < 1:
    parser.error(f"--num-envs {args.num_envs}, --objects {args.objects}: both must be >= 1")
  if not 0.0 <= args.adr <= 1.0:
    parser.error(f"--adr {args.adr}: must lie in [0, 1] (an ADR progress)")
  demos, rate = record(args)
  counts = {s: demos.stage.count(s) for s in ("descending", "closing", "closed", "lifted")}
  print(f"[record_demo_starts] {rate:.2f} of {args.num_envs} scripted grasps succeeded; wrote {len(demos)} states "
        f"({', '.join(f'{n} {s}' for s, n in counts.items())}) to {args.out}")


if __name__ == "__main__":
  main()
