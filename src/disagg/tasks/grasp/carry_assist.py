"""The carry assist: a shift added to the palm's x and y actions that walks a lifted object over the goal.

Once a world's object is lifted, the shift integrates the object's horizontal offset from the goal
(d shift / dt = gain (goal - object) / the palm box's half-extent, in action units) and is added to the
policy's palm x and y actions, clipped to the box; the height, orientation and fingers stay the policy's.
When the object falls back below where the assist engages (or the episode ends) it lets go, so that a
dropped object is grasped again with the policy's own palm. A
probe in `benchmarks/grasp_stages.py --carry-assist` (does a policy's own grasp hold the object on the way?),
and, with a gain that falls to 0, the carry-assist curriculum (`--env.carry-assist-gain`): the policy's own
grasp carried to the goal at first, its own palm alone at the paper's task.
"""

from __future__ import annotations

import torch

PALM_POSITION_DIMS = 3
"""The palm actions' first dims: the palm position x, y, z (the shift touches x and y)."""
MAX_SHIFT = 2.0
"""Largest shift in action units: the palm box's whole width, from either edge to the other."""


class CarryAssist:
  """The shift of `n` worlds' palm x, y actions (see the module's doc); `gain` [1/s] may change at any time."""

  def __init__(self, n: int, pos_lo, pos_hi, gain: float, device) -> None:
    self.half = (torch.as_tensor(pos_hi, device=device) - torch.as_tensor(pos_lo, device=device)) / 2  # [3] m/unit
    self.gain = gain
    self.offset = torch.zeros(n, PALM_POSITION_DIMS, device=device)  # [N, 3] action units (z stays 0)
    self.engaged = torch.zeros(n, dtype=torch.bool, device=device)  # [N]

  def engage(self, worlds: torch.Tensor) -> None:
    """Worlds `worlds` [N] bool start carrying (from the next `advance`)."""
    self.engaged |= worlds

  def __call__(self, action: torch.Tensor) -> torch.Tensor:
    """The action [N, A] with its palm's x and y (dims 0, 1) shifted by the engaged worlds' offsets (clipped
    into the box first); the other worlds' actions exactly as given (what the policy observes as its last
    action stays its own)."""
    shifted = (action[:, :PALM_POSITION_DIMS].clamp(-1.0, 1.0) + self.offset).clamp(-1.0, 1.0)
    out = action.clone()
    out[:, :PALM_POSITION_DIMS] = torch.where(self.engaged.unsqueeze(1), shifted, action[:, :PALM_POSITION_DIMS])
    return out

  def advance(self, dt: float, to_goal: torch.Tensor, release: torch.Tensor) -> None:
    """One step of `dt` s with the objects `to_goal` [N, 3] (goal - object, m) from the goal; worlds in
    `release` [N] (the episode ended, or the object fell back below where the assist engages) let go, so a
    dropped object is grasped again with the policy's own palm."""
    step = self.gain * dt * to_goal / self.half
    step[:, 2] = 0.0  # the lift is the policy's
    kept = (self.offset + step).clamp(-MAX_SHIFT, MAX_SHIFT)
    self.offset = torch.where((self.engaged & ~release).unsqueeze(1), kept, torch.zeros_like(self.offset))
    self.engaged &= ~release
