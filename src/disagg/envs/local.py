"""`LocalEnvs`: an mjlab env in this process, seen through the env-group interface the learner uses."""

from __future__ import annotations

import math

import torch

from disagg.envs.spec import EnvGroup, EnvSpec, ObsSpec, StepBatch

_DTYPE_NAMES = {torch.float32: "float32", torch.float16: "float16", torch.uint16: "uint16",
                torch.uint8: "uint8", torch.bool: "bool"}


def flatten_obs(obs: dict) -> dict[str, torch.Tensor]:
  """mjlab's {group: tensor | {term: tensor}} -> {name: tensor}; a one-term group keeps the group's name."""
  flat = {}
  for group, value in obs.items():
    if isinstance(value, dict):
      if len(value) == 1:
        flat[group] = next(iter(value.values()))
      else:
        flat.update({f"{group}/{term}": t for term, t in value.items()})
    else:
      flat[group] = value
  return flat


class LocalEnvs(EnvGroup):
  """Runs an mjlab `ManagerBasedRlEnv` (ours or mjlab's own tasks) in-process."""

  def __init__(self, env) -> None:
    self.env = env
    self.device = torch.device(env.device)
    obs, _ = env.reset()
    self._last_obs = flatten_obs(obs)
    self.spec = EnvSpec(
      obs=tuple(ObsSpec(name, tuple(t.shape[1:]), _DTYPE_NAMES[t.dtype]) for name, t in self._last_obs.items()),
      action_dim=env.action_manager.total_action_dim,
      num_envs=env.num_envs,
      episode_length=int(math.ceil(env.max_episode_length)),
      reward_terms=tuple(env.reward_manager.active_terms),
      num_objects=getattr(env, "num_objects", 0),
    )
    self._return = torch.zeros(env.num_envs, device=self.device)
    self._length = torch.zeros(env.num_envs, dtype=torch.long, device=self.device)

  def reset(self) -> dict[str, torch.Tensor]:
    return self._last_obs

  def step(self, actions: torch.Tensor) -> StepBatch:
    obs, reward, terminated, truncated, extras = self.env.step(actions)
    episode = extras.get("episode")
    if episode is not None:  # GraspEnv reports its own episode statistics and success
      ret, length, success = episode["return"], episode["length"], episode["success"]
      terms = extras["reward_terms"]
      grasp = {"success": extras["success"].bool(), "object_index": extras["object_index"],
               "episode_time_to_success": episode["time_to_success"].float()}
    else:
      done = terminated | truncated
      self._return += reward
      self._length += 1
      ret, length = self._return.clone(), self._length.clone()
      success = torch.zeros_like(done)
      self._return[done] = 0.0
      self._length[done] = 0
      terms = self._reward_terms()
      grasp = {}
    self._last_obs = flatten_obs(obs)
    return StepBatch(obs=self._last_obs, reward=reward.float(), terminated=terminated.bool(),
                     truncated=truncated.bool(), episode_return=ret, episode_length=length,
                     episode_success=success.bool(), reward_terms=terms, **grasp)

  def set_adr_level(self, level: int, increments: int) -> None:
    """Forwarded to the env when it has ADR ranges (the grasp tasks); other mjlab tasks have none."""
    if hasattr(self.env, "set_adr_level"):
      self.env.set_adr_level(level, increments)

  def _reward_terms(self) -> dict[str, torch.Tensor]:
    """{term: [N] float32} this step's weighted reward of each term of mjlab's reward manager, scaled as
    mjlab scales the reward it returns (by dt when `scale_rewards_by_dt`)."""
    manager = self.env.reward_manager
    scale = self.env.step_dt if self.env.cfg.scale_rewards_by_dt else 1.0
    return {name: manager._step_reward[:, i].float() * scale for i, name in enumerate(manager.active_terms)}

  def close(self) -> None:
    self.env.close()
