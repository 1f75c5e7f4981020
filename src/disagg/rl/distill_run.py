"""`disagg distill`: build the env group, run the distiller with a progress bar, TensorBoard and checkpoints."""

from __future__ import annotations

import sys
import time
from collections import deque
from pathlib import Path

from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from disagg.config import DistillCfg
from disagg.envs.factory import check_teacher_task, make_env_group
from disagg.envs.spec import EnvGroupError
from disagg.eval.play import resolve_device
from disagg.rl.distill import Distiller
from disagg.rl.faults import PeerFault, StopSignals
from disagg.rl.teacher import load_teacher, read_checkpoint
from disagg.rl.train import LAST, SUMMARY, TrainingFault, _close, write_json

def check_distill_cfg(cfg: DistillCfg):
  """Validate everything that can be checked before any env exists or anything is written; returns the
  grasp-task config (None for other tasks)."""
  if cfg.iterations < 1:
    raise ValueError(f"--iterations {cfg.iterations}: must be >= 1")
  if cfg.resume is not None and not Path(cfg.resume).is_file():
    raise ValueError(f"--resume {cfg.resume}: no such checkpoint")
  if cfg.topology.pipeline != 1:
    raise ValueError(f"--pipeline {cfg.topology.pipeline}: distillation steps its envs in one part (--pipeline 1)")
  state = read_checkpoint(cfg.teacher_path())
  check_teacher_task(cfg.task, state.get("task"), cfg.teacher)
  task_cfg = cfg.resolved_task_cfg()
  size = cfg.distill.student.image_size
  if size is not None and task_cfg is not None and size != task_cfg.camera.resolution:
    raise ValueError(f"--distill.student.image-size {size}: the cameras render {task_cfg.camera.resolution} "
                     f"(--resolution)")
  return task_cfg


SUMMARY_KEYS = ("distill/action_loss", "distill/aux_loss", "distill/object_pos_error_cm", "success/student",
                "success/teacher", "distill/return_student", "distill/return_teacher")
"""Scalars whose means over the last iterations that logged them go into summary.json (as success_student, ...)."""
RECENT = 20
"""Iterations those means are over (at most)."""


def required_groups(cfg: DistillCfg) -> tuple[str, ...]:
  """The observation groups every simulator must send: the teacher's, the student's and its aux target."""
  teacher = read_checkpoint(cfg.teacher_path())["groups"]["actor"]
  student = cfg.distill.student.actor_groups or ()
  return tuple(dict.fromkeys((*teacher, *student, cfg.distill.student.aux_group)))


def _save(distiller: Distiller, log_dir: Path) -> Path:
  path = log_dir / f"model_{distiller.iteration}.pt"
  distiller.save(path)
  distiller.save(log_dir / LAST)
  return path


def run_distill(cfg: DistillCfg, envs=None, device: str | None = None, collective=None, env_offset: int = 0,
                total_envs: int | None = None, is_main: bool = True, rank: int = 0) -> Distiller:
  """Distill on `envs` (default: a local env group for the task); only the main learner logs and saves,
  except that on a fault or a stop signal every learner saves (`rank` names the others' files)."""
  task_cfg = check_distill_cfg(cfg)
  started = time.perf_counter()
  device = device or resolve_device(cfg.device)
  teacher = load_teacher(cfg.teacher_path(), device)
  if envs is None:
    envs = make_env_group(cfg.task, cfg.num_envs, device, cfg.seed, task_cfg=task_cfg)
  try:
    distiller = Distiller(envs, cfg.resolved_distill_cfg(), teacher, device, cfg.task, seed=cfg.seed,
                          collective=collective, env_offset=env_offset, total_envs=total_envs)
    if cfg.resume is not None:
      distiller.load(cfg.resume)
      print(f"[disagg] resumed {cfg.resume} at iteration {distiller.iteration}")
  except Exception:
    _close(envs)
    raise
  log_dir = Path(cfg.log_dir)
  writer = None
  if is_main:
    log_dir.mkdir(parents=True, exist_ok=True)
    writer = SummaryWriter(log_dir=str(log_dir))
  bar = tqdm(total=cfg.iterations, initial=distiller.iteration, desc=f"distill {cfg.task}", unit="it",
             dynamic_ncols=True, disable=not is_main)
  signals = StopSignals().install()

  def stop_save() -> Path:
    if is_main:
      return _save(distiller, log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    path = log_dir / f"last_rank{rank}.pt"
    distiller.save(path)
    return path

  recent = {k: deque(maxlen=RECENT) for k in SUMMARY_KEYS}
  try:
    while distiller.iteration < cfg.iterations:
      try:
        stats = distiller.iterate()
      except (EnvGroupError, PeerFault) as err:
        with signals.held(raise_after=False):
          path = stop_save()
        raise TrainingFault(f"{err}; saved {path} (resume with --resume {log_dir / LAST})") from err
      for key, values in recent.items():
        if key in stats:
          values.append(stats[key])
      if writer is not None:
        for key, value in stats.items():
          writer.add_scalar(key, value, distiller.iteration)
      bar.update(1)
      bar.set_postfix({"steps/s": f"{stats['perf/env_steps_per_s']:.0f}",
                       "action": f"{stats['distill/action_loss']:.4f}",
                       "pos_cm": f"{stats['distill/object_pos_error_cm']:.1f}",
                       "teacher_p": f"{stats['distill/teacher_prob']:.2f}"})
      if is_main and distiller.iteration % distiller.cfg.save_interval == 0:
        with signals.held():
          _save(distiller, log_dir)
    if is_main:
      with signals.held():
        path = _save(distiller, log_dir)
      print(f"[disagg] {distiller.iteration} iterations; student checkpoint {path}")
      summary = {"iterations": distiller.iteration, "wall_s": time.perf_counter() - started,
                 "env_steps": distiller.iteration * distiller.cfg.horizon * distiller.total_envs,
                 **{key.replace("/", "_").removeprefix("distill_"): sum(v) / len(v) if v else None
                    for key, v in recent.items()}}
      write_json(summary, log_dir / SUMMARY)
      print(f"[disagg] wrote {log_dir / SUMMARY}")
  except KeyboardInterrupt:
    with signals.held(raise_after=False):
      path = stop_save()
    print(f"\n[disagg] interrupted: saved {path}; continue with --resume {log_dir / LAST}", file=sys.stderr)
    raise
  finally:
    bar.close()
    if writer is not None:
      writer.close()
    _close(envs)
    signals.restore()
  return distiller
