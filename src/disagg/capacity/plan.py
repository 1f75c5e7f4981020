"""How many envs each topology holds on a node, from measured per-env and fixed costs (pure arithmetic).

Memory: a GPU that simulates n worlds needs sim_fixed + n sim_per_env; one that learns for n envs needs
learner_fixed + n learner_per_env, where the PPO mini-batch's peak (intercept + slope x envs in the
mini-batch) is a fixed cost when the mini-batch is a fixed sample count (`minibatch_samples`) and a per-env
one when it is a fraction of the envs (`num_minibatches`). Data parallel: every GPU pays both, for its own
envs. A split of S sim GPUs and L learner GPUs (S + L <= G) holds min(S x what a sim GPU holds, L x what a
learner GPU holds): sims' envs are learners' envs, rounded down so every sim gets as many and, with a fixed
sample count, every learner whole mini-batches.

Speed (a linear model: a device's env-steps/s does not depend on its env count): a data-parallel GPU runs
its sim, inference and update one after the other; a split overlaps the sims' stepping with the learners'
inference (--pipeline) and runs the update while the sims wait. Nodes multiply both; all-reduces are free.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

PLAN_VERSION = 1
"""Bumped when the figures' fields change (a saved JSON of another version is refused)."""


@dataclass
class Figures:
  """What one env costs on each side, measured on one device; bytes and env-steps/s."""

  task: str = ""
  """The task measured."""
  resolution: str = ""
  """Its camera resolution, WxH."""
  model: str = ""
  """The learner's network and PPO horizon, as a canonical string (plans only replay onto the same one)."""
  device: str = ""
  """The device measured on, in words."""
  method: str = ""
  """How memory was measured (a peak)."""
  horizon: int = 16
  """PPO horizon (samples per env per iteration)."""
  sim_fixed_bytes: float = 0.0
  """Simulator memory that does not grow with the worlds."""
  sim_bytes_per_env: float = 0.0
  """Simulator memory per world."""
  learner_fixed_bytes: float = 0.0
  """Learner weights and Adam moments."""
  storage_bytes_per_env: float = 0.0
  """The experience buffer per env (horizon steps)."""
  minibatch_fixed_bytes: float = 0.0
  """Intercept of one mini-batch's peak (gradients, pools, the live encoder chunk)."""
  minibatch_bytes_per_env: float = 0.0
  """Slope of one mini-batch's peak per env in the mini-batch."""
  sim_steps_per_s: float = 0.0
  """Env-steps/s of one simulating device."""
  infer_steps_per_s: float = 0.0
  """Env-steps/s of the learner's inference (policy.act)."""
  update_steps_per_s: float = 0.0
  """Rollout env-steps/s the learner's PPO update (all epochs) gets through."""

  def to_json(self) -> dict:
    return {"version": PLAN_VERSION} | asdict(self)

  @classmethod
  def from_json(cls, data: dict) -> Figures:
    version = data.get("version")
    if version != PLAN_VERSION:
      raise ValueError(f"figures of version {version}: this disagg reads version {PLAN_VERSION}; measure again")
    fields = set(cls.__dataclass_fields__)
    missing = fields - set(data)
    if missing:
      raise ValueError(f"figures lack {', '.join(sorted(missing))}")
    return cls(**{k: data[k] for k in fields})


@dataclass
class Node:
  """G GPUs of M bytes each, N such nodes."""

  gpus: int = 4
  """GPUs per node."""
  memory_bytes: float = 48e9
  """Memory of each GPU, bytes."""
  nodes: int = 1
  """Identical nodes (each the same topology; learners all-reduce)."""

  def __post_init__(self) -> None:
    if self.gpus < 1:
      raise ValueError(f"--gpus {self.gpus}: must be >= 1")
    if not self.memory_bytes > 0:
      raise ValueError(f"--gpu-memory {self.memory_bytes / 1e9:g} GB: must be > 0")
    if self.nodes < 1:
      raise ValueError(f"--nodes {self.nodes}: must be >= 1")


@dataclass
class Row:
  """One topology's capacity on the whole cluster."""

  name: str
  """'DP' or 'S+L'."""
  sims: int
  """Sim GPUs per node (0: data parallel)."""
  learners: int
  """Learner GPUs per node (every GPU for data parallel)."""
  envs: int
  """Max envs over all nodes."""
  limit: str
  """What runs out of memory first."""
  steps_per_s: float
  """Expected env-steps/s over all nodes."""
  flags: str
  """`disagg train` flags that form it today ('' when the runtime cannot: a sim serving several learners)."""
  best: bool = False
  """The most envs (ties: the fastest)."""


def learner_costs(fig: Figures, num_minibatches: int | None, minibatch_samples: int | None) -> tuple[float, float, int]:
  """(fixed bytes, bytes per env, fewest envs it can split) of a learner under either mini-batch mode."""
  if (num_minibatches is None) == (minibatch_samples is None):
    raise ValueError(f"num_minibatches {num_minibatches}, minibatch_samples {minibatch_samples}: give exactly one")
  fixed = fig.learner_fixed_bytes + fig.minibatch_fixed_bytes
  if minibatch_samples is not None:
    if minibatch_samples < 1 or minibatch_samples % fig.horizon:
      raise ValueError(f"--learner.ppo.minibatch-samples {minibatch_samples}: must be a positive multiple of the "
                       f"horizon {fig.horizon}")
    envs = minibatch_samples // fig.horizon
    return fixed + fig.minibatch_bytes_per_env * envs, fig.storage_bytes_per_env, envs
  if num_minibatches < 1:
    raise ValueError(f"--learner.ppo.num-minibatches {num_minibatches}: must be >= 1")
  return fixed, fig.storage_bytes_per_env + fig.minibatch_bytes_per_env / num_minibatches, num_minibatches


def _fits(memory: float, fixed: float, per_env: float, fewest: int = 1) -> int:
  """Envs one GPU holds (0 when fewer than `fewest`)."""
  if memory <= fixed:
    return 0
  n = math.floor((memory - fixed) / per_env) if per_env > 0 else math.inf
  return n if n >= fewest else 0


def _harmonic(*rates: float) -> float:
  """Rate of doing each of the jobs in turn."""
  return 1.0 / sum(1.0 / r for r in rates) if all(r > 0 for r in rates) else 0.0


def row(fig: Figures, node: Node, sims: int, learners: int, num_minibatches: int | None = None,
        minibatch_samples: int | None = None) -> Row:
  """One topology per node: `sims` sim GPUs and `learners` learner GPUs, or (sims 0) `learners` data-parallel
  GPUs, each simulating and learning."""
  if sims < 0 or learners < 1 or sims + learners > node.gpus:
    raise ValueError(f"{sims} sims + {learners} learners: cannot be formed on a node of {node.gpus} GPUs "
                     f"(need sims >= 0, learners >= 1, sims + learners <= {node.gpus})")
  for name in ("sim_bytes_per_env", "storage_bytes_per_env"):
    if not getattr(fig, name) > 0:
      raise ValueError(f"figures' {name} {getattr(fig, name)}: must be > 0")
  lfixed, lper, fewest = learner_costs(fig, num_minibatches, minibatch_samples)
  m, nodes = node.memory_bytes, node.nodes
  # A fixed sample count needs each learner's envs in whole mini-batches; any count splits into fractions.
  step = fewest if minibatch_samples is not None else 1
  if sims == 0:
    per_gpu = _fits(m, fig.sim_fixed_bytes + lfixed, fig.sim_bytes_per_env + lper, fewest)
    per_gpu -= per_gpu % step  # whole mini-batches
    rate = learners * _harmonic(fig.sim_steps_per_s, fig.infer_steps_per_s, fig.update_steps_per_s)
    limit = "every GPU (sim + learner)" if per_gpu else "every GPU: its fixed costs alone exceed it"
    return Row("DP", 0, learners, per_gpu * learners * nodes, limit, rate * nodes * bool(per_gpu),
               f"--learners {learners * nodes} --num-envs {per_gpu}")
  on_sims = sims * _fits(m, fig.sim_fixed_bytes, fig.sim_bytes_per_env)
  on_learners = learners * _fits(m, lfixed, lper, fewest)
  envs = min(on_sims, on_learners)
  envs -= envs % math.lcm(sims, learners * step)  # the same envs on every sim, whole mini-batches per learner
  limit = ("sim GPUs" if on_sims < on_learners else "learner GPUs" if on_learners < on_sims
           else "sim and learner GPUs")
  rate = 0.0
  if envs == 0:
    limit += ": their fixed costs alone exceed them"
  elif fig.sim_steps_per_s > 0 and fig.infer_steps_per_s > 0 and fig.update_steps_per_s > 0:
    rollout = max(1.0 / (sims * fig.sim_steps_per_s), 1.0 / (learners * fig.infer_steps_per_s))
    rate = 1.0 / (rollout + 1.0 / (learners * fig.update_steps_per_s))
  flags = f"--sims {sims // learners} --learners {learners * nodes} --num-envs {envs // sims}" \
    if sims % learners == 0 else ""
  return Row(f"{sims}+{learners}", sims, learners, envs * nodes, limit, rate * nodes, flags)


def plan(fig: Figures, node: Node, num_minibatches: int | None = None,
         minibatch_samples: int | None = None) -> list[Row]:
  """Data parallel on every GPU, then every split S + L <= G, with the best marked."""
  rows = [row(fig, node, 0, node.gpus, num_minibatches, minibatch_samples)]
  rows += [row(fig, node, s, l, num_minibatches, minibatch_samples)
           for s in range(1, node.gpus) for l in range(1, node.gpus - s + 1)]
  best = max(rows, key=lambda r: (r.envs, r.steps_per_s))
  if best.envs > 0:
    best.best = True
  return rows


def render(rows: list[Row], fig: Figures, node: Node, mode: str) -> str:
  """The plan as a markdown table with what it rests on."""
  gib = 2 ** 30
  lines = [f"plan for {node.nodes} x {node.gpus} GPUs of {node.memory_bytes / 1e9:g} GB: {fig.task} at "
           f"{fig.resolution}, {mode}; figures from {fig.device} ({fig.method})",
           f"sim: {fig.sim_fixed_bytes / gib:.3f} GiB fixed + {fig.sim_bytes_per_env / 2 ** 20:.3f} MiB per world; "
           f"learner: {fig.learner_fixed_bytes / gib:.3f} GiB weights and Adam, storage "
           f"{fig.storage_bytes_per_env / 2 ** 20:.3f} MiB per env, mini-batch peak "
           f"{fig.minibatch_fixed_bytes / gib:.3f} GiB + {fig.minibatch_bytes_per_env / 2 ** 20:.3f} MiB per "
           f"mini-batch env; env-steps/s: sim {fig.sim_steps_per_s:.1f}, inference {fig.infer_steps_per_s:.1f}, "
           f"update {fig.update_steps_per_s:.1f}",
           "",
           "| topology | sims | learners | max envs | limited by | env-steps/s | disagg train flags | best |",
           "|---|---|---|---|---|---|---|---|"]
  for r in rows:
    lines.append(f"| {r.name} | {r.sims} | {r.learners} | {r.envs:,} | {r.limit} | {r.steps_per_s:,.1f} | "
                 f"{r.flags or 'not formed today (a sim would serve several learners)'} | "
                 f"{'*' if r.best else ''} |")
  return "\n".join(lines)
