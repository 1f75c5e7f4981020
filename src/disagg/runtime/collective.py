"""What data-parallel learners share: averaged gradients, summed statistics, averaged scalars.

Every all-reduce waits at most a timeout: the start timeout until the learners are in step (their first
gradient all-reduce: until then one may still be compiling its sims' kernels), the step timeout after.
A peer that failed or hangs raises `PeerFault` naming the learners, so this learner checkpoints and
exits instead of blocking.
"""

from __future__ import annotations

from datetime import timedelta

import torch
import torch.distributed as dist

from disagg.rl.faults import PeerFault


class Collective:
  """All-reduce helpers over the learner ranks (`group`, the ranks `ranks`), on `device` (CUDA for NCCL,
  CPU for gloo)."""

  def __init__(self, group, device, ranks: tuple[int, ...], step_timeout: float, start_timeout: float) -> None:
    self.group, self.device, self.ranks = group, torch.device(device), tuple(ranks)
    self.size = dist.get_world_size(group)
    self.step_timeout = timedelta(seconds=step_timeout)
    self.timeout = timedelta(seconds=start_timeout)

  def _all_reduce(self, x: torch.Tensor, what: str) -> None:
    try:
      dist.all_reduce(x, group=self.group, async_op=True).wait(timeout=self.timeout)
    except RuntimeError as err:
      abort_nccl()
      raise PeerFault(f"learner ranks {', '.join(map(str, self.ranks))}: the all-reduce of {what} did not complete "
                      f"within {self.timeout.total_seconds():g} s (a learner failed or hangs): "
                      f"{str(err).splitlines()[0][:300]}") from err

  def sum(self, x: torch.Tensor) -> torch.Tensor:
    out = x.detach().to(self.device, dtype=torch.float64 if x.dtype == torch.float64 else torch.float32, copy=True)
    self._all_reduce(out, "statistics")
    return out.to(x.device)

  def mean_scalar(self, value: float) -> float:
    return float(self.sum(torch.tensor([value], dtype=torch.float64)).item()) / self.size

  def average_gradients(self, params) -> None:
    """One flat all-reduce of every gradient, divided by the number of learners."""
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
      return
    flat = torch.cat([g.reshape(-1) for g in grads]).to(self.device)
    self._all_reduce(flat, "gradients")
    self.timeout = self.step_timeout  # the learners are in step from here on
    flat /= self.size
    offset = 0
    for g in grads:
      g.copy_(flat[offset:offset + g.numel()].view_as(g))
      offset += g.numel()


def abort_nccl() -> None:
  """After a fault under NCCL: abort the communicators, so that GPU streams waiting on the failed
  operation go on (the checkpoint then copies from them). Nothing to do under gloo."""
  if dist.is_initialized() and dist.get_backend() == "nccl":
    dist.distributed_c10d._abort_process_group()
