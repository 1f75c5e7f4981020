"""Learner peak memory per env: our layout, with and without the lean path, against the layout peers use.

What is reported is a peak, never a count of saved tensors: one PPO mini-batch (gather its sequences, then
forward and backward of the paper's CNN-LSTM over its L x B frames) on top of the storage. On CUDA it is
`torch.cuda.max_memory_allocated` above what is allocated before the step. On CPU each setting (layout,
resolution, mini-batch size) runs in a fresh process that reads its peak resident memory (VmHWM, reset just
before the step through /proc/self/clear_refs) above its resident memory just before; glibc unmaps freed
blocks at once there (a fixed mmap threshold), so resident memory follows what is alive. A mini-batch's
per-env cost is the slope over two mini-batch sizes (weights, gradients, allocator pools and the live
encoder chunk cancel); the intercept is printed as the fixed part. Storage is its tensors' bytes.

Ours: observations in env dtype (uint16 depth), LSTM (h, c) at each sequence start, mini-batches gathered by
env index; the lean path recomputes the encoder in chunks of frames in backward (without it the encoder's
activations are kept). Peers (rsl_rl's recurrent layout): float32 observations, (h, c) at every step, a
padded float32 copy of every observation for recurrent mini-batching (split_and_pad_trajectories: H x N
frames when no episode ends inside the horizon, more otherwise), mini-batches as slices of it, activations
kept. Both run the same network and the same `PPO.evaluate`. A learner of N envs in M mini-batches peaks at
storage(N) + mini-batch(N / M) + fixed, so per env: storage / N + mini-batch slope / M.

The slope sees the per-env part only where it outgrows the live chunk, which at a few dozen envs takes a
chunk of a few frames: the table's lean path recomputes `--encoder-chunk` frames at a time (the per-env
slope does not depend on it) and prints what the model's default chunk adds as a fixed cost.

  python benchmarks/learner_memory.py                   # CPU table: 21 processes of one mini-batch each
  python benchmarks/learner_memory.py --check           # + the goal ratio by a second method (torch.profiler)
  python benchmarks/learner_memory.py --device cuda     # the table with max_memory_allocated

Its measuring core is `disagg.capacity.measure` (which `disagg plan` uses); other scripts call
`measure(resolution, envs, lean, device)` here (see its docstring).
"""

from __future__ import annotations

import argparse
import os
from concurrent.futures import ThreadPoolExecutor

import torch

from disagg.capacity.measure import LAYOUTS, in_child, run_learner, spec_to_json
from disagg.envs.spec import EnvSpec, ObsSpec
from disagg.rl import ModelCfg, PPOCfg
from disagg.rl.ppo import DEFAULT_NUM_MINIBATCHES

RESOLUTIONS = {"80x60": (60, 80), "160x120": (120, 160), "320x240": (240, 320)}
PROPRIO, PRIVILEGED, ACTIONS = 75, 50, 11  # the Depth grasp task's group sizes
MIB = 2 ** 20


def depth_spec(num_envs: int, height: int, width: int, image_dtype: str = "uint16") -> EnvSpec:
  return EnvSpec(obs=(ObsSpec("proprio", (PROPRIO,), "float32"), ObsSpec("privileged", (PRIVILEGED,), "float32"),
                      ObsSpec("depth", (1, height, width), image_dtype)),
                 action_dim=ACTIONS, num_envs=num_envs, episode_length=600)


def measure(resolution: str, envs: int, lean: bool, device: str = "cpu", layout: str = "ours",
            encoder_chunk: int | None = None, horizon: int = 16, num_minibatches: int = 4,
            method: str = "rss", threads: int | None = None) -> dict:
  """Peak learner memory of `envs` envs at `resolution` ('80x60', '160x120', '320x240') for one PPO
  mini-batch of envs / num_minibatches envs over `horizon` steps, the paper's depth model.

  `lean`: our encoder recomputed in chunks of `encoder_chunk` frames (None: the model's default) instead of
  keeping its activations; `layout`: 'ours' or 'peers' (peers are never lean). On CUDA it runs in this
  process: 'peak_bytes' is `max_memory_allocated` over the mini-batch (weights, Adam, gradients, storage
  and the step's peak), 'peak_bytes_per_env' that / envs. On CPU it runs in a fresh process (with `threads`
  intra-op threads if given), and 'peak_bytes' is the storage plus the mini-batch's peak resident memory
  (`method` 'rss') or peak live tensor bytes (`method` 'profiler'). Also returns 'storage_bytes',
  'minibatch_peak_bytes' (above what was allocated before the step), 'minibatch_envs', 'method'.
  """
  if resolution not in RESOLUTIONS:
    raise ValueError(f"resolution {resolution}: must be one of {', '.join(RESOLUTIONS)}")
  if layout not in LAYOUTS:
    raise ValueError(f"layout {layout}: must be one of {', '.join(LAYOUTS)}")
  if envs < 1:
    raise ValueError(f"envs {envs}: must be >= 1")
  height, width = RESOLUTIONS[resolution]
  spec = depth_spec(envs, height, width, "uint16" if layout == "ours" else "float32")
  model = {"recompute_encoder": lean and layout == "ours"}
  if encoder_chunk is not None:
    model["encoder_chunk"] = encoder_chunk
  args = dict(layout=layout, spec=spec_to_json(spec), model=model, envs=envs, device=device, horizon=horizon,
              seq_len=horizon, minibatch_envs=max(envs // num_minibatches, 1), method=method)
  if torch.device(device).type == "cuda":
    out = run_learner(**args)
    torch.cuda.empty_cache()
  else:
    out = in_child({"kind": "learner"} | args, threads)
  return out | {"layout": layout, "resolution": resolution, "lean": lean}


def per_env(resolution: str, layout: str, lean: bool, args, method: str = "rss",
            default_chunk: bool = False) -> dict[str, float]:
  """Storage per env, the mini-batch's slope (per mini-batch env) and intercept over `args.sizes`, each size
  in its own process (in one, the first step's lasting allocations, e.g. oneDNN's scratchpads, would be
  missing from the second's); `default_chunk`: also the small size with the model's default chunk."""
  small, large = args.sizes
  chunk = args.encoder_chunk if lean else None
  runs = [(small, chunk), (large, chunk)] + ([(small, ModelCfg.encoder_chunk)] if default_chunk else [])
  threads = max(1, (os.cpu_count() or 1) // args.jobs)
  with ThreadPoolExecutor(args.jobs) as pool:
    rows = list(pool.map(lambda run: measure(
      resolution, run[0] * args.num_minibatches, lean, args.device, layout, run[1], args.horizon,
      args.num_minibatches, method, threads), runs))
  peaks = [r["minibatch_peak_bytes"] for r in rows]
  slope = (peaks[1] - peaks[0]) / (large - small)
  storage = rows[0]["storage_bytes"] / rows[0]["envs"]
  out = {"storage": storage, "minibatch": slope, "fixed": peaks[0] - slope * small,
         "total": storage + slope / args.num_minibatches}
  if default_chunk:  # what the default chunk adds over the small ones is fixed
    out["default_fixed"] = out["fixed"] + peaks[2] - peaks[0]
  return out


def table(args, method: str) -> None:
  print(f"learner MiB per env on {args.device} ({method}; slope over mini-batches of {args.sizes[0]} and "
        f"{args.sizes[1]} envs): storage / N + mini-batch peak slope / {args.num_minibatches} (N envs in "
        f"{args.num_minibatches} mini-batches); paper depth model, horizon {args.horizon}; lean = encoder "
        f"recomputed {args.encoder_chunk} frames at a time; fixed = the mini-batch peak's intercept, MiB")
  print("| resolution | ours storage | ours mini-batch (lean) | ours total (lean) | ours mini-batch (not lean) | "
        "ours total (not lean) | peers storage | peers mini-batch | peers total | lean / peers | "
        f"not lean / peers | fixed: lean, not lean, peers | fixed, lean with the default "
        f"{ModelCfg.encoder_chunk}-frame chunk |")
  print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
  for name in args.resolutions:
    lean = per_env(name, "ours", True, args, default_chunk=True)
    full = per_env(name, "ours", False, args)
    peers = per_env(name, "peers", False, args)
    print(f"| {name} | {lean['storage'] / MIB:.3f} | {lean['minibatch'] / MIB:.3f} | {lean['total'] / MIB:.3f} | "
          f"{full['minibatch'] / MIB:.3f} | {full['total'] / MIB:.3f} | {peers['storage'] / MIB:.3f} | "
          f"{peers['minibatch'] / MIB:.3f} | {peers['total'] / MIB:.3f} | {lean['total'] / peers['total']:.3f} | "
          f"{full['total'] / peers['total']:.3f} | {lean['fixed'] / MIB:.0f}, {full['fixed'] / MIB:.0f}, "
          f"{peers['fixed'] / MIB:.0f} | {lean['default_fixed'] / MIB:.0f} |", flush=True)


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--device", default="cpu")
  parser.add_argument("--sizes", type=int, nargs=2, default=(16, 32), help="mini-batch envs of the slope")
  parser.add_argument("--num-minibatches", type=int, default=DEFAULT_NUM_MINIBATCHES)
  parser.add_argument("--horizon", type=int, default=PPOCfg.horizon)
  parser.add_argument("--encoder-chunk", type=int, default=2,
                      help="frames per recompute chunk of the table's lean path")
  parser.add_argument("--resolutions", nargs="+", default=list(RESOLUTIONS), choices=list(RESOLUTIONS))
  parser.add_argument("--check", action="store_true", help="also the goal ratio from torch.profiler's live tensors")
  parser.add_argument("--no-table", action="store_true", help="skip the peak-RSS table (with --check: only the check)")
  parser.add_argument("--jobs", type=int, default=2, help="CPU settings measured at once (their processes share "
                      "the cores; OpenMP threads spin where cores are oversubscribed)")
  args = parser.parse_args()
  if args.jobs < 1:
    raise ValueError(f"--jobs {args.jobs}: must be >= 1")
  if not 1 <= args.sizes[0] < args.sizes[1]:
    raise ValueError(f"--sizes {args.sizes[0]} {args.sizes[1]}: need 1 <= small < large")
  args.device = "cuda:0" if args.device == "cuda" else args.device
  cuda = args.device.startswith("cuda")
  if not args.no_table:
    table(args, "max_memory_allocated" if cuda else "peak RSS above the step's baseline, a fresh process per setting")
  if args.check and not cuda:
    print("\nsecond method: peak of live tensor bytes during the step (torch.profiler's allocation timeline), "
          "same slope, MiB per env")
    print("| resolution | ours mini-batch (lean) | ours total (lean) | peers mini-batch | peers total | lean / peers |")
    print("|---|---|---|---|---|---|")
    for name in args.resolutions:
      lean = per_env(name, "ours", True, args, "profiler")
      peers = per_env(name, "peers", False, args, "profiler")
      print(f"| {name} | {lean['minibatch'] / MIB:.3f} | {lean['total'] / MIB:.3f} | {peers['minibatch'] / MIB:.3f} "
            f"| {peers['total'] / MIB:.3f} | {lean['total'] / peers['total']:.3f} |", flush=True)


if __name__ == "__main__":
  main()
