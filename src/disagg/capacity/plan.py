"""How many envs each topology holds on a node, from measured per-env and fixed costs (pure arithmetic).

Memory: a GPU that simulates n worlds needs sim_fixed + n sim_per_env; one that learns for n envs needs
learner_fixed + n learner_per_env, where the PPO mini-batch's peak (intercept + slope x envs in the
mini-batch) is a fixed cost when the mini-batch is a fixed sample count (`minibatch_samples`) and a per-env
one when it is a fraction of the envs (`num_minibatches`). Data parallel: every GPU pays both, for its own
envs. A split of S sim GPUs and L learner GPUs (S + L <= G) holds min(S x what a sim GPU holds, L x what a
learner GPU holds): sims' envs are learners' envs, rounded down so every sim gets as many and, with a fixed
sample count, every learner whole mini-batches.

What a GPU holds beyond the measured bytes (`GpuCosts`): each process's CUDA context, NCCL's buffers per
peer it talks to, the caching allocator's reserve above what is allocated, a sim's send buffers, and a
headroom left free on every GPU. Only topologies the runtime forms (`runtime.topology`) can be the best.

Speed (a linear model: a device's env-steps/s does not depend on its env count): a data-parallel GPU runs
its sim, inference and update one after the other; a split overlaps the sims' stepping with the learners'
inference (--pipeline) and runs the update while the sims wait. Nodes multiply both; all-reduces are free.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields

from disagg.runtime.topology import TopologyCfg, backend, layout

PLAN_VERSION = 2
"""Bumped when the figures' fields change (a saved JSON of another version is refused)."""
MIB = 2 ** 20
SCENE_BEFORE = {"scene": "grasp", "objects": 1}
"""The scene of figures saved before it was recorded: only the grasp scene could be measured then."""


def scene_words(scene: str, objects: int) -> str:
  """The sims' scene in words."""
  if scene == "binpack":
    return f"the bin-packing scene: {objects} objects and a bin per world"
  return "the grasp scene: one object per world"


@dataclass
class Figures:
  """What one env costs on each side, measured on one device; bytes and env-steps/s."""

  task: str = ""
  """The task measured."""
  resolution: str = ""
  """Its camera resolution, WxH."""
  scene: str = "grasp"
  """What each sim world held: 'grasp' (the task's scene, one object) or 'binpack' (`disagg binpack`'s bin
  and `objects` objects)."""
  objects: int = 1
  """Objects in each sim world."""
  model: str = ""
  """The learner's network and PPO horizon, as a canonical string (plans only replay onto the same one)."""
  device: str = ""
  """The device measured on, in words."""
  device_kind: str = "cpu"
  """cpu (CPU bytes stand in for GPU bytes) or cuda (bytes a GPU counted)."""
  method: str = ""
  """How memory was measured (a peak)."""
  horizon: int = 16
  """PPO horizon (samples per env per iteration)."""
  sim_fixed_bytes: float = 0.0
  """Simulator memory that does not grow with the worlds (median over the repeats)."""
  sim_bytes_per_env: float = 0.0
  """Simulator memory per world: the median over the repeats of a line through the world counts."""
  sim_bytes_per_env_repeats: list[float] = field(default_factory=list)
  """Each repeat's per-world slope (its spread says how stable the median is)."""
  sim_warp_bytes_per_env: float = 0.0
  """Per world, the bytes of the simulator's Warp arrays (mujoco_warp Model, Data, RenderContext): what a
  GPU's allocator holds for them (median over the repeats)."""
  sim_warp_bytes_per_env_repeats: list[float] = field(default_factory=list)
  """Each repeat's Warp-array slope."""
  sim_world_counts: list[int] = field(default_factory=list)
  """The world counts each repeat measured, each in a fresh process."""
  send_fixed_bytes: float = 0.0
  """A sim's message buffers (step out, actions in) that do not grow with its envs: headers, error text."""
  send_bytes_per_env: float = 0.0
  """A sim's message buffers per env (wire.step_layout and wire.action_layout of the task's EnvSpec)."""
  learner_fixed_bytes: float = 0.0
  """Learner weights and Adam moments."""
  storage_bytes_per_env: float = 0.0
  """The experience buffer per env (horizon steps)."""
  minibatch_fixed_bytes: float = 0.0
  """Intercept of one mini-batch's peak (gradients, pools, the live encoder chunk)."""
  minibatch_bytes_per_env: float = 0.0
  """Slope of one mini-batch's peak per env in the mini-batch."""
  learner_reserve: float | None = None
  """Measured on CUDA: the learner's (max_memory_reserved - max_memory_allocated) / max_memory_allocated
  (None on CPU: GpuCosts.allocator_reserve stands in)."""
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
    data = SCENE_BEFORE | data
    names = set(cls.__dataclass_fields__)
    missing = names - set(data)
    if missing:
      raise ValueError(f"figures lack {', '.join(sorted(missing))}")
    return cls(**{k: data[k] for k in names})

  @property
  def sim_world_bytes(self) -> float:
    """Per world, what the plan counts: the measured memory, and never less than the Warp arrays alone."""
    return max(self.sim_bytes_per_env, self.sim_warp_bytes_per_env)


@dataclass
class GpuCosts:
  """What a GPU holds beyond the measured figures; neither CPU peaks nor `max_memory_allocated` count it."""

  cuda_context_mib: float = 500.0
  """CUDA context of each process (one per GPU in every topology planned): users report 300-800 MiB by CUDA
  version and GPU (discuss.pytorch.org/t/81330, /t/73021); not yet measured here."""
  nccl_channel_mib: float = 12.0
  """NCCL memory per peer per channel: the Simple (NCCL_BUFFSIZE, default 4 MiB), LL (0.5 MiB) and LL128
  (4.69 MiB) buffers of NCCL's src/init.cc that src/transport/p2p.cc allocates per connection, each side
  rounded up to 2 MiB (CUDA_IPC_MIN)."""
  nccl_channels: int = 2
  """Channels NCCL connects to each peer (chosen from the topology; NCCL_DEBUG=INFO prints them; 2 is
  NCCL_NCHANNELS_PER_NET_PEER's default, NVLink nodes may use up to 32)."""
  allocator_reserve: float = 0.1
  """Reserved above allocated, as a fraction of torch's bytes, where the figures did not measure it: the
  caching allocator rounds to 512 B / 2 MiB blocks and cuts 1-10 MiB requests from 20 MiB segments
  (c10/core/AllocatorConfig.h), and fragments; an estimate until measured on a GPU."""
  headroom: float = 0.1
  """Fraction of every GPU left free (cuBLAS / cuDNN workspaces, CUDA graphs, Warp's kernel modules, and
  the estimates above being short)."""

  def __post_init__(self) -> None:
    for f in fields(self):
      if not getattr(self, f.name) >= 0:
        raise ValueError(f"--overheads.{f.name.replace('_', '-')} {getattr(self, f.name)}: must be >= 0")
    if self.headroom >= 1:
      raise ValueError(f"--overheads.headroom {self.headroom}: must be < 1 (a fraction of each GPU)")

  @classmethod
  def none(cls) -> GpuCosts:
    """Nothing beyond the figures (the arithmetic alone)."""
    return cls(cuda_context_mib=0.0, nccl_channel_mib=0.0, nccl_channels=0, allocator_reserve=0.0, headroom=0.0)

  def nccl_bytes(self, peers: int) -> float:
    return peers * self.nccl_channels * self.nccl_channel_mib * MIB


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
  """'DP', 'S+L', or 'Ccpu+L' (C sims on CPU cores)."""
  sims: int
  """Sim GPUs per node (0: data parallel); for a 'Ccpu+L' row, sim processes on the node's CPU cores."""
  learners: int
  """Learner GPUs per node (every GPU for data parallel)."""
  envs: int
  """Max envs over all nodes."""
  limit: str
  """What runs out of memory first."""
  steps_per_s: float
  """Expected env-steps/s over all nodes."""
  flags: str
  """`disagg train` flags that form it ('' when the runtime cannot: see `refused`)."""
  refused: str = ""
  """Why the runtime cannot form it ('' when it can)."""
  best: bool = False
  """The most envs (ties: the fastest) of the topologies the runtime forms."""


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


def _ring_peers(learners: int) -> int:
  """Peers a learner's gradient all-reduce connects to: its ring's neighbours, in and out (none alone)."""
  return min(2, learners - 1)


def gpu_costs(fig: Figures, costs: GpuCosts, role: str, lfixed: float = 0.0, lper: float = 0.0, sims_served: int = 0,
              learners: int = 1) -> tuple[float, float]:
  """(fixed bytes, bytes per env) of one GPU: role 'sim' (a sim rank), 'learner' (serving `sims_served` sims)
  or 'dp' (sim and learner in one process); `learners`: every learner in the run (they all-reduce).
  Torch's bytes carry the allocator's reserve; the sim's do unless a GPU measured them (cudaMemGetInfo sees
  the reserve)."""
  learner_reserve = 1 + (fig.learner_reserve if fig.learner_reserve is not None else costs.allocator_reserve)
  sim_reserve = 1 + (costs.allocator_reserve if fig.device_kind != "cuda" else 0.0)
  context = costs.cuda_context_mib * MIB
  if role == "sim":
    return (context + fig.sim_fixed_bytes * sim_reserve + fig.send_fixed_bytes + costs.nccl_bytes(1),
            fig.sim_world_bytes * sim_reserve + fig.send_bytes_per_env)
  peers = _ring_peers(learners) + sims_served
  fixed, per_env = context + lfixed * learner_reserve + costs.nccl_bytes(peers), lper * learner_reserve
  if role == "learner":
    return fixed, per_env
  if role != "dp":
    raise ValueError(f"role {role}: must be sim, learner or dp")
  return fixed + fig.sim_fixed_bytes * sim_reserve, per_env + fig.sim_world_bytes * sim_reserve


def formed(node: Node, sims: int, learners: int) -> tuple[str, str]:
  """(the `disagg train` flags without --num-envs, '') for a topology the runtime forms on every node, or
  ('', why not). Asks runtime.topology, whose placement and backend checks a launch runs."""
  if sims % learners:
    return "", f"{sims} sim GPUs cannot be shared evenly by {learners} learners (each serves sims of its own)"
  cfg = TopologyCfg(sims=sims // learners, learners=learners * node.nodes)
  per_node = sims + learners if sims else learners
  try:
    backend(cfg, layout(cfg, num_gpus=node.gpus, device="cuda", ranks_per_node=per_node), per_node)
  except ValueError as err:
    return "", str(err)
  return (f"--sims {sims // learners} " if sims else "") + f"--learners {learners * node.nodes}", ""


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
        minibatch_samples: int | None = None, costs: GpuCosts | None = None) -> Row:
  """One topology per node: `sims` sim GPUs and `learners` learner GPUs, or (sims 0) `learners` data-parallel
  GPUs, each simulating and learning. `costs`: what a GPU holds beyond the figures (default GpuCosts())."""
  if sims < 0 or learners < 1 or sims + learners > node.gpus:
    raise ValueError(f"{sims} sims + {learners} learners: cannot be formed on a node of {node.gpus} GPUs "
                     f"(need sims >= 0, learners >= 1, sims + learners <= {node.gpus})")
  for name in ("sim_bytes_per_env", "storage_bytes_per_env"):
    if not getattr(fig, name) > 0:
      raise ValueError(f"figures' {name} {getattr(fig, name)}: must be > 0")
  costs = costs if costs is not None else GpuCosts()
  lfixed, lper, fewest = learner_costs(fig, num_minibatches, minibatch_samples)
  m, nodes = node.memory_bytes * (1 - costs.headroom), node.nodes
  flags, refused = formed(node, sims, learners)
  # A fixed sample count needs each learner's envs in whole mini-batches; any count splits into fractions.
  step = fewest if minibatch_samples is not None else 1
  if sims == 0:
    per_gpu = _fits(m, *gpu_costs(fig, costs, "dp", lfixed, lper, learners=learners * nodes), fewest)
    per_gpu -= per_gpu % step  # whole mini-batches
    rate = learners * _harmonic(fig.sim_steps_per_s, fig.infer_steps_per_s, fig.update_steps_per_s)
    limit = "every GPU (sim + learner)" if per_gpu else "every GPU: its fixed costs alone exceed it"
    return Row("DP", 0, learners, per_gpu * learners * nodes, limit, rate * nodes * bool(per_gpu),
               flags and f"{flags} --num-envs {per_gpu}", refused)
  served = sims // learners if not refused else math.ceil(sims / learners)
  on_sims = sims * _fits(m, *gpu_costs(fig, costs, "sim"))
  on_learners = learners * _fits(m, *gpu_costs(fig, costs, "learner", lfixed, lper, served, learners * nodes), fewest)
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
  return Row(f"{sims}+{learners}", sims, learners, envs * nodes, limit, rate * nodes,
             flags and f"{flags} --num-envs {envs // sims}", refused)


@dataclass(frozen=True)
class CpuSims:
  """Sim processes on a node's CPU cores, stepping classic MuJoCo (`--env.backend mujoco`)."""

  count: int
  """Sim processes per node."""
  steps_per_s: float
  """Env-steps/s of one of them (measured: `benchmarks/env_throughput.py --backends mujoco`)."""

  def __post_init__(self) -> None:
    if self.count < 1:
      raise ValueError(f"--cpu-sims {self.count}: must be >= 1")
    if not self.steps_per_s > 0:
      raise ValueError(f"--cpu-sim-steps-per-s {self.steps_per_s:g}: must be > 0 with --cpu-sims (measure it with "
                       "benchmarks/env_throughput.py --backends mujoco)")


CPU_BACKEND_TASKS = ("Disagg-Grasp-KukaAllegro-State",)
"""The tasks classic MuJoCo runs (no cameras)."""


def cpu_row(fig: Figures, node: Node, cpu: CpuSims, learners: int, num_minibatches: int | None = None,
            minibatch_samples: int | None = None, costs: GpuCosts | None = None) -> Row:
  """`cpu.count` sims on each node's CPU cores and `learners` learner GPUs: the sims take no GPU memory
  (their worlds live in host memory), so what the learner GPUs hold bounds the envs, and the sims' summed
  rate or the learners' inference bounds the rollout."""
  if not 1 <= learners <= node.gpus:
    raise ValueError(f"{learners} learners: must lie in [1, {node.gpus}] (the node's GPUs)")
  costs = costs if costs is not None else GpuCosts()
  lfixed, lper, fewest = learner_costs(fig, num_minibatches, minibatch_samples)
  m, nodes, sims = node.memory_bytes * (1 - costs.headroom), node.nodes, cpu.count
  refused = ""
  if fig.task not in CPU_BACKEND_TASKS:
    refused = f"classic MuJoCo (--env.backend mujoco) runs {', '.join(CPU_BACKEND_TASKS)}, not {fig.task}"
  elif sims % learners:
    refused = f"{sims} CPU sims cannot be shared evenly by {learners} learners (each serves sims of its own)"
  step = fewest if minibatch_samples is not None else 1
  served = math.ceil(sims / learners)
  on_learners = learners * _fits(m, *gpu_costs(fig, costs, "learner", lfixed, lper, served, learners * nodes), fewest)
  envs = on_learners - on_learners % math.lcm(sims, learners * step)
  rate = 0.0
  if envs and fig.infer_steps_per_s > 0 and fig.update_steps_per_s > 0:
    rollout = max(1.0 / (sims * cpu.steps_per_s), 1.0 / (learners * fig.infer_steps_per_s))
    rate = 1.0 / (rollout + 1.0 / (learners * fig.update_steps_per_s))
  limit = "learner GPUs" if envs else "learner GPUs: their fixed costs alone exceed them"
  flags = ""
  if not refused:
    sim_devices, learner_devices = ("cpu",) * sims * nodes, tuple(f"cuda:{i}" for i in range(learners)) * nodes
    cfg = TopologyCfg(sims=sims // learners, learners=learners * nodes, sim_devices=sim_devices,
                      learner_devices=learner_devices)
    try:  # what a launch checks: placement and the communication backend
      backend(cfg, layout(cfg, num_gpus=node.gpus, device="cuda", ranks_per_node=sims + learners), sims + learners)
    except ValueError as err:
      refused = str(err)
    else:
      flags = (f"--sims {sims // learners} --learners {learners * nodes} --sim-devices {' '.join(sim_devices)} "
               f"--learner-devices {' '.join(learner_devices)} --env.backend mujoco --num-envs {envs // sims}")
  return Row(f"{sims}cpu+{learners}", sims, learners, envs * nodes, limit, rate * nodes, flags, refused)


def plan(fig: Figures, node: Node, num_minibatches: int | None = None,
         minibatch_samples: int | None = None, costs: GpuCosts | None = None, cpu: CpuSims | None = None) -> list[Row]:
  """Data parallel on every GPU, then every split S + L <= G, then (with `cpu`) the CPU sims beside every
  learner count, with the best the runtime forms marked."""
  rows = [row(fig, node, 0, node.gpus, num_minibatches, minibatch_samples, costs)]
  rows += [row(fig, node, s, l, num_minibatches, minibatch_samples, costs)
           for s in range(1, node.gpus) for l in range(1, node.gpus - s + 1)]
  if cpu is not None:
    rows += [cpu_row(fig, node, cpu, l, num_minibatches, minibatch_samples, costs) for l in range(1, node.gpus + 1)]
  runnable = [r for r in rows if not r.refused]
  if runnable:
    best = max(runnable, key=lambda r: (r.envs, r.steps_per_s))
    best.best = best.envs > 0
  return rows


def _spread(values: list[float]) -> str:
  return f" (repeats {min(values) / MIB:.3f}-{max(values) / MIB:.3f})" if len(values) > 1 else ""


def render(rows: list[Row], fig: Figures, node: Node, mode: str, costs: GpuCosts | None = None,
           cpu: CpuSims | None = None) -> str:
  """The plan as a markdown table with what it rests on: where the figures were measured and every term."""
  costs = costs if costs is not None else GpuCosts()
  gib = 2 ** 30
  where = ("CPU bytes stand in for GPU bytes" if fig.device_kind != "cuda" else "bytes a GPU counted")
  counts = f" over {', '.join(map(str, fig.sim_world_counts))} worlds" if fig.sim_world_counts else ""
  reserve = (f"{fig.learner_reserve:.0%} measured" if fig.learner_reserve is not None else
             f"{costs.allocator_reserve:.0%} of torch's bytes (an estimate)")
  lines = [f"plan for {node.nodes} x {node.gpus} GPUs of {node.memory_bytes / 1e9:g} GB: {fig.task} at "
           f"{fig.resolution} in {scene_words(fig.scene, fig.objects)}, {mode}",
           f"figures measured on {fig.device} ({fig.method}): {where}",
           f"sim: {fig.sim_fixed_bytes / gib:.3f} GiB fixed + {fig.sim_bytes_per_env / MIB:.3f} MiB per world"
           f"{_spread(fig.sim_bytes_per_env_repeats)}{counts}; its Warp arrays {fig.sim_warp_bytes_per_env / MIB:.3f} "
           f"MiB per world{_spread(fig.sim_warp_bytes_per_env_repeats)}; send buffers "
           f"{fig.send_bytes_per_env / MIB:.3f} MiB per env",
           f"learner: {fig.learner_fixed_bytes / gib:.3f} GiB weights and Adam, storage "
           f"{fig.storage_bytes_per_env / MIB:.3f} MiB per env, mini-batch peak "
           f"{fig.minibatch_fixed_bytes / gib:.3f} GiB + {fig.minibatch_bytes_per_env / MIB:.3f} MiB per "
           f"mini-batch env; env-steps/s: sim {fig.sim_steps_per_s:.1f}, inference {fig.infer_steps_per_s:.1f}, "
           f"update {fig.update_steps_per_s:.1f}",
           f"per GPU beyond the figures: CUDA context {costs.cuda_context_mib:g} MiB per process, NCCL "
           f"{costs.nccl_channel_mib:g} MiB x {costs.nccl_channels} channels per peer, allocator reserve {reserve}, "
           f"headroom {costs.headroom:.0%} of each GPU",
           *([f"CPU sims ('Ccpu+L' rows): {cpu.count} per node on its CPU cores, classic MuJoCo (--env.backend "
              f"mujoco), {cpu.steps_per_s:,.1f} env-steps/s each, their worlds in host memory (no GPU bytes)"]
             if cpu is not None else []),
           "",
           "| topology | sims | learners | max envs | limited by | env-steps/s | disagg train flags | best |",
           "|---|---|---|---|---|---|---|---|"]
  for r in rows:
    lines.append(f"| {r.name} | {r.sims} | {r.learners} | {r.envs:,} | {r.limit} | {r.steps_per_s:,.1f} | "
                 f"{r.flags or 'not formed: ' + r.refused} | {'*' if r.best else ''} |")
  return "\n".join(lines)
