"""Per-step round trip of the wire messages against the transport floor and an in-process copy.

Two ranks on this machine (gloo over loopback on CPU; NCCL GPU to GPU with --device cuda on two GPUs).
Each round trip: the learner sends one action message, the sim answers with one step message.
  packed:  sim packs a StepBatch into its step message, learner unpacks it (views) into its storage
  floor:   the same byte counts as single contiguous tensors, no packing, no unpacking
  memcpy:  an in-process copy of the step message's bytes
Depth 160x120 (uint16) plus the Depth task's vector groups and reward terms.

  python benchmarks/wire.py --num-envs 256 1024 4096 --reps 20
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from datetime import timedelta

import torch
import torch.distributed as dist

from disagg.envs.spec import EnvSpec, ObsSpec, StepBatch
from disagg.rl.storage import RolloutStorage
from disagg.runtime import wire

TERMS = ("reach", "object_to_goal", "lift", "finger_curl", "action")


def spec(n: int) -> EnvSpec:
  return EnvSpec(obs=(ObsSpec("proprio", (75,), "float32"), ObsSpec("privileged", (50,), "float32"),
                      ObsSpec("depth", (1, 120, 160), "uint16")), action_dim=11, num_envs=n, episode_length=600,
                 reward_terms=TERMS)


def fake_batch(s: EnvSpec, device) -> StepBatch:
  n = s.num_envs
  zeros = torch.zeros(n, dtype=torch.bool, device=device)
  return StepBatch(obs={"proprio": torch.randn(n, 75, device=device), "privileged": torch.randn(n, 50, device=device),
                        "depth": torch.randint(500, 1300, (n, 1, 120, 160), device=device).to(torch.uint16)},
                   reward=torch.randn(n, device=device), terminated=zeros, truncated=zeros,
                   episode_return=torch.zeros(n, device=device), episode_length=torch.zeros(n, dtype=torch.long,
                   device=device), episode_success=zeros, reward_terms={t: torch.randn(n, device=device) for t in TERMS})


def rank_main(rank: int, counts: list[int], reps: int, device: str) -> None:
  dist.init_process_group("nccl" if device.startswith("cuda") else "gloo", rank=rank, world_size=2,
                          timeout=timedelta(seconds=600))
  dev = torch.device(f"cuda:{rank}") if device.startswith("cuda") else torch.device("cpu")
  for n in counts:
    s = spec(n)
    step_layout, action_layout = wire.step_layout(s), wire.action_layout(s)
    step_buf, action_buf = step_layout.buffer(dev), action_layout.buffer(dev)
    step_views, action_views = step_layout.views(step_buf), action_layout.views(action_buf)
    floor_step, floor_action = torch.empty_like(step_buf), torch.empty_like(action_buf)
    if rank == 1:  # the simulator
      batch = fake_batch(s, dev)
      for _ in range(reps + 2):
        dist.recv(action_buf, 0)
        wire.pack_step(step_views, s, batch, 1)
        dist.send(step_buf, 0)
      for _ in range(reps + 2):
        dist.recv(floor_action, 0)
        dist.send(floor_step, 0)
      continue
    storage = RolloutStorage(s, s.names, 2, 1, {}, dev)
    actions = torch.zeros(n, 11, device=dev)

    def packed(t):
      action_views["actions"].copy_(actions)
      dist.send(action_buf, 1)
      dist.recv(step_buf, 1)
      got = wire.unpack_step(step_views, s)
      for g, buf in storage.obs.items():
        buf[t % 2].copy_(got.obs[g])
      storage.rewards[t % 2].copy_(got.reward)
      storage.dones[t % 2].copy_(got.terminated | got.truncated)

    def floor(t):
      dist.send(floor_action, 1)
      dist.recv(floor_step, 1)

    results = {}
    for name, fn in (("packed", packed), ("floor", floor)):
      for t in range(2):
        fn(t)
      if dev.type == "cuda":
        torch.cuda.synchronize()
      start = time.perf_counter()
      for t in range(reps):
        fn(t)
      if dev.type == "cuda":
        torch.cuda.synchronize()
      results[name] = (time.perf_counter() - start) / reps
    dst = torch.empty_like(step_buf)
    start = time.perf_counter()
    for _ in range(reps):
      dst.copy_(step_buf)
    if dev.type == "cuda":
      torch.cuda.synchronize()
    results["memcpy"] = (time.perf_counter() - start) / reps
    mb = step_layout.nbytes / 1e6
    print(f"| {n} | {mb:.1f} | {results['packed'] * 1e3:.2f} | {results['floor'] * 1e3:.2f} | "
          f"{results['memcpy'] * 1e3:.2f} | {results['packed'] / results['floor']:.2f} |", flush=True)
  dist.destroy_process_group()


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--num-envs", type=int, nargs="+", default=[256, 1024, 4096])
  parser.add_argument("--reps", type=int, default=20)
  parser.add_argument("--device", default="cpu", help="cpu (gloo) or cuda (NCCL, needs two GPUs)")
  parser.add_argument("--rank", type=int, default=None, help=argparse.SUPPRESS)
  args = parser.parse_args()
  if args.rank is not None:
    rank_main(args.rank, args.num_envs, args.reps, args.device)
    return
  from disagg.runtime.launch import free_port

  env = {**os.environ, "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(free_port())}
  backend = "NCCL" if args.device.startswith("cuda") else "gloo"
  print(f"wire round trip per step on {args.device} ({backend}, 2 ranks on this machine, {os.cpu_count()} cores), "
        f"Depth 160x120, mean of {args.reps} after 2 warm-up")
  print("| envs | step message MB | packed ms | transport floor ms | memcpy ms | packed / floor |")
  print("|---|---|---|---|---|---|")
  sys.stdout.flush()
  cmd = [sys.executable, __file__, "--num-envs", *map(str, args.num_envs), "--reps", str(args.reps),
         "--device", args.device, "--rank"]
  procs = [subprocess.Popen([*cmd, str(r)], env=env) for r in range(2)]
  for p in procs:
    p.wait()


if __name__ == "__main__":
  main()
