"""What data-parallel learners share: averaged gradients, summed statistics, averaged scalars."""

from __future__ import annotations

import torch
import torch.distributed as dist


class Collective:
  """All-reduce helpers over the learner ranks (`group`), on `device` (CUDA for NCCL, CPU for gloo)."""

  def __init__(self, group, device) -> None:
    self.group, self.device = group, torch.device(device)
    self.size = dist.get_world_size(group)

  def sum(self, x: torch.Tensor) -> torch.Tensor:
    out = x.detach().to(self.device, dtype=torch.float64 if x.dtype == torch.float64 else torch.float32, copy=True)
    dist.all_reduce(out, group=self.group)
    return out.to(x.device)

  def mean_scalar(self, value: float) -> float:
    return float(self.sum(torch.tensor([value], dtype=torch.float64)).item()) / self.size

  def average_gradients(self, params) -> None:
    """One flat all-reduce of every gradient, divided by the number of learners."""
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
      return
    flat = torch.cat([g.reshape(-1) for g in grads]).to(self.device)
    dist.all_reduce(flat, group=self.group)
    flat /= self.size
    offset = 0
    for g in grads:
      g.copy_(flat[offset:offset + g.numel()].view_as(g))
      offset += g.numel()
