"""Who does what: ranks -> roles and devices, from rank, world size and config.

L learner ranks each serve S simulator ranks. Ranks are grouped per learner: learner l is rank l*(S+1), its
sims the S ranks after it. S = 0 is the colocated data-parallel baseline (every rank simulates and trains;
gradients all-reduced across the L learners). S > 0 with L > 1 is the multi-node form (each node S sims +
1 learner; learners all-reduce).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

Role = Literal["learner", "sim", "colocated"]


@dataclass
class TopologyCfg:
  """How many of each rank, and on which devices."""

  sims: int = 0
  """Simulator ranks per learner; 0 trains colocated (data parallel when --learners > 1)."""
  learners: int = 1
  """Learner ranks; each serves --sims simulator ranks."""
  sim_devices: tuple[str, ...] | None = None
  """Device of each sim rank, learner-major (default: the last GPU of each group learns, the others simulate)."""
  learner_devices: tuple[str, ...] | None = None
  """Device of each learner rank (default: auto)."""
  step_timeout: float = 60.0
  """Seconds a learner waits for a simulator's step before it checkpoints and exits."""
  idle_timeout: float = 1800.0
  """Seconds a simulator waits for its learner's next actions (the PPO update runs in between)."""
  pipeline: int = 1
  """Parts each sim steps its envs in, in turn, so the learner infers on one while the sims step the
  other (2 overlaps them; 1 is off). Needs --sims > 0 and --num-envs divisible by it."""
  master_port: int = 0
  """TCP port of the rendezvous when `disagg train` launches the ranks itself (0: any free port)."""

  def __post_init__(self) -> None:
    if self.sims < 0:
      raise ValueError(f"--sims {self.sims}: must be >= 0")
    if self.learners < 1:
      raise ValueError(f"--learners {self.learners}: must be >= 1")
    if self.pipeline < 1:
      raise ValueError(f"--pipeline {self.pipeline}: must be >= 1 (1: off, 2: overlap two halves)")
    if self.pipeline > 1 and self.sims == 0:
      raise ValueError(f"--pipeline {self.pipeline}: needs simulator ranks (--sims > 0); colocated training "
                       f"steps and infers in one process")
    if self.step_timeout <= 0:
      raise ValueError(f"--step-timeout {self.step_timeout}: must be > 0")
    if self.idle_timeout <= 0:
      raise ValueError(f"--idle-timeout {self.idle_timeout}: must be > 0")

  @property
  def world_size(self) -> int:
    return self.learners * (self.sims + 1) if self.sims > 0 else self.learners


@dataclass(frozen=True)
class Placement:
  """One rank's part in the run."""

  rank: int
  role: Role
  learner_rank: int
  """The learner this rank belongs to (itself for a learner or a colocated rank)."""
  learner_index: int
  """0..L-1: which learner."""
  sim_ranks: tuple[int, ...]
  """The sims of this rank's learner."""
  sim_index: int
  """0..S-1 for a sim: its slot among its learner's sims (-1 otherwise)."""
  device: str
  learner_ranks: tuple[int, ...]
  """Every learner (or colocated) rank, for the gradient all-reduce."""


def _auto_devices(cfg: TopologyCfg, num_gpus: int) -> tuple[list[str], list[str]]:
  """Default devices: per learner group, the last GPU learns and the others simulate (cpu without GPUs)."""
  if num_gpus == 0:
    return ["cpu"] * (cfg.learners * cfg.sims), ["cpu"] * cfg.learners
  per_node = cfg.sims + 1 if cfg.sims > 0 else 1
  sims, learners = [], []
  for l in range(cfg.learners):
    base = (l * per_node) % num_gpus if num_gpus >= per_node else 0
    learners.append(f"cuda:{(base + per_node - 1) % num_gpus}")
    sims += [f"cuda:{(base + s) % num_gpus}" for s in range(cfg.sims)]
  return sims, learners


def placement(rank: int, world_size: int, cfg: TopologyCfg, num_gpus: int = 0) -> Placement:
  """This rank's role and device; errors name the mismatch."""
  if world_size != cfg.world_size:
    raise ValueError(f"world size {world_size}: --sims {cfg.sims} --learners {cfg.learners} needs {cfg.world_size} ranks")
  if not 0 <= rank < world_size:
    raise ValueError(f"rank {rank}: must lie in [0, {world_size})")
  sims, learners = _auto_devices(cfg, num_gpus)
  if cfg.sim_devices is not None:
    if len(cfg.sim_devices) != cfg.learners * cfg.sims:
      raise ValueError(f"--sim-devices {cfg.sim_devices}: give {cfg.learners * cfg.sims} devices, one per sim rank")
    sims = list(cfg.sim_devices)
  if cfg.learner_devices is not None:
    if len(cfg.learner_devices) != cfg.learners:
      raise ValueError(f"--learner-devices {cfg.learner_devices}: give {cfg.learners} devices, one per learner")
    learners = list(cfg.learner_devices)
  if cfg.sims == 0:
    return Placement(rank, "colocated", rank, rank, (), -1, learners[rank], tuple(range(world_size)))
  group = cfg.sims + 1
  l, slot = divmod(rank, group)
  learner_rank = l * group
  learner_ranks = tuple(i * group for i in range(cfg.learners))
  sim_ranks = tuple(range(learner_rank + 1, learner_rank + group))
  if slot == 0:
    return Placement(rank, "learner", rank, l, sim_ranks, -1, learners[l], learner_ranks)
  return Placement(rank, "sim", learner_rank, l, sim_ranks, slot - 1, sims[l * cfg.sims + slot - 1], learner_ranks)


def all_devices(cfg: TopologyCfg, num_gpus: int) -> list[str]:
  return [placement(r, cfg.world_size, cfg, num_gpus).device for r in range(cfg.world_size)]


def backend(devices: list[str]) -> str:
  """NCCL when every device is CUDA, gloo otherwise."""
  return "nccl" if devices and all(d.startswith("cuda") for d in devices) else "gloo"


def describe(cfg: TopologyCfg, num_envs_per_sim: int, num_gpus: int = 0) -> str:
  """A table of every rank, its role, device and envs, for the launch printout."""
  rows = []
  for r in range(cfg.world_size):
    p = placement(r, cfg.world_size, cfg, num_gpus)
    envs = num_envs_per_sim if p.role != "learner" else num_envs_per_sim * len(p.sim_ranks)
    what = "envs" if p.role != "learner" else "envs served"
    if p.role == "sim" and cfg.pipeline > 1:
      what += f" ({cfg.pipeline} x {num_envs_per_sim // cfg.pipeline}, pipelined)"
    rows.append(f"  rank {r:>3}  {p.role:<9}  learner {p.learner_rank:>3}  {p.device:<8}  {envs} {what}")
  return "\n".join(rows)
