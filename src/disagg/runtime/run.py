"""One rank of a distributed run: read rank and world size (torchrun or `disagg train`), take a role and a
device, run it.

Devices: the node's GPU comes from the rank's place on its node (LOCAL_RANK under torchrun), and every
CUDA rank makes its GPU the current one.

Faults are ours to handle, not NCCL's watchdog's: every wait has a timeout (a learner's --step-timeout and
--start-timeout, a sim's --idle-timeout), a fault aborts the communicators from the main thread and
raises, and the learner checkpoints and exits with its own code; a sim notices a dead learner by its
heartbeat (`lifeline`). Hence `NCCL_ENV` (see there).

Each learner-sim pair talks on a group of its own (`pair_groups`), so that no sim's messages queue behind
another's.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Mapping
from datetime import timedelta

import torch
import torch.distributed as dist

from disagg.runtime.topology import Placement, TopologyCfg, backend, layout

NCCL_ENV = {"TORCH_NCCL_ASYNC_ERROR_HANDLING": "0"}
"""Set before an NCCL process group is made, unless the user set them. 0 (NoHandling): ProcessGroupNCCL's
watchdog neither aborts a communicator nor ends the process on a failed or timed-out operation. Torch's
default, 3 (SkipCleanUp), and 1 (TearDown) make the watchdog rethrow such an operation's error on its own
thread, which ends the process: a learner whose wait for a sim timed out would die while it checkpoints.
A timed-out `wait(timeout)` still raises in the waiting thread at 0 (it aborts its communicator and
throws itself), and `collective.abort_nccl` (torch's `_abort_process_group`, whose docstring asks for 0)
aborts the rest."""


def node_ranks(env: Mapping[str, str]) -> tuple[int, int, int]:
  """RANK, WORLD_SIZE and the ranks per node (LOCAL_WORLD_SIZE; default: one node), checked against
  LOCAL_RANK: ranks must be numbered node by node, every node running as many (torchrun does)."""
  rank, world = int(env["RANK"]), int(env["WORLD_SIZE"])
  per_node = int(env.get("LOCAL_WORLD_SIZE", world))
  local = int(env.get("LOCAL_RANK", rank % per_node))
  if per_node < 1 or rank % per_node != local:
    raise ValueError(f"LOCAL_RANK {local} of RANK {rank} with LOCAL_WORLD_SIZE {per_node}: ranks must be numbered "
                     f"node by node with the same number per node (torchrun --nproc-per-node)")
  return rank, world, per_node


def plan(cfg, env: Mapping[str, str], num_gpus: int) -> tuple[Placement, str]:
  """This rank's placement and the run's backend, from `cfg` (a TrainCfg), the environment and the GPUs
  this node has; a layout that cannot run is refused (ValueError) before any rank starts."""
  rank, world, per_node = node_ranks(env)
  ranks = layout(cfg.topology, num_gpus, cfg.device, per_node)
  if world != len(ranks):
    raise ValueError(f"world size {world}: --sims {cfg.topology.sims} --learners {cfg.topology.learners} needs "
                     f"{len(ranks)} ranks")
  return ranks[rank], backend(cfg.topology, ranks, per_node)


def pair_groups(topo: TopologyCfg, rank: int) -> dict[int, object]:
  """One process group per learner-sim pair, made by every rank in one order (NCCL splits each from the
  default group's communicator, which takes every rank); this rank's, by the peer's rank: a learner's by
  sim rank, a sim's by its learner's. Under NCCL with a bound device the point-to-point operations of one
  communicator run one after another, so on the default group one slow sim would delay every other's
  messages; on a group of their own a pair's messages wait only for each other."""
  timeout = timedelta(seconds=topo.idle_timeout)  # a sim waits this long for its learner's next actions
  mine = {}
  size = topo.sims + 1  # a learner and its sims
  for learner in range(0, topo.world_size, size):
    for sim in range(learner + 1, learner + size):
      pair = dist.new_group([learner, sim], timeout=timeout)
      if rank in (learner, sim):
        mine[sim if rank == learner else learner] = pair
  return mine


def _command(cfg):
  """(check, run, observation groups the sims must send) of `cfg`'s command: train or distill."""
  from disagg.config import DistillCfg

  if isinstance(cfg, DistillCfg):
    from disagg.rl.distill_run import check_distill_cfg, required_groups, run_distill

    return check_distill_cfg, run_distill, required_groups(cfg)
  from disagg.rl.train import check_train_cfg, run_train

  return check_train_cfg, run_train, ()


def run_rank(cfg) -> int:
  """Run this process's part of `cfg` (a TrainCfg or a DistillCfg); returns its exit code."""
  from disagg.envs.factory import make_env_group
  from disagg.runtime.collective import Collective
  from disagg.runtime.lifeline import Heartbeat, LearnerWatch, lifeline_group
  from disagg.runtime.remote import RemoteEnvs
  from disagg.runtime.sim_worker import run_sim

  topo = cfg.topology
  here, kind = plan(cfg, os.environ, torch.cuda.device_count())
  rank, world = here.rank, topo.world_size
  check, learn, required = _command(cfg)
  task_cfg = check(cfg)
  if here.device.startswith("cuda"):
    torch.cuda.set_device(here.device)
  comm_device = here.device if kind == "nccl" else "cpu"
  if kind == "nccl":
    for name, value in NCCL_ENV.items():
      os.environ.setdefault(name, value)
  dist.init_process_group(kind, rank=rank, world_size=world, timeout=timedelta(seconds=topo.idle_timeout),
                          device_id=torch.device(here.device) if kind == "nccl" else None)
  learner_group, pairs, lifeline, heartbeat, watch = None, {}, None, None, None
  if topo.sims > 0:  # every rank must take part in creating each group, in one order
    if topo.learners > 1:
      learner_group = dist.new_group(list(here.learner_ranks))
    pairs = pair_groups(topo, rank)
    lifeline = lifeline_group(world, topo.idle_timeout)
  n = cfg.num_envs
  try:
    if here.role == "sim":
      # watched from now on: building the envs takes long
      watch = LearnerWatch(lifeline, here.learner_rank, topo.step_timeout, rank)
      global_sim = here.learner_index * topo.sims + here.sim_index
      part = n // topo.pipeline  # one env group per pipeline phase, consecutive envs
      groups = [make_env_group(cfg.task, part, here.device, cfg.seed, task_cfg=task_cfg,
                               env_offset=global_sim * n + p * part, spread_episodes=cfg.spread_episodes)
                for p in range(topo.pipeline)]
      run_sim(groups, here.learner_rank, comm_device, pairs[here.learner_rank], topo.idle_timeout)
      return 0
    per_learner = n * topo.sims if topo.sims > 0 else n
    if here.role == "learner":
      heartbeat = Heartbeat(lifeline, here.sim_ranks, topo.step_timeout)
      envs = RemoteEnvs(here.sim_ranks, here.device, comm_device, topo.step_timeout, phases=topo.pipeline,
                        start_timeout=topo.start_timeout, required=required, groups=pairs, heartbeat=heartbeat)
    else:
      envs = make_env_group(cfg.task, n, here.device, cfg.seed, task_cfg=task_cfg, env_offset=here.learner_index * n,
                            spread_episodes=cfg.spread_episodes)
    collective = None
    if topo.learners > 1:
      collective = Collective(learner_group, comm_device, here.learner_ranks, topo.step_timeout, topo.start_timeout)
    learn(cfg, envs=envs, device=here.device, collective=collective,
              env_offset=here.learner_index * per_learner, total_envs=topo.learners * per_learner,
              is_main=here.learner_index == 0, rank=rank)
    return 0
  except KeyboardInterrupt as err:  # Ctrl-C, or SIGTERM as faults.Interrupted
    return getattr(err, "exit_code", 130)
  except Exception as err:
    print(f"[disagg] rank {rank} ({here.role}): {type(err).__name__}: {err}", file=sys.stderr)
    return 3
  finally:
    if watch is not None:
      watch.stop()
    if heartbeat is not None:
      heartbeat.close()  # a no-op after RemoteEnvs.close; else (it failed to start) the sims see the silence
    try:
      dist.destroy_process_group()
    except Exception:
      pass
