"""`disagg train --sims S --learners L` on one machine: start every rank, print the topology, watch them.

Each rank is this same command line in a child process with RANK / WORLD_SIZE / MASTER_* set (what
torchrun sets across nodes). A rank that fails gives the others `grace` seconds to notice and exit (the
learner checkpoints first); then the rest are killed. Ctrl-C is passed on to every rank. No rank is left
running when this returns.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time

import torch

from disagg.runtime.topology import describe

POLL_S = 0.2
"""How often the launcher looks at its children."""


def free_port() -> int:
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


def _stop(procs: list[subprocess.Popen], grace: float, sig=None) -> None:
  if sig is not None:
    for p in procs:
      if p.poll() is None:
        p.send_signal(sig)
  deadline = time.monotonic() + grace
  while any(p.poll() is None for p in procs) and time.monotonic() < deadline:
    time.sleep(POLL_S)
  for p in procs:
    if p.poll() is None:
      p.kill()
      p.wait()


def launch_local(argv: list[str], cfg) -> int:
  """Run every rank of `cfg`'s topology as a child of this process; returns the run's exit code."""
  topo = cfg.topology
  world = topo.world_size
  port = topo.master_port or free_port()
  print(f"[disagg] {world} ranks: {topo.learners} learner(s) x {topo.sims} sim(s), {cfg.num_envs} envs per "
        f"simulating rank, rendezvous 127.0.0.1:{port}\n{describe(topo, cfg.num_envs, torch.cuda.device_count())}",
        flush=True)
  base = {**os.environ, "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port), "WORLD_SIZE": str(world),
          "LOCAL_WORLD_SIZE": str(world)}
  cmd = [sys.executable, "-m", "disagg.cli", "train", *argv]
  procs = [subprocess.Popen(cmd, env={**base, "RANK": str(r), "LOCAL_RANK": str(r)}) for r in range(world)]
  grace = topo.step_timeout + 30.0
  try:
    while True:
      codes = [p.poll() for p in procs]
      if all(c is not None for c in codes):
        break
      if any(c not in (None, 0) for c in codes):
        _stop(procs, grace)
        break
      time.sleep(POLL_S)
  except KeyboardInterrupt:
    _stop(procs, grace, signal.SIGINT)
    return 130
  codes = [p.returncode for p in procs]
  failed = [(r, c) for r, c in enumerate(codes) if c != 0]
  if failed:
    print(f"[disagg] ranks exited non-zero: {', '.join(f'rank {r}: {c}' for r, c in failed)}", file=sys.stderr)
    return next((c for r, c in failed if c > 0), 1)
  return 0
