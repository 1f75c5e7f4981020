"""`GraspEnv`: mjlab's manager-based env plus the per-step extras a learner logs.

After every `step`, `extras` holds, besides mjlab's `log`:
  `reward_terms`: {term: [N] float} this step's weighted reward of each term,
  `success`:      [N] bool, the object within the success threshold of the goal now (judged before an
                  auto-reset, so a world that succeeded on its last step says so),
  `object_index`: [N] int64, which object of the set each world holds,
  `episode`:      {`done`: [N] bool, `return`: [N], `length`: [N] int, `success`: [N] bool,
                  `time_to_success`: [N] float} for the episodes that ended this step (meaningful where
                  `done`): `success` says the episode ended with a held success (the object at the goal
                  for `hold_s`), `time_to_success` when that stay at the goal began [s] (-1: no success).
"""

from __future__ import annotations

import sys

import torch
from mjlab.envs import ManagerBasedRlEnv

from disagg.tasks.grasp import mdp
from disagg.tasks.grasp.carry_assist import CarryAssist
from disagg.tasks.grasp.demo_starts import DemoStarts, write_state
from disagg.tasks.grasp.env_cfg import SUCCESS_TERM, GraspTaskCfg, RewardsCfg, apply_adr, curriculum_goal_scale
from disagg.tasks.grasp.sim_settings import enable_cpu_graph

NO_SUCCESS = -1.0
"""`time_to_success` of an episode that did not end with a held success."""


class GraspEnv(ManagerBasedRlEnv):
  def __init__(self, cfg, device: str, goal: tuple[float, float, float], success_threshold: float,
               num_objects: int, env_offset: int = 0, task: GraspTaskCfg | None = None, cpu_graph: bool = True,
               gravity_start: float = 0.0, demo_starts: str | None = None, demo_start_fraction: float = 0.5,
               rewards: RewardsCfg | None = None, carry_assist: tuple[float, float, float] = (0.0, 0.0, 0.0),
               **kwargs) -> None:
    """`task`: the config the env was built from, when its randomization may be widened by ADR (None:
    built without randomization, e.g. for play; `set_adr_level` then changes nothing). `cpu_graph`: on CPU,
    replay the physics and rendering as captured Warp graphs (`sim_settings.enable_cpu_graph`).
    `gravity_start`: the fraction of g on the object at gravity-curriculum level 0 (`set_curriculum_level`).
    `demo_starts`: a file of recorded start states; with one, `set_curriculum_level` is the demo-start
    curriculum's (`demo_start_fraction` of the resets start from it at level 0, none at the last level) and
    the gravity curriculum's is not. `rewards`: the reward config the env was built with, whose
    `goal_scale_start` (if set) the curriculum's level sharpens to the paper's object-to-goal kernel.
    `carry_assist`: (gain at level 0 [1/s], engage height [m], table top [m]) of the carry assist
    (`carry_assist.py`), whose gain the curriculum's level lowers to none at the last level (gain 0: none)."""
    self._goal = goal
    self._task = task
    self.env_offset = env_offset
    self.adr_progress = 0.0
    """The ADR progress (k / K) whose ranges the env randomizes with."""
    self.gravity_start = gravity_start
    self.object_gravity = 1.0
    """The fraction of g acting on the object now (1: the paper's task; below 1 only under a curriculum)."""
    self._demo_path, self._demo_start_fraction = demo_starts, demo_start_fraction
    self._demo: DemoStarts | None = None  # read when the curriculum first sets a level
    self.demo_fraction = 0.0
    """The share of resets that start from a recorded state now (0: the paper's task)."""
    self._demo_rng = torch.Generator().manual_seed((cfg.seed or 0) + env_offset)  # only drawn while > 0
    self._rewards = rewards
    self._curriculum_level: tuple[int, int] | None = None  # (level, increments) set last
    self._assist_gain, self._assist_height, self._table_top = carry_assist
    self._assist: CarryAssist | None = None  # while a curriculum level below the last has one
    self.goal_scale: float | None = None
    """The object-to-goal sharpness a task curriculum set last (None: never set; the built one, the paper's)."""
    self._success_threshold = success_threshold
    self.num_objects = num_objects
    super().__init__(cfg=cfg, device=device, **kwargs)
    if cpu_graph:
      enable_cpu_graph(self.sim)
    n = self.num_envs
    self.object_index = mdp.object_index(self, num_objects, env_offset)  # [N] int64
    self._episode_return = torch.zeros(n, device=self.device)
    self._final_success = torch.zeros(n, dtype=torch.bool, device=self.device)
    self._final_held = torch.zeros(n, dtype=torch.bool, device=self.device)
    self._final_arrival = torch.zeros(n, device=self.device)
    self._final_length = torch.zeros(n, dtype=torch.long, device=self.device)

  def success(self) -> torch.Tensor:
    """[N] bool: the object within the success threshold of the goal, now."""
    return mdp.success(self, self._goal, self._success_threshold).bool()

  def set_adr_level(self, level: int, increments: int) -> None:
    """Randomize with the ranges at ADR level `level` of `increments` (see `env_cfg.apply_adr`)."""
    if increments < 1 or not 0 <= level <= increments:
      raise ValueError(f"ADR level {level} of {increments} increments: must satisfy 0 <= level <= increments, "
                       f"increments >= 1")
    self.set_adr_progress(level / increments)

  def set_adr_progress(self, alpha: float) -> None:
    """Randomize with `ranges_at(alpha)`, alpha in [0, 1]."""
    if self._task is None:
      return
    apply_adr(self, self._task, alpha)
    changed, self.adr_progress = alpha != self.adr_progress, alpha
    if self._curriculum_level is not None:  # ADR rewrote the kernel: the curriculum's stands until its end
      self._set_goal_scale(*self._curriculum_level)
    if changed:
      print(f"[disagg] envs {self.env_offset}..{self.env_offset + self.num_envs - 1}: ADR {alpha:.3f}, "
            f"{self.live_ranges()}", file=sys.stderr, flush=True)

  def set_curriculum_level(self, level: int, increments: int) -> None:
    """The task curriculum at level `level` of `increments`. Gravity: the object feels gravity_start + (1 -
    gravity_start) level / increments of g from the next step (all of it at the last level). Demo starts
    (an env built with `demo_starts`): demo_start_fraction (1 - level / increments) of the resets from then
    on start from a recorded state (none at the last level). Either kind, with the rewards'
    `goal_scale_start`: the object-to-goal kernel's sharpness rises from it to the paper's at the last level;
    with a carry assist, its gain falls from `carry_assist`'s to none at the last level."""
    if increments < 1 or not 0 <= level <= increments:
      raise ValueError(f"curriculum level {level} of {increments} increments: must satisfy 0 <= level <= "
                       f"increments, increments >= 1")
    self._curriculum_level = (level, increments)
    self._set_goal_scale(level, increments)
    self._set_carry_assist(level, increments)
    if self._demo_path is not None:
      self._set_demo_level(level, increments)
      return
    gravity = 1.0 if level == increments else self.gravity_start + (1.0 - self.gravity_start) * level / increments
    changed, self.object_gravity = gravity != self.object_gravity, gravity
    wrench = self.event_manager.get_term_cfg("wrench")
    wrench.params["gravity"] = gravity  # the steps' lift
    wrench.func.fraction = gravity  # and the resets' (the term's last call may be a step away)
    if changed:
      print(f"[disagg] envs {self.env_offset}..{self.env_offset + self.num_envs - 1}: curriculum level {level}/"
            f"{increments}, gravity on the object {gravity:.3f} g", file=sys.stderr, flush=True)

  def _set_goal_scale(self, level: int, increments: int) -> None:
    """The object-to-goal sharpness at this level (`env_cfg.curriculum_goal_scale`); only with a
    `goal_scale_start`, so that without one the term stays ADR's alone."""
    if self._rewards is None or self._rewards.goal_scale_start is None:
      return
    scale = curriculum_goal_scale(self._rewards, level, increments, self.adr_progress)
    changed, self.goal_scale = scale != self.goal_scale, scale
    self.reward_manager.get_term_cfg("object_to_goal").params["scale"] = scale
    if changed:
      print(f"[disagg] envs {self.env_offset}..{self.env_offset + self.num_envs - 1}: curriculum level {level}/"
            f"{increments}, object-to-goal sharpness {scale:.2f} /m", file=sys.stderr, flush=True)

  def _set_carry_assist(self, level: int, increments: int) -> None:
    """The carry assist's gain at this level: `carry_assist`'s (1 - level / increments), none at the last."""
    if self._assist_gain == 0:
      return
    gain = 0.0 if level == increments else self._assist_gain * (1.0 - level / increments)
    before = 0.0 if self._assist is None else self._assist.gain
    if gain == 0:
      self._assist = None
    elif self._assist is None:
      term = self.action_manager.get_term(mdp.ACTION_TERM)
      palm = getattr(term.cfg, "palm", None)
      if palm is None:
        raise ValueError(f"--env.carry-assist-gain {self._assist_gain}: needs the palm actions (--action palm), "
                         f"not {type(term).__name__}")
      self._assist = CarryAssist(self.num_envs, palm.pos_lo, palm.pos_hi, gain, self.device)
    else:
      self._assist.gain = gain
    if gain != before:
      print(f"[disagg] envs {self.env_offset}..{self.env_offset + self.num_envs - 1}: curriculum level {level}/"
            f"{increments}, carry assist {gain:.3g} /s", file=sys.stderr, flush=True)

  def _set_demo_level(self, level: int, increments: int) -> None:
    if self._demo is None:
      self._demo = DemoStarts.load(self._demo_path, self.num_objects)
      self._demo.rows_for(self.object_index, torch.Generator())  # every world's object has a state, or say so now
    fraction = 0.0 if level == increments else self._demo_start_fraction * (1.0 - level / increments)
    changed, self.demo_fraction = fraction != self.demo_fraction, fraction
    if changed or level == 0:
      print(f"[disagg] envs {self.env_offset}..{self.env_offset + self.num_envs - 1}: curriculum level {level}/"
            f"{increments}, {fraction:.3f} of resets from {len(self._demo)} recorded states", file=sys.stderr,
            flush=True)

  def _start_from_demos(self, env_ids: torch.Tensor | None) -> None:
    """Put `demo_fraction` of the worlds `env_ids` (just reset) into recorded states of their objects."""
    ids = torch.arange(self.num_envs, device=self.device) if env_ids is None else torch.as_tensor(env_ids,
                                                                                               device=self.device)
    chosen = ids[(torch.rand(len(ids), generator=self._demo_rng) < self.demo_fraction).to(self.device)]
    if len(chosen) == 0:
      return
    rows = self._demo.rows_for(self.object_index[chosen], self._demo_rng)
    write_state(self, chosen, {k: v[rows] for k, v in self._demo.states.items()})

  def live_ranges(self) -> str:
    """A few of the ranges the env's terms use now, read from the live term configs."""
    events = self.event_manager
    spawn = events.get_term_cfg("reset_object").params["pose_range"]
    friction = events.get_term_cfg("object_friction").params["ranges"]
    accel = events.get_term_cfg("wrench").params["max_accel"]
    return (f"spawn x {tuple(round(v, 3) for v in spawn['x'])}, friction x{tuple(round(v, 3) for v in friction)}, "
            f"disturbance <= {accel:.2f} m/s^2")

  def _reset_idx(self, env_ids: torch.Tensor | None = None) -> None:
    # Called on the terminal state, before mjlab resets it: keep what the episode ended with.
    if env_ids is not None:
      hold = self.termination_manager.get_term_cfg(SUCCESS_TERM).func
      self._final_success[env_ids] = self.success()[env_ids]
      self._final_held[env_ids] = self.termination_manager.get_term(SUCCESS_TERM)[env_ids]
      self._final_arrival[env_ids] = hold.arrival_s[env_ids]
      self._final_length[env_ids] = self.episode_length_buf[env_ids]
    super()._reset_idx(env_ids)
    if self.demo_fraction > 0:  # after mjlab's reset events; its step and reset run forward next
      self._start_from_demos(env_ids)

  def reset(self, *, env_ids: torch.Tensor | None = None, **kwargs):
    # An explicit reset (all worlds, or some that blew up) starts episodes whose return `step` accumulates
    # from zero; an auto-reset zeroes it in `step`, after reporting the episode that ended.
    out = super().reset(env_ids=env_ids, **kwargs)
    self._episode_return[slice(None) if env_ids is None else env_ids] = 0.0
    return out

  def step(self, action: torch.Tensor):
    assist = self._assist
    if assist is not None:  # the policy's action, its palm walked toward the goal (the env's own dynamics)
      action = assist(action)
    obs, reward, terminated, truncated, extras = super().step(action)
    done = terminated | truncated
    if assist is not None:
      pos = mdp.object_pos(self)
      lifted = pos[:, 2] - self._table_top >= self._assist_height
      assist.advance(self.step_dt, mdp.goal_pos(self, self._goal) - pos, done | ~lifted)
      assist.engage(~done & lifted)
    self._episode_return += reward
    held = done & self._final_held
    extras["reward_terms"] = {name: self.reward_manager._step_reward[:, i] * self.step_dt_scale
                              for i, name in enumerate(self.reward_manager.active_terms)}
    extras["success"] = torch.where(done, self._final_success, self.success())
    extras["object_index"] = self.object_index
    extras["episode"] = {"done": done, "return": self._episode_return.clone(),
                         "length": torch.where(done, self._final_length, self.episode_length_buf),
                         "success": held,
                         "time_to_success": torch.where(held, self._final_arrival,
                                                        torch.full_like(self._final_arrival, NO_SUCCESS))}
    self._episode_return[done] = 0.0
    return obs, reward, terminated, truncated, extras

  @property
  def step_dt_scale(self) -> float:
    """The factor mjlab applies to weighted reward terms (dt when rewards are scaled by dt)."""
    return self.step_dt if self.cfg.scale_rewards_by_dt else 1.0
