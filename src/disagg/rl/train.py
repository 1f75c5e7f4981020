"""`disagg train`: build the env group, run the learner with a progress bar, TensorBoard and checkpoints."""

from __future__ import annotations

import sys
from pathlib import Path

import torch
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from disagg.config import TrainCfg
from disagg.envs.factory import make_env_group
from disagg.eval.play import resolve_device
from disagg.rl.learner import Learner
from disagg.rl.models import ModelCfg, Policy

LAST = "last.pt"
"""The checkpoint always holding the newest state of a run."""


def _save(learner: Learner, log_dir: Path) -> Path:
  path = log_dir / f"model_{learner.iteration}.pt"
  learner.save(path)
  learner.save(log_dir / LAST)
  return path


def run_train(cfg: TrainCfg) -> Learner:
  task_cfg = cfg.resolved_task_cfg()
  if cfg.iterations < 1:
    raise ValueError(f"--iterations {cfg.iterations}: must be >= 1")
  if cfg.resume is not None and not Path(cfg.resume).is_file():
    raise ValueError(f"--resume {cfg.resume}: no such checkpoint")
  device = resolve_device(cfg.device)
  envs = make_env_group(cfg.task, cfg.num_envs, device, cfg.seed, task_cfg=task_cfg)
  learner = Learner(envs, cfg.learner, device, seed=cfg.seed)
  if cfg.resume is not None:
    learner.load(cfg.resume)
    print(f"[disagg] resumed {cfg.resume} at iteration {learner.iteration}")
  log_dir = Path(cfg.log_dir)
  log_dir.mkdir(parents=True, exist_ok=True)
  writer = SummaryWriter(log_dir=str(log_dir))
  bar = tqdm(total=cfg.iterations, initial=learner.iteration, desc=f"train {cfg.task}", unit="it",
             dynamic_ncols=True)
  try:
    while learner.iteration < cfg.iterations:
      stats = learner.iterate(cfg.iterations)
      for key, value in stats.items():
        writer.add_scalar(key, value, learner.iteration)
      bar.update(1)
      bar.set_postfix({"steps/s": f"{stats['perf/env_steps_per_s']:.0f}",
                       "return": f"{stats.get('episode/return', float('nan')):.2f}",
                       "success": f"{stats.get('episode/success', float('nan')):.2f}"})
      if learner.iteration % cfg.learner.save_interval == 0:
        _save(learner, log_dir)
  except KeyboardInterrupt:
    path = _save(learner, log_dir)
    print(f"\n[disagg] interrupted: saved {path}; continue with --resume {log_dir / LAST}", file=sys.stderr)
    raise
  finally:
    bar.close()
    writer.close()
  path = _save(learner, log_dir)
  print(f"[disagg] {learner.iteration} iterations; checkpoint {path}")
  envs.close()
  return learner


def load_policy(path: Path, envs, device) -> Policy:
  """A checkpoint's policy (with its normalizers) for deterministic play."""
  state = torch.load(path, map_location=device, weights_only=False)
  policy = Policy(envs.spec, ModelCfg(**state["config"]["model"]), tuple(state["groups"]["actor"]),
                  tuple(state["groups"]["critic"])).to(device)
  policy.load_state_dict(state["policy"])
  return policy.eval()
