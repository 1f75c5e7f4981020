"""Task curricula that end exactly at the paper's task, decided by the learner as ADR is.

`--learner.curriculum.kind gravity` (Isaac Lab Dexsuite's gravity curriculum): the object first feels a
fraction of g (`--env.gravity-start`, default 0), and the curriculum's level k in [0, K] raises it to
g_start + (1 - g_start) k / K. The rule is ADR's (`AdrController`): after each rollout, the level rises by
one when the run's instantaneous success rate is >= `threshold` and at least `min_resets` steps with a reset
have passed since the last change; it never falls. At k = K the object feels all of g and the task is the
paper's, bitwise. While a curriculum has not ended, ADR stays where it is: the ranges widen only on the
paper's task. `none` (the default) is DEXTRAH's training: no level is ever sent.

The level travels to every sim in the action message's header beside the ADR level, is checkpointed, and
is logged as `curriculum/level` (k / K) and `curriculum/gravity` (the fraction of g on the object) or
`curriculum/demo_fraction` (the share of resets from recorded states).

Either kind may also widen the reward's object-to-goal kernel (`--env.rewards.goal-scale-start`): its
sharpness rises from that value to the paper's (15 /m at ADR level 0) at the last level, logged as
`curriculum/goal_scale`; and walk a lifted object's palm over the goal (`--env.carry-assist-gain`, the
carry assist of `tasks/grasp/carry_assist.py`) with a gain that falls to none at the last level, logged as
`curriculum/carry_assist`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from disagg.rl.adr import AdrCfg, AdrController

CURRICULA = ("none", "gravity", "demo")


@dataclass
class CurriculumCfg:
  """The task curriculum and the rule that ends it."""

  kind: Literal["none", "gravity", "demo"] = "none"
  """none: the paper's task from the first step (DEXTRAH); gravity: the object's gravity rises from
  --env.gravity-start to g with the success rate; demo: a share of resets start from --env.demo-starts,
  falling to none with the success rate."""
  increments: int = 10
  """K, the levels from the curriculum's start to the paper's task."""
  threshold: float = 0.2
  """Instantaneous success rate at or above which the level may rise."""
  min_resets: int = 300
  """Steps in which an episode ended (as ADR counts them) needed since the last change before the next."""

  def __post_init__(self) -> None:
    if self.kind not in CURRICULA:
      raise ValueError(f"--learner.curriculum.kind {self.kind}: must be one of {', '.join(CURRICULA)}")
    # the same checks as ADR's, with this config's flag names
    try:
      self.rule()
    except ValueError as err:
      raise ValueError(str(err).replace("--learner.adr.", "--learner.curriculum.")) from None

  def rule(self) -> AdrCfg:
    """The level rule, ADR's, with this curriculum's numbers (disabled under `none`)."""
    return AdrCfg(enabled=self.kind != "none", increments=self.increments, threshold=self.threshold,
                  min_resets=self.min_resets)


class Curriculum:
  """The curriculum's level; `update` applies the rule once (see the module's doc)."""

  def __init__(self, cfg: CurriculumCfg) -> None:
    self.cfg = cfg
    self.controller = AdrController(cfg.rule())

  @property
  def active(self) -> bool:
    return self.cfg.kind != "none"

  @property
  def level(self) -> int:
    return self.controller.level

  @property
  def increments(self) -> int:
    return self.controller.increments

  @property
  def finished(self) -> bool:
    """Whether the task is the paper's now: no curriculum, or one at its last level."""
    return not self.active or self.level == self.increments

  def update(self, success_rate: float | None, resets: float) -> bool:
    """Count `resets` and raise the level if the rule says so; returns whether it rose."""
    return self.controller.update(success_rate, resets)

  def stats(self, gravity_start: float | None, demo_start_fraction: float | None = None,
            goal_scale: tuple[float, float] | None = None, carry_assist_gain: float = 0.0) -> dict[str, float]:
    """The logged scalars: the level as k / K and, with the task's start value known, the fraction of g
    (`gravity`) or the share of resets from recorded states (`demo`); with `goal_scale` (the kernel's
    sharpness at the first level, the paper's at ADR level 0), the sharpness now; with a carry assist (its
    gain at the first level), its gain now."""
    if not self.active:
      return {}
    out = {"curriculum/level": self.controller.progress}
    if carry_assist_gain > 0:
      out["curriculum/carry_assist"] = 0.0 if self.finished else carry_assist_gain * (1.0 - self.controller.progress)
    if goal_scale is not None:
      start, paper = goal_scale
      out["curriculum/goal_scale"] = paper if self.finished else start + (paper - start) * self.controller.progress
    if self.cfg.kind == "gravity" and gravity_start is not None:
      out["curriculum/gravity"] = (1.0 if self.finished
                                   else gravity_start + (1.0 - gravity_start) * self.controller.progress)
    if self.cfg.kind == "demo" and demo_start_fraction is not None:
      out["curriculum/demo_fraction"] = 0.0 if self.finished else demo_start_fraction * (1.0 - self.controller.progress)
    return out

  def state_dict(self) -> dict:
    return {"kind": self.cfg.kind, **self.controller.state_dict()}

  def load_state_dict(self, state: dict) -> None:
    if state["kind"] != self.cfg.kind:
      raise ValueError(f"--learner.curriculum.kind {self.cfg.kind}: the checkpoint ran curriculum "
                       f"'{state['kind']}' (resume with the same kind)")
    try:
      self.controller.load_state_dict(state)
    except ValueError as err:
      raise ValueError(str(err).replace("--learner.adr.", "--learner.curriculum.").replace("ADR", "curriculum")) from None
