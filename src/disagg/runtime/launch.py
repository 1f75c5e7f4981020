"""`disagg train --sims S --learners L` on one machine: start every rank, print the topology, watch them.

Each rank is this same command line in a child process with RANK / WORLD_SIZE / MASTER_* set (what
torchrun sets across nodes). A rank that fails gives the others `grace` seconds to notice and exit (the
learner checkpoints first); then the rest are killed. The ranks run in their own process group, so a
Ctrl-C in the terminal reaches this launcher only, which passes it (or a SIGTERM) on once, to the
learners: they checkpoint and stop their sims. A second Ctrl-C kills every rank at once. No rank is left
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

from disagg.rl.faults import STOP_SIGNALS, Interrupted
from disagg.runtime.topology import backend, describe, layout

POLL_S = 0.2
"""How often the launcher looks at its children."""


def free_port() -> int:
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


def _interrupt(signum: int, frame) -> None:
  raise Interrupted(signum)


def _stop(procs: list[subprocess.Popen], grace: float) -> None:
  """Wait up to `grace` seconds for every rank to exit, then kill what is left; a second stop signal
  kills at once."""
  deadline = time.monotonic() + grace
  try:
    while any(p.poll() is None for p in procs) and time.monotonic() < deadline:
      time.sleep(POLL_S)
  except Interrupted:
    pass
  finally:
    for p in procs:
      if p.poll() is None:
        p.kill()
        p.wait()


def launch_local(argv: list[str], cfg, command: str = "train") -> int:
  """Run every rank of `cfg`'s topology (`disagg <command> argv`) as a child of this process; returns the
  run's exit code."""
  topo = cfg.topology
  world = topo.world_size
  num_gpus = torch.cuda.device_count()
  kind = backend(topo, layout(topo, num_gpus, cfg.device))  # a layout that cannot run is refused here
  port = topo.master_port or free_port()
  print(f"[disagg] {world} ranks: {topo.learners} learner(s) x {topo.sims} sim(s), {cfg.num_envs} envs per "
        f"simulating rank, {kind}, rendezvous 127.0.0.1:{port}\n{describe(topo, cfg.num_envs, num_gpus, cfg.device)}",
        flush=True)
  # The ranks share this machine's cores: without a split each takes them all, and on a small machine
  # the oversubscribed ranks run many times slower (as torchrun, unless the user set OMP_NUM_THREADS).
  threads = os.environ.get("OMP_NUM_THREADS") or str(max(1, (os.cpu_count() or 1) // world))
  base = {**os.environ, "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port), "WORLD_SIZE": str(world),
          "LOCAL_WORLD_SIZE": str(world), "OMP_NUM_THREADS": threads}
  cmd = [sys.executable, "-m", "disagg.cli", command, *argv]
  previous = {s: signal.signal(s, _interrupt) for s in STOP_SIGNALS}
  grace = topo.step_timeout + 30.0
  procs: list[subprocess.Popen] = []
  try:
    try:
      for r in range(world):  # process_group=0: each rank leads its own group, out of the terminal's reach
        procs.append(subprocess.Popen(cmd, env={**base, "RANK": str(r), "LOCAL_RANK": str(r)}, process_group=0))
      while True:
        codes = [p.poll() for p in procs]
        if all(c is not None for c in codes):
          break
        if any(c not in (None, 0) for c in codes):
          _stop(procs, grace)
          break
        time.sleep(POLL_S)
    except Interrupted as stop:
      learners = range(0, world, topo.sims + 1)  # the sims stop when their learner says so
      for r in learners:
        if r < len(procs) and procs[r].poll() is None:
          procs[r].send_signal(stop.signum)
      _stop(procs, grace)
      return stop.exit_code
  finally:
    for s, handler in previous.items():
      signal.signal(s, handler)
  codes = [p.returncode for p in procs]
  failed = [(r, c) for r, c in enumerate(codes) if c != 0]
  if failed:
    print(f"[disagg] ranks exited non-zero: {', '.join(f'rank {r}: {c}' for r, c in failed)}", file=sys.stderr)
    return next((c for r, c in failed if c > 0), 1)
  return 0
