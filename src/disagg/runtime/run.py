"""One rank of a distributed run: read rank and world size (torchrun or `disagg train`), take a role, run it."""

from __future__ import annotations

import os
import sys
from datetime import timedelta

import torch
import torch.distributed as dist

from disagg.runtime.topology import all_devices, backend, placement


def run_rank(cfg) -> int:
  """Run this process's part of `cfg` (a TrainCfg); returns its exit code."""
  from disagg.envs.factory import make_env_group
  from disagg.rl.train import check_train_cfg, run_train
  from disagg.runtime.collective import Collective
  from disagg.runtime.remote import RemoteEnvs
  from disagg.runtime.sim_worker import run_sim

  rank, world = int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"])
  topo = cfg.topology
  num_gpus = torch.cuda.device_count()
  here = placement(rank, world, topo, num_gpus)
  task_cfg = check_train_cfg(cfg)
  kind = backend(all_devices(topo, num_gpus))
  comm_device = here.device if kind == "nccl" else "cpu"
  dist.init_process_group(kind, rank=rank, world_size=world, timeout=timedelta(seconds=topo.idle_timeout))
  learner_group = None
  if topo.sims > 0 and topo.learners > 1:
    learner_group = dist.new_group(list(here.learner_ranks))  # every rank must take part in creating it
  n = cfg.num_envs
  try:
    if here.role == "sim":
      global_sim = here.learner_index * topo.sims + here.sim_index
      part = n // topo.pipeline  # one env group per pipeline phase, consecutive envs
      groups = [make_env_group(cfg.task, part, here.device, cfg.seed, task_cfg=task_cfg,
                               env_offset=global_sim * n + p * part) for p in range(topo.pipeline)]
      run_sim(groups, here.learner_rank, comm_device)
      return 0
    per_learner = n * topo.sims if topo.sims > 0 else n
    if here.role == "learner":
      envs = RemoteEnvs(here.sim_ranks, here.device, comm_device, topo.step_timeout, phases=topo.pipeline)
    else:
      envs = make_env_group(cfg.task, n, here.device, cfg.seed, task_cfg=task_cfg, env_offset=here.learner_index * n)
    collective = Collective(learner_group, comm_device) if topo.learners > 1 else None
    run_train(cfg, envs=envs, device=here.device, collective=collective,
              env_offset=here.learner_index * per_learner, total_envs=topo.learners * per_learner,
              is_main=here.learner_index == 0)
    return 0
  except KeyboardInterrupt:
    return 130
  except Exception as err:
    print(f"[disagg] rank {rank} ({here.role}): {type(err).__name__}: {err}", file=sys.stderr)
    return 3
  finally:
    try:
      dist.destroy_process_group()
    except Exception:
      pass
