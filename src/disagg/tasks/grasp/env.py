"""`GraspEnv`: mjlab's manager-based env plus the per-step extras a learner logs.

After every `step`, `extras` holds, besides mjlab's `log`:
  `reward_terms`: {term: [N] float} this step's weighted reward of each term,
  `success`:      [N] bool, the object within the success threshold of the goal (judged before an
                  auto-reset, so a world that succeeded on its last step says so),
  `episode`:      {`done`: [N] bool, `return`: [N], `length`: [N] int, `success`: [N] bool} for the
                  episodes that ended this step (meaningful where `done`; `success`: ever succeeded).
"""

from __future__ import annotations

import torch
from mjlab.envs import ManagerBasedRlEnv

from disagg.tasks.grasp import mdp


class GraspEnv(ManagerBasedRlEnv):
  def __init__(self, cfg, device: str, goal: tuple[float, float, float], success_threshold: float,
               **kwargs) -> None:
    self._goal = goal
    self._success_threshold = success_threshold
    super().__init__(cfg=cfg, device=device, **kwargs)
    n = self.num_envs
    self._episode_return = torch.zeros(n, device=self.device)
    self._episode_success = torch.zeros(n, dtype=torch.bool, device=self.device)
    self._final_success = torch.zeros(n, dtype=torch.bool, device=self.device)
    self._final_length = torch.zeros(n, dtype=torch.long, device=self.device)

  def success(self) -> torch.Tensor:
    """[N] bool: the object within the success threshold of the goal, now."""
    return mdp.success(self, self._goal, self._success_threshold).bool()

  def _reset_idx(self, env_ids: torch.Tensor | None = None) -> None:
    # Called on the terminal state, before mjlab resets it: keep what the episode ended with.
    if env_ids is not None:
      self._final_success[env_ids] = self.success()[env_ids]
      self._final_length[env_ids] = self.episode_length_buf[env_ids]
    super()._reset_idx(env_ids)

  def step(self, action: torch.Tensor):
    obs, reward, terminated, truncated, extras = super().step(action)
    done = terminated | truncated
    success = torch.where(done, self._final_success, self.success())
    self._episode_return += reward
    self._episode_success |= success
    extras["reward_terms"] = {name: self.reward_manager._step_reward[:, i] * self.step_dt_scale
                              for i, name in enumerate(self.reward_manager.active_terms)}
    extras["success"] = success
    extras["episode"] = {"done": done, "return": self._episode_return.clone(),
                         "length": torch.where(done, self._final_length, self.episode_length_buf),
                         "success": self._episode_success.clone()}
    self._episode_return[done] = 0.0
    self._episode_success[done] = False
    return obs, reward, terminated, truncated, extras

  @property
  def step_dt_scale(self) -> float:
    """The factor mjlab applies to weighted reward terms (dt when rewards are scaled by dt)."""
    return self.step_dt if self.cfg.scale_rewards_by_dt else 1.0
