"""`RemoteEnvs`: the env-group interface on a learner, over the simulator ranks it serves.

Each step sends one action message to every sim and receives one step message from every sim, all
concurrently; a sim that reports an error, dies, or sends nothing within the step timeout raises
`SimulatorError` naming its rank, so the learner can checkpoint and exit instead of hanging.
"""

from __future__ import annotations

from datetime import timedelta

import torch
import torch.distributed as dist

from disagg.envs.spec import EnvGroupError, EnvSpec, StepBatch
from disagg.runtime import wire
from disagg.runtime.handshake import learner_handshake


class SimulatorError(EnvGroupError):
  """A simulator failed; the message names its rank and what happened."""


class RemoteEnvs:
  def __init__(self, sim_ranks: tuple[int, ...], device, comm_device, step_timeout: float) -> None:
    self.sim_ranks, self.device = sim_ranks, torch.device(device)
    self.comm_device = torch.device(comm_device)
    self.timeout = timedelta(seconds=step_timeout)
    self.sim_specs = learner_handshake(sim_ranks, self.comm_device)
    first = self.sim_specs[0]
    self.spec = EnvSpec(obs=first.obs, action_dim=first.action_dim, num_envs=sum(s.num_envs for s in self.sim_specs),
                        episode_length=first.episode_length, reward_terms=first.reward_terms)
    self.step_layouts = [wire.step_layout(s) for s in self.sim_specs]
    self.action_layouts = [wire.action_layout(s) for s in self.sim_specs]
    self.step_buffers = [lay.buffer(self.comm_device) for lay in self.step_layouts]
    self.action_buffers = [lay.buffer(self.comm_device) for lay in self.action_layouts]
    self.step_views = [lay.views(b) for lay, b in zip(self.step_layouts, self.step_buffers)]
    self.action_views = [lay.views(b) for lay, b in zip(self.action_layouts, self.action_buffers)]
    bounds = [0]
    for s in self.sim_specs:
      bounds.append(bounds[-1] + s.num_envs)
    self.slices = [slice(a, b) for a, b in zip(bounds[:-1], bounds[1:])]
    self.steps = 0
    self._reset_obs = self._receive_all()

  def _fault(self, rank: int, what: str, err: Exception) -> SimulatorError:
    return SimulatorError(f"sim rank {rank}: no {what} within {self.timeout.total_seconds():g} s "
                          f"(it crashed or hangs): {str(err).splitlines()[0][:300]}")

  def _post(self, op, buf: torch.Tensor, rank: int, what: str):
    """Start a send or receive with `rank`; a broken connection is reported as that sim's fault."""
    try:
      return op(buf, rank)
    except RuntimeError as err:
      raise self._fault(rank, what, err) from err

  def _wait(self, works, what: str) -> None:
    for rank, work in zip(self.sim_ranks, works):
      try:
        work.wait(timeout=self.timeout)
      except RuntimeError as err:
        raise self._fault(rank, what, err) from err

  def _receive_all(self) -> StepBatch:
    works = [self._post(dist.irecv, buf, r, "step message") for buf, r in zip(self.step_buffers, self.sim_ranks)]
    self._wait(works, "step message")
    for rank, views in zip(self.sim_ranks, self.step_views):
      error = wire.read_error(views)
      if error is not None:
        raise SimulatorError(f"sim rank {rank} failed: {error}")
    parts = [wire.unpack_step(v, s) for v, s in zip(self.step_views, self.sim_specs)]
    return _concat(parts, self.device)

  def reset(self) -> dict[str, torch.Tensor]:
    return self._reset_obs.obs

  def step(self, actions: torch.Tensor) -> StepBatch:
    self.steps += 1
    sends = []
    for rank, views, buf, part in zip(self.sim_ranks, self.action_views, self.action_buffers, self.slices):
      views["header"].copy_(torch.tensor([wire.COMMAND_STEP, self.steps]))
      views["actions"].copy_(actions[part])
      sends.append(self._post(dist.isend, buf, rank, "acceptance of its actions"))
    batch = self._receive_all()
    self._wait(sends, "acceptance of its actions")
    return batch

  def close(self) -> None:
    """Tell every sim to stop (best effort: a dead sim cannot listen)."""
    for rank, views, buf in zip(self.sim_ranks, self.action_views, self.action_buffers):
      views["header"].copy_(torch.tensor([wire.COMMAND_STOP, self.steps]))
      try:
        dist.isend(buf, dst=rank).wait(timeout=self.timeout)
      except RuntimeError:
        continue


def _concat(parts: list[StepBatch], device) -> StepBatch:
  """One StepBatch over all sims (the one copy from the receive buffers, onto the learner's device)."""
  def cat(xs):
    return torch.cat([x.to(device, non_blocking=True) for x in xs]) if len(xs) > 1 else xs[0].to(device, copy=True)

  return StepBatch(obs={k: cat([p.obs[k] for p in parts]) for k in parts[0].obs},
                   reward=cat([p.reward for p in parts]), terminated=cat([p.terminated for p in parts]),
                   truncated=cat([p.truncated for p in parts]), episode_return=cat([p.episode_return for p in parts]),
                   episode_length=cat([p.episode_length for p in parts]),
                   episode_success=cat([p.episode_success for p in parts]),
                   reward_terms={k: cat([p.reward_terms[k] for p in parts]) for k in parts[0].reward_terms})
