"""Running mean / variance normalizers: vector observations and value targets (never images)."""

from __future__ import annotations

import torch
from torch import nn


class RunningNorm(nn.Module):
  """Normalizes by a running mean and variance (Chan's parallel update), kept as buffers so they checkpoint."""

  def __init__(self, shape: tuple[int, ...], eps: float = 1e-5, clip: float = 5.0) -> None:
    super().__init__()
    self.eps, self.clip = eps, clip
    self.register_buffer("mean", torch.zeros(shape))
    self.register_buffer("var", torch.ones(shape))
    self.register_buffer("count", torch.tensor(0.0, dtype=torch.float64))

  @torch.no_grad()
  def update(self, x: torch.Tensor, reduce=None) -> None:
    """Fold a batch [B, *shape] into the statistics; `reduce` (a cross-rank sum) makes the batch global."""
    x = x.reshape(-1, *self.mean.shape).float()
    n = torch.tensor(float(x.shape[0]), device=x.device)
    s1, s2 = x.sum(dim=0), x.square().sum(dim=0)
    if reduce is not None:
      n, s1, s2 = reduce(n), reduce(s1), reduce(s2)
    if n.item() == 0:
      return
    batch_mean = s1 / n
    batch_var = (s2 / n - batch_mean.square()).clamp(min=0.0)
    n = float(n.item())
    total = self.count + n
    delta = batch_mean - self.mean
    self.mean += delta * (n / total).float()
    m2 = self.var * self.count.float() + batch_var * n + delta.square() * (self.count * n / total).float()
    self.var.copy_(m2 / total.float())
    self.count.copy_(total)

  def forward(self, x: torch.Tensor) -> torch.Tensor:
    return ((x - self.mean) / torch.sqrt(self.var + self.eps)).clamp(-self.clip, self.clip)

  def denormalize(self, x: torch.Tensor) -> torch.Tensor:
    return x * torch.sqrt(self.var + self.eps) + self.mean
