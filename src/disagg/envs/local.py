"""`LocalEnvs`: an mjlab env in this process, seen through the env-group interface the learner uses.

A world that blows up (its physics state non-finite, a non-finite reward, or MuJoCo Warp's contact or
constraint buffers overflowed: `nconmax` / `njmax`) is reset at once and reported (`StepBatch.bad_world`,
and `StepBatch.overflow_world` for an overflow): its episode ends as a termination with reward 0 and counts
in no episode statistic, and its observations are those of its fresh episode, so nothing non-finite reaches
the learner. The other worlds are untouched.

Which world overflowed: MuJoCo Warp flags a constraint-row (and CCD, sensor) overflow in the world's own
bits, but pools the contacts of all worlds (`nconmax * worlds`) and flags a full pool in every world. Such a
pooled overflow is charged to the worlds that hold at least their share of the pool (`nconmax`) of the
contacts it kept; those are reset, and the others' flags are cleared so that they step on. What the flags
cannot tell: which worlds' contacts were dropped when the pool filled; a world below its share may have
stepped once without some of its contacts. Where no world holds its share (a broadphase overflow, whose
candidate pairs Warp does not keep per world), every flagged world is reset, as before.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import warp as wp
from mjlab.utils.nan_guard import NanGuard
from mujoco_warp._src.types import OverflowType  # not re-exported by mujoco_warp 3.11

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


POOLED_OVERFLOW = int(OverflowType.BROADPHASE | OverflowType.NARROWPHASE)
"""Overflow bits MuJoCo Warp sets in every world when the batch's shared contact pool is full."""


def blown_up(env) -> tuple[torch.Tensor, torch.Tensor]:
  """([N] bool worlds whose physics state holds NaN or inf: mjlab's NaN guard test of qpos, qvel, qacc, the
  warm start, sensors; under classic MuJoCo (`--env.backend mujoco`) also the worlds MuJoCo warned about;
  [N] int32 MuJoCo Warp's overflow bits per world, which only a reset clears: zeros under classic MuJoCo,
  whose arena grows with the step's contacts)."""
  nonfinite = NanGuard.detect_nans(env.sim.data)
  bad_worlds = getattr(env.sim, "bad_worlds", None)
  if bad_worlds is not None:
    return nonfinite | bad_worlds(), torch.zeros(env.num_envs, dtype=torch.int32)
  return nonfinite, wp.to_torch(env.sim.wp_data.overflow)  # the flags, not a copy


def overflowed_worlds(env, flags: torch.Tensor) -> torch.Tensor:
  """[N] bool: the worlds to reset for the overflow bits `flags` [N] (see the module's doc); clears the pooled
  bits of the worlds that step on."""
  own = (flags & ~POOLED_OVERFLOW) != 0
  pooled = (flags & POOLED_OVERFLOW) != 0
  if not bool(pooled.any()):
    return own
  data = env.sim.wp_data
  kept = min(int(wp.to_torch(data.nacon)[0]), data.naconmax)
  worlds = wp.to_torch(data.contact.worldid)[:kept].long()
  held = torch.bincount(worlds, minlength=env.num_envs)  # [N] contacts of each world in the pool
  culprits = pooled & (held >= data.naconmax // data.nworld)
  if not bool(culprits.any()):
    return own | pooled
  flags[pooled & ~culprits] &= ~POOLED_OVERFLOW
  return own | culprits


def _rows(mask: torch.Tensor, new: torch.Tensor, old: torch.Tensor) -> torch.Tensor:
  """`new`'s rows where `mask` [N] is set, `old`'s elsewhere (any dtype: CUDA selects by element size)."""
  return torch.where(mask.view(-1, *[1] * (old.dim() - 1)), new, old)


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

  def spread_episodes(self, seed: int, env_offset: int = 0) -> None:
    """Move each env's episode clock to a random step in [0, episode length) (rsl_rl's `init_at_random_ep_len`,
    which mjlab's and Isaac Lab's train scripts set): the envs then time out at different steps instead of
    all at once, so every rollout holds every part of the episode. Env i's step is drawn from (`seed`,
    `env_offset` + i), so a run's clocks do not depend on how its envs are split over simulators. Only the
    clock moves; each env stays in its reset state, and its first episode is the shorter."""
    length = int(math.ceil(self.env.max_episode_length))
    start = [np.random.default_rng((seed, env_offset + i)).integers(length) for i in range(self.env.num_envs)]
    self.env.episode_length_buf[:] = torch.tensor(start, device=self.device)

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
    nonfinite, flags = blown_up(self.env)
    nonfinite = nonfinite | ~torch.isfinite(reward)
    bad = nonfinite | (flags != 0)
    overflow = torch.zeros_like(bad)
    obs = flatten_obs(obs)
    if bool(bad.any()):  # one host read per step (mjlab's own step reads several)
      overflow = overflowed_worlds(self.env, flags)
      bad = nonfinite | overflow
      obs = self._reset_worlds(bad, obs)
    zero = torch.zeros((), device=self.device)
    self._last_obs = obs
    return StepBatch(obs=obs, reward=torch.where(bad, zero, reward.float()), terminated=terminated.bool() | bad,
                     truncated=truncated.bool(), episode_return=torch.where(bad, zero, ret), episode_length=length,
                     episode_success=success.bool() & ~bad,
                     reward_terms={name: torch.where(bad, zero, t) for name, t in terms.items()}, bad_world=bad,
                     overflow_world=overflow, **grasp)

  def _reset_worlds(self, bad: torch.Tensor, obs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Reset the worlds `bad` marks; `obs` with their rows from their new episodes (mjlab observes every world
    again, with new noise: the others keep what this step observed)."""
    ids = bad.nonzero().squeeze(-1)
    fresh = flatten_obs(self.env.reset(env_ids=ids)[0])
    self._return[ids], self._length[ids] = 0.0, 0
    return {name: _rows(bad, fresh[name], x) for name, x in obs.items()}

  def set_adr_level(self, level: int, increments: int) -> None:
    """Forwarded to the env when it has ADR ranges (the grasp tasks); other mjlab tasks have none."""
    if hasattr(self.env, "set_adr_level"):
      self.env.set_adr_level(level, increments)

  def set_curriculum_level(self, level: int, increments: int) -> None:
    """Forwarded to the env; a task without a curriculum (other mjlab tasks) refuses it by name."""
    if not hasattr(self.env, "set_curriculum_level"):
      raise ValueError(f"{type(self.env).__name__}: this task has no curriculum (grasp tasks only; use "
                       "--learner.curriculum.kind none)")
    self.env.set_curriculum_level(level, increments)

  def _reward_terms(self) -> dict[str, torch.Tensor]:
    """{term: [N] float32} this step's weighted reward of each term of mjlab's reward manager, scaled as
    mjlab scales the reward it returns (by dt when `scale_rewards_by_dt`)."""
    manager = self.env.reward_manager
    scale = self.env.step_dt if self.env.cfg.scale_rewards_by_dt else 1.0
    return {name: manager._step_reward[:, i].float() * scale for i, name in enumerate(manager.active_terms)}

  def close(self) -> None:
    self.env.close()
