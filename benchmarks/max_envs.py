"""Max envs by search, against the plan's prediction: grow one role's env count until an allocation fails.

Each try is a fresh process (`disagg.capacity.measure`'s child): a learner (the policy, Adam, the storage of
n envs and one PPO mini-batch's forward and backward, as `disagg plan` measures it) or a simulator (n worlds
built, reset and stepped). The count doubles while it fits, then is bisected to `--precision`. On CPU each
try runs under `--memory-cap-gb` of address space beyond what its imports mapped (RLIMIT_AS); an
allocation past it fails in the child, which reports it and exits cleanly; on a GPU the card's memory is
the cap (the CUDA out-of-memory error is caught the same way). The prediction is the plan's: the largest n
with fixed + n x per-env <= cap, from figures measured by `disagg plan --save` (give them with --from); each
try also prints what those figures say its peak is, beside the peak it measured.

RLIMIT_AS bounds address space, which on CPU exceeds resident memory (mapped, untouched pages: allocator
and library reservations), so the CPU search stops below a prediction made from resident peaks; each try
prints its peak address space to show by how much. On a GPU both sides count allocated device memory.

  python benchmarks/max_envs.py --role learner --resolution 160x120 --memory-cap-gb 2 --from figures.json
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict
from pathlib import Path

from disagg.capacity.measure import in_child
from disagg.capacity.plan import Figures, learner_costs
from disagg.capacity.search import largest_that_fits
from disagg.rl import ModelCfg, PPOCfg

GB = 1e9


def predicted(fig: Figures, role: str, cap: float, num_minibatches: int | None, minibatch_samples: int | None) -> int:
  if role == "sim":
    fixed, per_env, fewest = fig.sim_fixed_bytes, fig.sim_bytes_per_env, 1
  else:
    fixed, per_env, fewest = learner_costs(fig, num_minibatches, minibatch_samples)
  n = int((cap - fixed) // per_env) if cap > fixed else 0
  return n if n >= fewest else 0


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--role", choices=("learner", "sim"), default="learner")
  parser.add_argument("--task", default="Disagg-Grasp-KukaAllegro-Depth")
  parser.add_argument("--resolution", default="160x120")
  parser.add_argument("--device", default="cpu")
  parser.add_argument("--memory-cap-gb", type=float, default=2.0, help="CPU: address space per try, GB")
  parser.add_argument("--num-minibatches", type=int, default=None, help="(default 4 unless --minibatch-samples)")
  parser.add_argument("--minibatch-samples", type=int, default=None)
  parser.add_argument("--start", type=int, default=64, help="first env count tried")
  parser.add_argument("--precision", type=float, default=0.05, help="relative gap at which bisection stops")
  parser.add_argument("--from", dest="figures", type=Path, default=None, help="`disagg plan --save` figures")
  parser.add_argument("--timeout", type=float, default=600.0, help="seconds per try")
  args = parser.parse_args()
  if args.memory_cap_gb <= 0:
    parser.error(f"--memory-cap-gb {args.memory_cap_gb}: must be > 0")
  ppo = PPOCfg(num_minibatches=args.num_minibatches, minibatch_samples=args.minibatch_samples)
  fig = Figures.from_json(json.loads(args.figures.read_text())) if args.figures is not None else None
  cap = int(args.memory_cap_gb * GB) if not args.device.startswith("cuda") else None
  spec = in_child(dict(kind="sim", task=args.task, resolution=args.resolution, envs=1, steps=1, warmup=0,
                       device=args.device))["spec"]
  # A fixed sample count takes whole mini-batches: the search counts in them.
  unit = args.minibatch_samples // ppo.horizon if args.minibatch_samples else 1

  def fits(k: int) -> bool:
    n = k * unit
    if args.role == "sim":
      job = dict(kind="sim", task=args.task, resolution=args.resolution, envs=n, steps=2, warmup=1,
                 device=args.device)
    else:
      ppo.minibatches(n)  # refuses a split that cannot be made
      job = dict(kind="learner", layout="ours", spec=spec, model=asdict(ModelCfg()), envs=n, device=args.device,
                 horizon=ppo.horizon, seq_len=ppo.seq_len, minibatch_envs=n // ppo.minibatches(n))
    start = time.perf_counter()
    try:
      out = in_child(job, timeout=args.timeout, memory_cap=cap)
    except RuntimeError as err:  # the child died another way (e.g. killed): it did not fit either
      last = str(err).strip().splitlines()[-1]  # the child's exception
      print(f"  {n:>8} envs: the try failed without an out-of-memory report: {last[:300]}", flush=True)
      return False
    took = time.perf_counter() - start
    if out.get("out_of_memory"):
      print(f"  {n:>8} envs: out of memory ({out['error']}) [{took:.0f} s]", flush=True)
      return False
    if args.role == "sim":
      what = f"peak {out['bytes'] / 2 ** 20:.0f} MiB"
      model = fig.sim_fixed_bytes + n * fig.sim_bytes_per_env if fig else None
    else:
      what = f"storage + mini-batch peak {out['peak_bytes'] / 2 ** 20:.0f} MiB"
      model = (n * fig.storage_bytes_per_env + fig.minibatch_fixed_bytes + fig.minibatch_bytes_per_env *
               out["minibatch_envs"]) if fig else None
    if model is not None:
      what += f" (the plan's figures: {model / 2 ** 20:.0f})"
    print(f"  {n:>8} envs: fits, {what}; address space at its peak {out['address_space_peak_bytes'] / 2 ** 20:.0f} "
          f"MiB [{took:.0f} s]", flush=True)
    return True

  where = f"under a {args.memory_cap_gb:g} GB cap (RLIMIT_AS)" if cap else f"on {args.device}"
  mode = (f"{args.minibatch_samples}-sample mini-batches" if args.minibatch_samples
          else f"{ppo.minibatches(max(args.start, 4))} mini-batches")
  print(f"max envs of one {args.role} of {args.task} at {args.resolution} {where}, {mode}:", flush=True)
  low, high, tries = largest_that_fits(fits, max(1, args.start // unit), args.precision)
  low, high = low * unit, high * unit if high is not None else None
  print(f"found: {low} envs fit, {high} do not ({len(tries)} tries)")
  if fig is not None and cap:
    want = predicted(fig, args.role, cap, None if args.minibatch_samples else ppo.minibatches(max(low, 4)),
                     args.minibatch_samples)
    print(f"plan's prediction from {args.figures} ({fig.device}): {want} envs; search / prediction "
          f"{low / want if want else float('nan'):.3f}")


if __name__ == "__main__":
  main()
