"""`disagg plan`: measure (or replay) the figures, then print the plan for the node."""

from __future__ import annotations

import json
from pathlib import Path

from disagg.capacity.measure import COSTLESS_FIELDS, measure_figures, model_key
from disagg.capacity.plan import CpuSims, Figures, Node, Row, plan, render
from disagg.config import BinpackCfg, PlanCfg, TaskSelect, resolve_device
from disagg.rl.models import ModelCfg
from disagg.rl.ppo import DEFAULT_NUM_MINIBATCHES
from disagg.tasks.grasp.binpack import BinCfg, check_binpack, default_scene_task

DEFAULT_TASK = TaskSelect.task
"""What `disagg plan` measures without --task."""


def _groups(cfg: PlanCfg) -> tuple:
  return cfg.learner.actor_groups, cfg.learner.critic_groups


def load_figures(path: Path, cfg: PlanCfg) -> Figures:
  """A saved measurement, refused unless it is of the task, resolution and learner asked for."""
  if not path.is_file():
    raise ValueError(f"--from {path}: no such file")
  try:
    fig = Figures.from_json(json.loads(path.read_text()))
  except (json.JSONDecodeError, TypeError, ValueError) as err:
    raise ValueError(f"--from {path}: not figures this disagg plans from ({err})") from err
  for name, asked in (("task", cfg.task), ("resolution", cfg.resolution), ("scene", cfg.scene),
                      ("objects", cfg.objects)):
    if asked is not None and asked != getattr(fig, name):
      raise ValueError(f"--from {path}: figures of --{name} {getattr(fig, name)}, not {asked}")
  want = json.loads(model_key(cfg.learner.model, cfg.learner.ppo, _groups(cfg)))
  have = json.loads(fig.model)
  # A model field added after the figures were saved counts as its default there.
  defaults = json.loads(model_key(ModelCfg(), cfg.learner.ppo))["model"]
  saved = {k: v for k, v in have.get("model", {}).items() if k not in COSTLESS_FIELDS}
  have["model"] = {k: saved.get(k, v) for k, v in defaults.items()} | saved
  if want != have:
    models = want.get("model", {}), have.get("model", {})
    differ = sorted({k for k in {*models[0], *models[1]} if models[0].get(k) != models[1].get(k)}
                    | {k for k in {*want, *have} if k != "model" and want.get(k) != have.get(k)})
    raise ValueError(f"--from {path}: figures of another learner (differs in {', '.join(differ)}); measure "
                     f"this one or give the same --learner flags")
  return fig


def sim_scene(cfg: PlanCfg, task: str, task_cfg) -> tuple[str, int]:
  """(scene, objects per world) the sims are measured on, after refusing a scene that cannot be built."""
  scene = cfg.scene or "grasp"
  if scene == "grasp":
    if cfg.objects is not None:
      raise ValueError(f"--objects {cfg.objects}: applies to --scene binpack only (the grasp scene holds one)")
    return scene, 1
  if task_cfg is None:
    raise ValueError(f"--scene binpack: a grasp task's scene, not --task {task}")
  objects = cfg.objects if cfg.objects is not None else BinpackCfg.objects
  check_binpack(default_scene_task(task_cfg), BinCfg(), objects)
  return scene, objects


def measure_here(cfg: PlanCfg) -> Figures:

  task = cfg.task or DEFAULT_TASK
  task_cfg = TaskSelect(task=task, resolution=cfg.resolution).resolved_task_cfg()  # checks both
  scene, objects = sim_scene(cfg, task, task_cfg)
  resolution = task_cfg.camera.resolution if task_cfg is not None else None
  return measure_figures(task, resolution, cfg.learner.model, cfg.learner.ppo, resolve_device(cfg.device),
                         tuple(cfg.sim_envs), tuple(cfg.minibatch_envs), cfg.sim_steps, groups=_groups(cfg),
                         sim_repeats=cfg.sim_repeats, scene=scene, objects=objects)


def plan_rows(cfg: PlanCfg) -> tuple[list[Row], Figures, Node, str]:
  """The plan's rows, the figures they rest on, the node and the mini-batch mode in words (and, with
  --save, the figures written)."""
  node = Node(cfg.gpus, cfg.gpu_memory * 1e9, cfg.nodes)
  if cfg.cpu_sim_steps_per_s and not cfg.cpu_sims:
    raise ValueError(f"--cpu-sim-steps-per-s {cfg.cpu_sim_steps_per_s:g}: plans CPU sims only with --cpu-sims N")
  cpu = CpuSims(cfg.cpu_sims, cfg.cpu_sim_steps_per_s) if cfg.cpu_sims else None
  ppo = cfg.learner.ppo
  if ppo.num_minibatches is not None and ppo.minibatch_samples is not None:
    raise ValueError(f"--learner.ppo.num-minibatches {ppo.num_minibatches} with --learner.ppo.minibatch-samples "
                     f"{ppo.minibatch_samples}: give one of them")
  fig = load_figures(cfg.from_file, cfg) if cfg.from_file is not None else measure_here(cfg)
  if cfg.save is not None:
    cfg.save.parent.mkdir(parents=True, exist_ok=True)
    cfg.save.write_text(json.dumps(fig.to_json(), indent=1) + "\n")
  if ppo.minibatch_samples is not None:
    mode = (f"mini-batches of {ppo.minibatch_samples} samples ({ppo.minibatch_samples // max(ppo.horizon, 1)} envs: "
            f"the mini-batch peak is a fixed cost)")
    rows = plan(fig, node, minibatch_samples=ppo.minibatch_samples, costs=cfg.overheads, cpu=cpu)
  else:
    count = ppo.num_minibatches or DEFAULT_NUM_MINIBATCHES
    mode = f"{count} mini-batches per epoch (each 1/{count} of the envs: the mini-batch peak grows with them)"
    rows = plan(fig, node, num_minibatches=count, costs=cfg.overheads, cpu=cpu)
  return rows, fig, node, mode


def run_plan(cfg: PlanCfg) -> str:
  """The plan's table (and, with --save, the figures written)."""
  cpu = CpuSims(cfg.cpu_sims, cfg.cpu_sim_steps_per_s) if cfg.cpu_sims else None
  return render(*plan_rows(cfg), costs=cfg.overheads, cpu=cpu)
