"""The learner loop: roll out H steps through an env group, update with PPO, log, checkpoint.

The env group (`spec`, `reset()`, `send(actions, phase)`, `receive(phase) -> StepBatch`; see `EnvGroup`)
may be local or remote; nothing here knows. With a pipelined group (phases > 1) each step runs phase by
phase: receive a phase's observations, infer its actions, send them, and go on to the next phase while the
simulators step this one. The learning is the same as with one phase: every env sees the same policy, the
same noise (drawn once per step for all envs) and lands in the same storage slots.
Checkpoints are written atomically and hold everything a bitwise-exact resume needs: weights, optimizer,
normalizers, RNG states, the rollout carry (last observation, LSTM states, episode starts, correlated action
noise), the env's own state when it can give one, iteration, the ADR level and curriculum state.
"""

from __future__ import annotations

import os
import random
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from disagg.envs.spec import EnvGroup, StepBatch
from disagg.rl.adr import AdrCfg, AdrController
from disagg.rl.curriculum import Curriculum, CurriculumCfg
from disagg.rl.models import ModelCfg, Policy
from disagg.rl.ppo import PPO, PPOCfg, action_distribution
from disagg.rl.rollout_stats import RolloutStats
from disagg.rl.storage import RolloutStorage

CHECKPOINT_VERSION = 2


@dataclass
class LearnerCfg:
  """What the learner trains and how."""

  ppo: PPOCfg = field(default_factory=PPOCfg)
  model: ModelCfg = field(default_factory=ModelCfg)
  adr: AdrCfg = field(default_factory=AdrCfg)
  """Automatic domain randomization: the rule that widens the task's ranges (tasks with ranges only)."""
  curriculum: CurriculumCfg = field(default_factory=CurriculumCfg)
  """A task curriculum that ends at the paper's task (`none`: the paper's task throughout; grasp tasks only)."""
  actor_groups: tuple[str, ...] | None = None
  """Observation groups the actor sees (default: proprio + every image group, or mjlab's 'actor')."""
  critic_groups: tuple[str, ...] | None = None
  """Observation groups the critic sees (default: proprio + privileged, or mjlab's 'critic')."""
  save_interval: int = 20
  """Iterations between checkpoints (one is also written at the end and on Ctrl-C)."""
  object_table_interval: int = 10
  """Iterations between per-object success tables in TensorBoard (0: never; tasks with objects only)."""

  def __post_init__(self) -> None:
    if self.object_table_interval < 0:
      raise ValueError(f"--learner.object-table-interval {self.object_table_interval}: must be >= 0")


def default_groups(names: tuple[str, ...], images: tuple[str, ...]) -> tuple[tuple[str, ...], tuple[str, ...]]:
  """Actor and critic groups for our tasks (proprio [+ object] [+ images] / proprio + privileged) or mjlab's
  (actor / critic). 'object' is the state teacher's noisy view of the object, which vision tasks lack."""
  if "proprio" in names:
    critic = ("proprio", "privileged") if "privileged" in names else ("proprio",)
    return ("proprio", *(("object",) if "object" in names else ()), *images), critic
  if "actor" in names:
    return ("actor", *images), ("critic",) if "critic" in names else ("actor",)
  raise ValueError(f"observation groups {names}: set --actor-groups and --critic-groups")


def correlated_noise(last: torch.Tensor, draw: torch.Tensor, rho) -> torch.Tensor:
  """One AR(1) step of action noise: rho * last + sqrt(1 - rho^2) * draw, still N(0, 1) per step when `last`
  and `draw` are (`--learner.ppo.noise-correlation`; rho a float or a tensor broadcast over the last dim)."""
  return rho * last + (1.0 - rho * rho) ** 0.5 * draw


def atomic_save(obj, path: Path) -> None:
  """torch.save to a temporary file in the same folder, fsync, then rename over `path`."""
  path = Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  tmp = path.with_name(f".{path.name}.tmp")
  try:
    with open(tmp, "wb") as f:
      torch.save(obj, f)
      f.flush()
      os.fsync(f.fileno())
    os.replace(tmp, path)
  finally:
    tmp.unlink(missing_ok=True)


def _on(batch: StepBatch, device: torch.device) -> StepBatch:
  """The fields the statistics read, on the learner's device (a no-op for envs already there)."""
  def move(x: torch.Tensor | None) -> torch.Tensor | None:
    return None if x is None else x.to(device)

  return StepBatch(obs={}, reward=batch.reward, terminated=batch.terminated, truncated=batch.truncated,
                   episode_return=move(batch.episode_return), episode_length=move(batch.episode_length),
                   episode_success=move(batch.episode_success),
                   reward_terms={k: v.to(device) for k, v in batch.reward_terms.items()},
                   success=move(batch.success), episode_time_to_success=move(batch.episode_time_to_success),
                   object_index=move(batch.object_index), bad_world=move(batch.bad_world),
                   overflow_world=move(batch.overflow_world))


def _rng_state(generator: torch.Generator) -> dict:
  state = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate(),
           "generator": generator.get_state()}
  if torch.cuda.is_available():
    state["cuda"] = torch.cuda.get_rng_state_all()
  return state


def _set_rng_state(state: dict, generator: torch.Generator) -> None:
  torch.set_rng_state(state["torch"])
  np.random.set_state(state["numpy"])
  random.setstate(state["python"])
  generator.set_state(state["generator"])
  if "cuda" in state and torch.cuda.is_available():
    torch.cuda.set_rng_state_all(state["cuda"])


def memory_bytes(device: torch.device, storage) -> int:
  """Peak device memory on a GPU; on CPU the storage (process memory also holds the simulator; a
  distiller's step schedule has none)."""
  if device.type == "cuda":
    return torch.cuda.max_memory_allocated(device)
  return storage.nbytes() if storage is not None else 0


def perf_stats(runner, horizon: int, start: float, collect: float) -> dict[str, float]:
  """An iteration's perf/ scalars; `start` is its perf_counter start, `collect` its rollout seconds.
  perf/env_steps counts every learner's env steps since the run's first iteration (`disagg plot`'s x axis)."""
  elapsed = time.perf_counter() - start
  return {"perf/env_steps": float(runner.iteration * horizon * runner.total_envs),
          "perf/env_steps_per_s": horizon * runner.envs.spec.num_envs / elapsed, "perf/collect_s": collect,
          "perf/update_s": elapsed - collect,
          "perf/storage_bytes": float(runner.storage.nbytes() if runner.storage is not None else 0),
          "perf/learner_memory_bytes": float(memory_bytes(runner.device, runner.storage))}


def read_checkpoint_file(path: Path, flag: str):
  """torch.load of a checkpoint file onto the CPU, or a ValueError naming `flag` and why not."""
  path = Path(path)
  if not path.is_file():
    raise ValueError(f"{flag} {path}: no such checkpoint")
  try:
    return torch.load(path, map_location="cpu", weights_only=False)
  except Exception as err:  # a file that is not a torch pickle fails in many ways (pickle, zip, EOF, ...)
    raise ValueError(f"{flag} {path}: not a checkpoint ({type(err).__name__}: "
                     f"{str(err).splitlines()[0][:200] if str(err) else 'unreadable'})") from err


def read_resume(path: Path, spec, versions: tuple[int, ...], kind: str | None = None) -> dict:
  """A checkpoint to resume from, read onto the CPU whatever the learner's device (the RNG states must stay
  CPU byte tensors: set_rng_state and Generator.set_state take no others; load_state_dict moves the rest);
  refused unless it is of `kind` (None: a `disagg train` one), of one of `versions` and of this env spec."""
  state = torch.load(path, map_location="cpu", weights_only=False)
  if not isinstance(state, dict) or state.get("kind") != kind:
    made_by = "a `disagg distill` run" if kind else "a `disagg train` run"
    raise ValueError(f"--resume {path}: not a {kind or 'training'} checkpoint ({made_by} writes them)")
  if state.get("version") not in versions:
    raise ValueError(f"--resume {path}: checkpoint version {state.get('version')}, expected {versions[-1]}")
  if state["spec"] != spec.to_dict():
    raise ValueError(f"--resume {path}: the checkpoint's env spec differs from this run's "
                     f"(num_envs, observation groups or actions)")
  return state


def restore_rng(state: dict, generator: torch.Generator, shuffle_generator: torch.Generator) -> int:
  """Every random stream as the checkpoint left it; returns its iteration."""
  _set_rng_state(state["rng"], generator)
  shuffle_generator.set_state(state["shuffle_rng"])
  return state["iteration"]


class Learner:
  """Owns the policy, the storage and PPO; drives an env group."""

  def __init__(self, envs, cfg: LearnerCfg, device, seed: int = 0, collective=None,
               env_offset: int = 0, total_envs: int | None = None, task: str | None = None,
               task_cfg: dict | None = None) -> None:
    """Data-parallel learners pass their `collective` and where their envs sit among all learners' envs
    (`env_offset`, `total_envs`): action noise is drawn for all envs and sliced, so any split of the envs
    over learners samples the same noise. `task`: the task's name, and `task_cfg`: its config (as
    `asdict`), kept in checkpoints (a distillation checks its teacher's; play and eval take their settings)."""
    if not isinstance(envs, EnvGroup):
      raise TypeError(f"{type(envs).__name__} is not an env group: subclass disagg.envs.spec.EnvGroup "
                      f"(spec, reset(), step(); send/receive come with it)")
    self.envs, self.cfg, self.device, self.task, self.task_cfg = envs, cfg, torch.device(device), task, task_cfg
    self.collective = collective
    self.env_offset = env_offset
    self.total_envs = total_envs or envs.spec.num_envs
    spec = envs.spec
    torch.manual_seed(seed)
    images = tuple(s.name for s in spec.obs if s.is_image)
    actor, critic = default_groups(spec.names, images)
    self.policy = Policy(spec, cfg.model, cfg.actor_groups or actor, cfg.critic_groups or critic).to(self.device)
    cfg.ppo.minibatches(spec.num_envs)  # a split that cannot be made is refused before the first rollout
    self.ppo = PPO(self.policy, cfg.ppo, self.device, collective)
    groups = tuple(dict.fromkeys((*self.policy.actor_groups, *self.policy.critic_groups)))
    cores = {"actor": self.policy.actor_core, "critic": self.policy.critic_core}
    # A remote group receives straight into these (slot H holds the step after the rollout).
    obs_buffers = envs.observation_slots(cfg.ppo.horizon + 1, self.device)
    self.storage = RolloutStorage(spec, groups, cfg.ppo.horizon, cfg.ppo.seq_len,
                                  {k: (c.layers, c.hidden) if c.lstm is not None else (0, 0) for k, c in cores.items()},
                                  self.device, blocks=envs.blocks, phases=envs.phases, obs_buffers=obs_buffers,
                                  correlated_noise=self.ppo.noise_rho is not None)
    # Action noise and mini-batch shuffling draw from separate streams, so that how the envs are split
    # over learners (which changes the shuffles) never changes the noise.
    self.generator = torch.Generator(device=self.device).manual_seed(seed)
    self.shuffle_generator = torch.Generator(device=self.device).manual_seed(seed + 1)
    self.stats = RolloutStats(spec.reward_terms, spec.num_objects, self.device)
    self.iteration = 0
    self.norm_schedule = cfg.model.norm_schedule(envs.phases)
    self.adr = AdrController(cfg.adr)
    if cfg.adr.enabled:
      envs.set_adr_level(self.adr.level, self.adr.increments)
    self.curriculum = Curriculum(cfg.curriculum)
    if self.curriculum.active:
      envs.set_curriculum_level(self.curriculum.level, self.curriculum.increments)
    reset_obs = envs.reset()
    if cfg.model.obs_norm_warm_start:  # the first rollout acts on the reset states' statistics
      self.policy.update_normalizers(reset_obs, collective.sum if collective is not None else None)
    self.obs = self._split_phases(reset_obs)  # per phase: {group: [its blocks, block_envs, ...]}
    self.state = self.policy.initial_state(spec.num_envs, self.device)
    self.starts = torch.ones(spec.num_envs, dtype=torch.bool, device=self.device)
    self.noise_rho = self.ppo.noise_rho  # [A] or None: what `PPOCfg.noise_rho` made of the flag
    # Each env's correlated action noise, [N, A] (its last step's; an episode's first step draws afresh)
    self.noise = torch.zeros((spec.num_envs, spec.action_dim), device=self.device)

  def _split_phases(self, obs: dict[str, torch.Tensor]) -> list[dict[str, torch.Tensor]]:
    """Full observations ([N, ...] or [blocks, block_envs, ...]) -> one dict per phase (views)."""
    spec, storage = self.envs.spec, self.storage
    blocked = {g: x if x.dim() == len(spec.group(g).shape) + 2 else x.unflatten(0, (storage.blocks, -1))
               for g, x in obs.items()}
    return [{g: x[p::storage.phases] for g, x in blocked.items()} for p in range(storage.phases)]

  def _noise(self, action_dim: int) -> torch.Tensor:
    """This step's action noise for this learner's envs, [N, A]: drawn for all learners' envs and sliced."""
    n = self.envs.spec.num_envs
    noise = torch.randn((self.total_envs, action_dim), generator=self.generator, device=self.device)
    return noise[self.env_offset:self.env_offset + n]

  def _correlate(self, fresh: torch.Tensor, starts: torch.Tensor,
                 phase: int) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Phase `phase`'s action noise [its envs, A] from this step's independent draw `fresh` ([N, A], all
    phases): as drawn where `noise_correlation` is off or an episode starts, else the AR(1) step from the
    env's last noise (kept for its next step); and that last noise, 0 where an episode starts (None when
    off), which the action's Gaussian is conditioned on."""
    storage = self.storage
    draw = storage.phase(fresh, phase).flatten(0, 1)
    if self.noise_rho is None:
      return draw, None
    last = storage.phase(self.noise, phase).flatten(0, 1)  # a view of the carry, which the put overwrites
    restart = starts.unsqueeze(-1)
    prev = torch.where(restart, 0.0, last)
    noise = torch.where(restart, draw, correlated_noise(last, draw, self.noise_rho))
    storage.put(self.noise, noise, phase)
    return noise, prev

  def _fold_in(self, phases: list[dict[str, torch.Tensor]]) -> None:
    """Every phase's current observations into the normalizers as one batch (so that, pipelined or not,
    each step's statistics are the same up to the summation order)."""
    shapes = {g: self.envs.spec.group(g).shape for g in self.policy.norms}
    batch = {g: torch.cat([obs[g].reshape(-1, *shape) for obs in phases]) for g, shape in shapes.items()}
    self.policy.update_normalizers(batch, self._reduce())

  def _reduce(self):
    return self.collective.sum if self.collective is not None else None

  @torch.no_grad()
  def rollout(self) -> dict[str, float]:
    """H steps through the envs into the storage; returns the rollout's statistics (episodes that ended,
    reward terms, success), summed on the device and read once at the end."""
    cfg, storage, envs = self.cfg.ppo, self.storage, self.envs
    phases, n = storage.phases, envs.spec.num_envs
    self.ppo.begin_rollout()
    std = self.policy.action_log_std().exp()
    waited = 0.0
    pending: list[dict | None] = [None] * phases  # each phase's next LSTM state, applied with its outcome

    def carry(p: int) -> tuple[dict, torch.Tensor]:
      """Phase p's LSTM states and episode starts, envs flat."""
      state = {k: tuple(storage.phase(x, p, 1).flatten(1, 2) for x in hc) for k, hc in self.state.items()}
      return state, storage.phase(self.starts, p).flatten()

    def outcome(t: int, p: int) -> None:
      """Receive phase p's step t: rewards and dones into storage, its observations become current."""
      nonlocal waited
      start = time.perf_counter()
      batch = envs.receive(p)
      waited += time.perf_counter() - start
      value = storage.phase(storage.values[t], p).reshape(-1)
      reward = batch.reward.to(self.device) * cfg.reward_scale
      reward = reward + cfg.gamma * value * (batch.truncated & ~batch.terminated).to(self.device).float()
      done = batch.done.to(self.device)
      storage.add_outcome(t, reward, done, p)
      # observation, state and starts move on together, so a checkpoint taken at any point is consistent
      for k, hc in pending[p].items():
        for full, new in zip(self.state[k], hc):
          storage.put(full, new, p, dim=1)
      pending[p] = None
      self.obs[p] = batch.obs
      storage.put(self.starts, done, p)
      self.stats.add(_on(batch, self.device), done)

    for t in range(cfg.horizon):
      noise = self._noise(envs.spec.action_dim)
      for p in range(phases):
        if t > 0:
          outcome(t - 1, p)
          if self.norm_schedule == "before_act":  # one phase: what it acts on now, as rsl_rl
            self._fold_in(self.obs)
        state, starts = carry(p)
        mean, value_norm, next_state = self.policy.act(self.obs[p], state, starts)
        step_noise, prev_noise = self._correlate(noise, starts, p)
        actions = mean + step_noise * std
        # the Gaussian that drew them, as the update recomputes it (the conditional one with AR(1) noise)
        gaussian = action_distribution(mean, std, self.noise_rho, prev_noise, starts)
        log_prob = gaussian.log_prob(actions).sum(-1)
        value = self.ppo.denormalize(value_norm)
        storage.add(t, self.obs[p], state, starts, actions, mean, log_prob, value, p, prev_noise)
        sent = actions.clamp(-cfg.clip_actions, cfg.clip_actions) if cfg.clip_actions > 0 else actions
        envs.send(sent, p)
        pending[p] = next_state
      if self.norm_schedule == "after_act":
        self._fold_in(self.obs)
    for p in range(phases):
      outcome(cfg.horizon - 1, p)
    if self.norm_schedule == "before_act":  # the step after the rollout: its value bootstraps the returns, and
      self._fold_in(self.obs)  # the next rollout's first step acts on it
    next_value = torch.empty(n, device=self.device)
    for p in range(phases):
      _, value_norm, _ = self.policy.act(self.obs[p], *carry(p))
      storage.put(next_value, value_norm, p)
    storage.compute_returns(self.ppo.denormalize(next_value), cfg.gamma, cfg.lam)
    stats = self.stats.read(self._reduce())
    stats["perf/receive_s"] = waited  # time in envs.receive: stepping (local) or waiting for the sims
    return stats

  def object_table(self) -> tuple[list[int], list[int]]:
    """Per object of the task's set: episodes ended and held successes since the last table, over all
    learners (every learner must call it at the same iteration)."""
    return self.stats.read_objects(self._reduce())

  def iterate(self, total_iterations: int) -> dict[str, float]:
    """One rollout and one PPO update; returns every logged scalar."""
    start = time.perf_counter()
    stats = self.rollout()
    collect = time.perf_counter() - start
    stats |= self._adr_step(stats)
    self.ppo.linear_lr(self.iteration, total_iterations)
    if self.norm_schedule == "rollout":  # the update normalizes with statistics that hold this rollout
      self.policy.update_normalizers(self.storage.obs, self._reduce())
    stats |= self.ppo.update(self.storage, self.shuffle_generator)
    self.iteration += 1
    return stats | perf_stats(self, self.cfg.ppo.horizon, start, collect)

  def _adr_step(self, stats: dict[str, float]) -> dict[str, float]:
    """Apply the curriculum's rule, then ADR's, to this rollout's (all learners') statistics; a new level
    goes to the envs now, so the next rollout runs at it. ADR waits while a curriculum has not ended (the
    rollout that ends it does not count for ADR). Returns the logged curriculum and ADR scalars."""
    success, resets = stats.get("success/instant"), stats.get("episode/reset_steps", 0.0)
    out = {}
    curriculum = self.curriculum
    if curriculum.active:
      was_finished = curriculum.finished
      if curriculum.update(success, resets):
        self.envs.set_curriculum_level(curriculum.level, curriculum.increments)
      task = self.task_cfg or {}
      rewards = task.get("rewards") or {}
      goal_scale = ((rewards["goal_scale_start"], rewards["goal_scale"])
                    if rewards.get("goal_scale_start") is not None else None)
      out |= curriculum.stats(task.get("gravity_start"), task.get("demo_start_fraction"), goal_scale,
                              task.get("carry_assist_gain") or 0.0)
      if not was_finished:
        return out | self._adr_stats()
    if self.cfg.adr.enabled and self.adr.update(success, resets):
      self.envs.set_adr_level(self.adr.level, self.adr.increments)
    return out | self._adr_stats()

  def _adr_stats(self) -> dict[str, float]:
    if not self.cfg.adr.enabled:
      return {}
    return {"adr/level": self.adr.progress, "adr/increments": float(self.adr.level)}

  # Checkpoints.

  def state_dict(self) -> dict:
    env_state = self.envs.state_dict() if hasattr(self.envs, "state_dict") else None
    curriculum = self.envs.curriculum_state() if hasattr(self.envs, "curriculum_state") else {}
    return {"version": CHECKPOINT_VERSION, "iteration": self.iteration, "policy": self.policy.state_dict(),
            "ppo": self.ppo.state_dict(), "rng": _rng_state(self.generator),
            "shuffle_rng": self.shuffle_generator.get_state(),
            "carry": {"obs": [{g: x.clone() for g, x in obs.items()} for obs in self.obs],
                      "state": {k: tuple(x.clone() for x in hc) for k, hc in self.state.items()},
                      "starts": self.starts.clone(), "noise": self.noise.clone()}, "env": env_state,
            "curriculum": curriculum, "task_curriculum": self.curriculum.state_dict(),
            "adr": self.adr.state_dict(), "spec": self.envs.spec.to_dict(),
            "groups": {"actor": self.policy.actor_groups, "critic": self.policy.critic_groups},
            "config": asdict(self.cfg), "task": self.task, "task_cfg": self.task_cfg}

  def save(self, path: Path) -> None:
    atomic_save(self.state_dict(), path)

  def load(self, path: Path) -> None:
    state = read_resume(path, self.envs.spec, versions=(1, CHECKPOINT_VERSION))
    self.policy.load_state_dict(state["policy"])
    self.ppo.load_state_dict(state["ppo"])
    self.iteration = restore_rng(state, self.generator, self.shuffle_generator)
    if self.cfg.model.reset_std_on_resume:
      def stds() -> str:
        return " ".join(f"{v:.3g}" for v in self.policy.action_log_std().exp().tolist())
      saved = stds()
      self.policy.set_log_std(self.cfg.model.initial_log_std(self.envs.spec.action_dim).to(self.device))
      print(f"[disagg] --learner.model.reset-std-on-resume: action std {saved} -> {stds()}")
    # Env state and rollout carry belong to one process's envs: restored for a single learner only.
    if state["env"] is not None and hasattr(self.envs, "load_state_dict") and self.collective is None:
      self.envs.load_state_dict(state["env"])
      carry = state["carry"]
      if isinstance(carry["obs"], dict):  # version 1: one dict of [N, ...]
        self.obs = self._split_phases({g: x.to(self.device) for g, x in carry["obs"].items()})
      else:
        self.obs = [{g: x.to(self.device) for g, x in obs.items()} for obs in carry["obs"]]
      self.state = {k: tuple(x.to(self.device) for x in hc) for k, hc in carry["state"].items()}
      self.starts = carry["starts"].to(self.device)
      if "noise" in carry:  # older checkpoints: no correlated noise to carry
        self.noise = carry["noise"].to(self.device)
    if "adr" in state and self.cfg.adr.enabled:
      self.adr.load_state_dict(state["adr"])
      self.envs.set_adr_level(self.adr.level, self.adr.increments)
    if self.curriculum.active:
      if "task_curriculum" not in state:
        raise ValueError(f"--learner.curriculum.kind {self.cfg.curriculum.kind}: the checkpoint ran without a "
                         "task curriculum (resume with --learner.curriculum.kind none)")
      self.curriculum.load_state_dict(state["task_curriculum"])
      self.envs.set_curriculum_level(self.curriculum.level, self.curriculum.increments)
    elif state.get("task_curriculum", {}).get("kind", "none") != "none":
      saved = state["task_curriculum"]
      print(f"[disagg] the checkpoint ran curriculum '{saved['kind']}' at level {saved['level']}/"
            f"{saved['increments']}; this run trains the paper's task (--learner.curriculum.kind none)")
    if state["curriculum"] and hasattr(self.envs, "load_curriculum_state"):
      self.envs.load_curriculum_state(state["curriculum"])

