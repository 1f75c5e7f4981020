"""The distillation buffer: the student's observations in their env dtype (uint8 stereo pairs), the
teacher's labels as floats, and the student's LSTM state at each sequence start; never the teacher's images.

Laid out as `RolloutStorage` (observations [H, blocks, block_envs, ...], the rest [H, N, ...], env i in
block i // block_envs), so mini-batches are whole env histories cut into sequences, replayed with
`RecurrentCore.sequence` exactly as in training.
"""

from __future__ import annotations

import torch

from disagg.envs.spec import EnvSpec, bits


class DistillStorage:
  def __init__(self, spec: EnvSpec, groups: tuple[str, ...], labels: dict[str, int], horizon: int, seq_len: int,
               state_shape: tuple[int, int], device, blocks: int = 1) -> None:
    """`groups`: the student's observation groups; `labels`: name -> size of each float label per step;
    `state_shape`: (layers, hidden) of the student's LSTM ((0, 0) for none)."""
    if horizon < 1:
      raise ValueError(f"--distill.horizon {horizon}: must be >= 1")
    if seq_len < 1 or horizon % seq_len:
      raise ValueError(f"--distill.seq-len {seq_len}: must divide the horizon {horizon}")
    n = spec.num_envs
    if n % blocks:
      raise ValueError(f"{n} envs in {blocks} blocks: blocks must divide the envs")
    self.horizon, self.seq_len, self.num_envs, self.device = horizon, seq_len, n, torch.device(device)
    self.num_seqs, self.blocks, self.block_envs = horizon // seq_len, blocks, n // blocks
    self.obs = {g: torch.zeros(horizon, blocks, n // blocks, *spec.group(g).shape, dtype=spec.group(g).torch_dtype,
                               device=self.device) for g in groups}
    self.starts = torch.zeros(horizon, n, dtype=torch.bool, device=self.device)  # [H, N] an episode's first step
    self.labels = {k: torch.zeros(horizon, n, size, device=self.device) for k, size in labels.items()}  # [H, N, D]
    layers, hidden = state_shape
    # [S, layers, N, hidden]: the state entering step s * seq_len, before that step's start mask
    self.states = tuple(torch.zeros(self.num_seqs, layers, n, hidden, device=self.device) for _ in range(2))

  def tensors(self) -> list[torch.Tensor]:
    return [*self.obs.values(), self.starts, *self.labels.values(), *self.states]

  def nbytes(self) -> int:
    return sum(t.numel() * t.element_size() for t in self.tensors())

  def add(self, t: int, obs: dict[str, torch.Tensor], state: tuple[torch.Tensor, torch.Tensor], starts: torch.Tensor,
          labels: dict[str, torch.Tensor]) -> None:
    """Step t: the student's observations (any layout with N envs, sim-major), the state entering it, its
    episode starts [N] and labels {name: [N, D]}."""
    for g, buf in self.obs.items():
      bits(buf[t]).copy_(bits(obs[g]).reshape(buf[t].shape))
    if t % self.seq_len == 0:
      for buf, x in zip(self.states, state):
        buf[t // self.seq_len].copy_(x)
    self.starts[t].copy_(starts.reshape(-1))
    for k, buf in self.labels.items():
      buf[t].copy_(labels[k].reshape(buf[t].shape))

  def minibatch_envs(self, num_minibatches: int, generator: torch.Generator) -> list[torch.Tensor]:
    """A random split of the env indices into `num_minibatches` groups."""
    perm = torch.randperm(self.num_envs, generator=generator, device=generator.device).to(self.device)
    return list(perm.chunk(num_minibatches))

  def sequences(self, env_ids: torch.Tensor) -> dict:
    """Envs `env_ids` as S * B sequences of length L, time-major: obs, starts, labels [L, S * B, ...] and the
    states entering each sequence [layers, S * B, hidden]."""
    s, l, b = self.num_seqs, self.seq_len, len(env_ids)
    block, index = env_ids // self.block_envs, env_ids % self.block_envs

    def seq(picked: torch.Tensor) -> torch.Tensor:  # [H, B, ...] -> [L, S * B, ...]
      return picked.view(s, l, b, *picked.shape[2:]).transpose(0, 1).reshape(l, s * b, *picked.shape[2:])

    def state(x: torch.Tensor) -> torch.Tensor:  # [S, layers, N, hidden] -> [layers, S * B, hidden]
      picked = x.index_select(2, env_ids)
      return picked.permute(1, 0, 2, 3).reshape(x.shape[1], s * b, x.shape[3])

    return {"obs": {g: seq(bits(x)[:, block, index].view(x.dtype)) for g, x in self.obs.items()},
            "starts": seq(self.starts.index_select(1, env_ids)),
            "labels": {k: seq(x.index_select(1, env_ids)) for k, x in self.labels.items()},
            "state": tuple(state(x) for x in self.states)}
