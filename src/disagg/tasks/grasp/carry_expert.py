"""The carry expert: a grasp policy's own actions until its object is lifted, then a palm command that carries the
object to the goal and holds it there with the grip that lifted it.

The DAgger expert of the carry correction (`benchmarks/carry_correction.py`). Per world and step, from the policy's
action mean m [N, A] (palm actions: x y z roll pitch yaw in the palm box, then the synergies):

- object not lifted (less than `lift_m` above where it rested): m, clipped to the box (what the env applies);
- lifted: palm x, y = the tracked palm x, y + `gain` x the object's horizontal offset from the goal (an integral:
  the tracked pose moves by at most its rate limit per step, so the command walks until the object is over the
  goal, whatever the IK's offset under load); palm z = the palm's actual height + the object's height offset from
  the goal (proportional: during the lift the tracked height runs well ahead of the palm, and an integral on it
  overshoots); in the box's action units, clipped. Orientation and synergies stay those of the step the object was
  first lifted (the grip that lifted it): the policy's own mean at poses it never reached is no grip at all.

A world whose object falls back below `lift_m` (or whose episode ends) gets its policy's own actions again, and
latches afresh when it next lifts. The expert reads privileged state (the object's and the tracked palm's
positions); the policy it teaches reads only its own observations.
"""

from __future__ import annotations

import torch

from disagg.tasks.grasp.carry_assist import PALM_POSITION_DIMS


def carry_label(mean: torch.Tensor, lifted: torch.Tensor, grip: torch.Tensor, tracked: torch.Tensor,
                palm: torch.Tensor, to_goal: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor,
                gain: float) -> torch.Tensor:
  """The expert's actions [N, A] (see the module's doc): `mean` [N, A] the policy's, `lifted` [N] bool, `grip`
  [N, A - 3] the latched orientation and synergies, `tracked` and `palm` [N, 3] the tracked and actual palm
  positions, `to_goal` [N, 3] goal - object (all m, env frame), `lo`, `hi` [3] the palm box."""
  half = (hi - lo) / 2
  target = torch.cat([tracked[:, :2] + gain * to_goal[:, :2], palm[:, 2:] + to_goal[:, 2:]], dim=1)  # [N, 3] m
  carry = torch.cat([((target - lo) / half - 1.0).clamp(-1.0, 1.0), grip], dim=1)
  return torch.where(lifted.unsqueeze(1), carry, mean.clamp(-1.0, 1.0))


class CarryExpert:
  """`carry_label` over an env's episodes: each world's resting height (its object's lowest in the first
  `settle_steps` steps of an episode, as `grasp_stages` measures it), its lift, and its latched grip."""

  def __init__(self, env, goal: tuple[float, float, float], gain: float, lift_m: float, settle_steps: int) -> None:
    from disagg.tasks.grasp import mdp

    self.env, self.goal, self.gain, self.lift_m, self.settle_steps = env, goal, gain, lift_m, settle_steps
    self.term = env.action_manager.get_term(mdp.ACTION_TERM)
    palm_cfg = self.term.cfg.palm
    self.lo = torch.tensor(palm_cfg.pos_lo, device=env.device)
    self.hi = torch.tensor(palm_cfg.pos_hi, device=env.device)
    n, dims = env.num_envs, self.term.action_dim
    self.rest = torch.full((n,), float("inf"), device=env.device)  # [N] m
    self.steps = torch.zeros(n, dtype=torch.long, device=env.device)  # [N] steps into the episode
    self.lifted = torch.zeros(n, dtype=torch.bool, device=env.device)  # [N]
    self.grip = torch.zeros(n, dims - PALM_POSITION_DIMS, device=env.device)  # [N, A - 3]

  def __call__(self, mean: torch.Tensor) -> torch.Tensor:
    """The expert's actions [N, A] for the worlds as they are now, given the policy's means [N, A]."""
    from disagg.tasks.grasp import mdp

    obj = mdp.object_pos(self.env)
    z = obj[:, 2]
    settling = self.steps < self.settle_steps
    self.rest = torch.where(settling, torch.minimum(self.rest, z), self.rest)
    lifted = ~settling & (z - self.rest >= self.lift_m)
    first = lifted & ~self.lifted
    self.grip = torch.where(first.unsqueeze(1), mean[:, PALM_POSITION_DIMS:].clamp(-1.0, 1.0), self.grip)
    self.lifted = lifted
    origins = self.env.scene.env_origins
    tracked = self.term.tracked_pose[0] - origins  # a just-reset world's is stale, but it is not lifted
    palm = self.term.frame_position - origins
    to_goal = mdp.goal_pos(self.env, self.goal) - obj
    return carry_label(mean, lifted, self.grip, tracked, palm, to_goal, self.lo, self.hi, self.gain)

  def reset(self) -> None:
    """Every world starts a new episode (after the env's reset of them all)."""
    self.observe(torch.ones_like(self.lifted))

  def observe(self, done: torch.Tensor) -> None:
    """After a step: worlds `done` [N] bool start a new episode (a new resting height, nothing latched)."""
    self.steps = torch.where(done, torch.zeros_like(self.steps), self.steps + 1)
    self.rest = torch.where(done, torch.full_like(self.rest, float("inf")), self.rest)
    self.lifted &= ~done
