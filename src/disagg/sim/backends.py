"""Simulation backends by name, and the shape an env needs of one.

mjlab builds its physics as `mjlab.sim.Simulation` inside `ManagerBasedRlEnv.__init__`. A backend here is any
class with that constructor and the members `SimulationBackend` lists (what mjlab's managers, entities and
this project's task terms call); `building_with(name)` has mjlab's env build that class instead. mjlab plans
a backend protocol and registry of its own (mjlab issue 1180, PR 1187): the day it lands, `BACKENDS` becomes
its registry and `building_with` its config field, and nothing else here changes.
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import Iterator, Protocol

import torch

BACKENDS = ("warp", "mujoco")
"""The backends by name; `backend_class(name)` builds each."""


class SimulationBackend(Protocol):
  """What an mjlab env reads and calls on its `sim`."""

  num_envs: int
  device: str

  @property
  def mj_model(self): ...  # the host MjModel the scene was compiled to
  @property
  def model(self): ...  # per-world model fields as [N, ...] tensors
  @property
  def data(self): ...  # per-world data fields as [N, ...] tensors
  @property
  def expanded_fields(self) -> set[str]: ...
  @property
  def default_model_fields(self) -> dict[str, torch.Tensor]: ...

  def expand_model_fields(self, fields: tuple[str, ...]) -> None: ...
  def get_default_field(self, field: str) -> torch.Tensor: ...
  def recompute_constants(self, level) -> None: ...
  def forward(self) -> None: ...
  def step(self) -> None: ...
  def reset(self, env_ids: torch.Tensor | None = None) -> None: ...
  def sense(self) -> None: ...


def backend_class(name: str) -> type:
  """The simulation class of backend `name`."""
  if name == "warp":
    from mjlab.sim import Simulation
    return Simulation
  if name == "mujoco":
    from disagg.sim.mujoco_batch import MujocoBatchSimulation
    return MujocoBatchSimulation
  raise ValueError(f"--env.backend {name!r}: must be one of {', '.join(BACKENDS)}")


@contextmanager
def building_with(name: str, **options) -> Iterator[None]:
  """Within the block, mjlab's envs build backend `name`'s simulation (with `options` as keywords)."""
  import mjlab.envs.manager_based_rl_env as rl_env

  if name == "warp":
    yield
    return
  cls = backend_class(name)
  original = rl_env.Simulation
  rl_env.Simulation = lambda *args, **kwargs: cls(*args, **kwargs, **options)
  try:
    yield
  finally:
    rl_env.Simulation = original
