"""The experience buffer, on the learner's device, laid out [H, N, ...] from the env's spec.

Memory is the point: observations stay in their env dtype (uint16 depth, uint8 RGB), LSTM states are kept
only at the first step of each sequence (sequence length = horizon, or a divisor of it) and the done
masks reset them inside a sequence, and mini-batches are index selections over environments.
"""

from __future__ import annotations

import torch

from disagg.envs.spec import EnvSpec


class RolloutStorage:
  def __init__(self, spec: EnvSpec, groups: tuple[str, ...], horizon: int, seq_len: int,
               state_shapes: dict[str, tuple[int, int]], device) -> None:
    """`state_shapes`: core name -> (layers, hidden) of each recurrent core (0, 0 for none)."""
    if horizon < 1:
      raise ValueError(f"--ppo.horizon {horizon}: must be >= 1")
    if seq_len < 1 or horizon % seq_len:
      raise ValueError(f"--ppo.seq-len {seq_len}: must divide the horizon {horizon}")
    h, n, a = horizon, spec.num_envs, spec.action_dim
    self.horizon, self.seq_len, self.num_envs, self.device = h, seq_len, n, torch.device(device)
    self.num_seqs = h // seq_len

    def zeros(*shape, dtype=torch.float32):
      return torch.zeros(shape, dtype=dtype, device=self.device)

    self.obs = {g: zeros(h, n, *spec.group(g).shape, dtype=spec.group(g).torch_dtype) for g in groups}
    self.actions = zeros(h, n, a)  # [H, N, A] sampled (unclipped) actions
    self.mean = zeros(h, n, a)  # [H, N, A] Gaussian mean at rollout (for the KL)
    self.log_prob = zeros(h, n)
    self.values = zeros(h, n)  # denormalized value estimates
    self.rewards = zeros(h, n)  # scaled, with time-out bootstrap folded in
    self.dones = zeros(h, n, dtype=torch.bool)  # the episode ended at this step
    self.starts = zeros(h, n, dtype=torch.bool)  # this step is an episode's first
    self.advantages = zeros(h, n)
    self.returns = zeros(h, n)
    # [S, layers, N, hidden]: the state entering step s * seq_len, before that step's start mask.
    self.states = {core: (zeros(self.num_seqs, layers, n, hidden), zeros(self.num_seqs, layers, n, hidden))
                   for core, (layers, hidden) in state_shapes.items()}

  def tensors(self) -> list[torch.Tensor]:
    out = [*self.obs.values(), self.actions, self.mean, self.log_prob, self.values, self.rewards, self.dones,
           self.starts, self.advantages, self.returns]
    for h, c in self.states.values():
      out += [h, c]
    return out

  def nbytes(self) -> int:
    return sum(t.numel() * t.element_size() for t in self.tensors())

  def add(self, t: int, obs: dict[str, torch.Tensor], state: dict[str, tuple[torch.Tensor, torch.Tensor]],
          starts: torch.Tensor, actions: torch.Tensor, mean: torch.Tensor, log_prob: torch.Tensor,
          values: torch.Tensor) -> None:
    """Record what the policy saw and did at step t (rewards and dones come with `add_outcome`)."""
    for g, buf in self.obs.items():
      buf[t].copy_(obs[g])
    if t % self.seq_len == 0:
      s = t // self.seq_len
      for core, (h, c) in state.items():
        self.states[core][0][s].copy_(h)
        self.states[core][1][s].copy_(c)
    self.starts[t] = starts
    self.actions[t] = actions
    self.mean[t] = mean
    self.log_prob[t] = log_prob
    self.values[t] = values

  def add_outcome(self, t: int, rewards: torch.Tensor, dones: torch.Tensor) -> None:
    self.rewards[t] = rewards
    self.dones[t] = dones

  @torch.no_grad()
  def compute_returns(self, next_value: torch.Tensor, gamma: float, lam: float) -> None:
    """Generalized advantage estimation over the horizon, cut where episodes end."""
    advantage = torch.zeros_like(next_value)
    for t in reversed(range(self.horizon)):
      following = next_value if t == self.horizon - 1 else self.values[t + 1]
      alive = (~self.dones[t]).float()
      delta = self.rewards[t] + gamma * following * alive - self.values[t]
      advantage = delta + gamma * lam * alive * advantage
      self.advantages[t] = advantage
    self.returns.copy_(self.advantages + self.values)

  def minibatch_envs(self, num_minibatches: int, generator: torch.Generator) -> list[torch.Tensor]:
    """A random split of the env indices into `num_minibatches` groups."""
    if not 1 <= num_minibatches <= self.num_envs:
      raise ValueError(f"--ppo.num-minibatches {num_minibatches}: must lie in [1, num_envs={self.num_envs}]")
    perm = torch.randperm(self.num_envs, generator=generator, device=generator.device).to(self.device)
    return list(perm.chunk(num_minibatches))

  def samples(self, sample_ids: torch.Tensor) -> dict:
    """Single steps picked over the flattened [H * N] axis, as sequences of length 1 ([1, B, ...]).

    Only for feed-forward policies, which need no hidden state: their mini-batches then mix steps and
    envs freely (as rsl_rl does) instead of taking whole env histories."""
    def pick(x: torch.Tensor) -> torch.Tensor:
      return x.flatten(0, 1).index_select(0, sample_ids).unsqueeze(0)

    return {
      "obs": {g: pick(x) for g, x in self.obs.items()},
      "actions": pick(self.actions), "mean": pick(self.mean), "log_prob": pick(self.log_prob),
      "values": pick(self.values), "advantages": pick(self.advantages), "returns": pick(self.returns),
      "starts": pick(self.starts), "states": {},
    }

  def minibatch_samples(self, num_minibatches: int, generator: torch.Generator) -> list[torch.Tensor]:
    """A random split of the H * N step indices into `num_minibatches` groups."""
    total = self.horizon * self.num_envs
    if not 1 <= num_minibatches <= total:
      raise ValueError(f"--ppo.num-minibatches {num_minibatches}: must lie in [1, {total}]")
    perm = torch.randperm(total, generator=generator, device=generator.device).to(self.device)
    return list(perm.chunk(num_minibatches))

  def sequences(self, env_ids: torch.Tensor) -> dict:
    """The mini-batch of envs `env_ids` as B' = S * B sequences of length L (time-major, [L, B', ...])."""
    s, l, b = self.num_seqs, self.seq_len, len(env_ids)

    def seq(x: torch.Tensor) -> torch.Tensor:
      picked = x.index_select(1, env_ids)  # [H, B, ...]
      return picked.view(s, l, b, *x.shape[2:]).transpose(0, 1).reshape(l, s * b, *x.shape[2:])

    def state(x: torch.Tensor) -> torch.Tensor:  # [S, layers, N, hidden] -> [layers, S * B, hidden]
      picked = x.index_select(2, env_ids)
      return picked.permute(1, 0, 2, 3).reshape(x.shape[1], s * b, x.shape[3])

    return {
      "obs": {g: seq(x) for g, x in self.obs.items()},
      "actions": seq(self.actions), "mean": seq(self.mean), "log_prob": seq(self.log_prob),
      "values": seq(self.values), "advantages": seq(self.advantages), "returns": seq(self.returns),
      "starts": seq(self.starts),
      "states": {core: (state(h), state(c)) for core, (h, c) in self.states.items()},
    }
