"""The simulator rank's loop (the paper's Algorithm 1): handshake, then step on every action message.

    send spec; send reset observations
    loop: receive actions -> env.step -> pack -> send       (until the learner says stop)

An exception inside the env is sent to the learner as an error message (so it can name it) before this
rank exits non-zero; a learner that disappears makes the receive fail instead of hanging.
"""

from __future__ import annotations

import traceback

import torch
import torch.distributed as dist

from disagg.runtime import wire
from disagg.runtime.handshake import sim_handshake


def run_sim(envs, learner_rank: int, comm_device) -> int:
  """Serve `envs` to the learner until it stops the run; returns the number of steps served."""
  comm_device = torch.device(comm_device)
  spec = envs.spec
  sim_handshake(spec, learner_rank, comm_device)
  step_layout, action_layout = wire.step_layout(spec), wire.action_layout(spec)
  out_buf, in_buf = step_layout.buffer(comm_device), action_layout.buffer(comm_device)
  out, inp = step_layout.views(out_buf), action_layout.views(in_buf)
  wire.pack_reset(out, spec, envs.reset())
  dist.send(out_buf, dst=learner_rank)
  steps = 0
  while True:
    dist.recv(in_buf, src=learner_rank)
    command, _ = inp["header"].tolist()
    if command == wire.COMMAND_STOP:
      return steps
    steps += 1
    try:
      batch = envs.step(inp["actions"].to(envs.device))
      wire.pack_step(out, spec, batch, steps)
    except Exception as err:
      wire.pack_error(out, steps, f"{type(err).__name__}: {err}\n{traceback.format_exc(limit=3)}")
      dist.send(out_buf, dst=learner_rank)
      raise
    dist.send(out_buf, dst=learner_rank)
