"""What a checkpoint knows about the task it was trained on, for `play`, `eval`, `distill --teacher` and
`binpack`: where the command line leaves the task, resolution, action space or a task knob (`--env.*`) at its
default, the checkpoint's is taken and said; a task, resolution or action space given that contradicts the
checkpoint is refused by name. A flag given at its default value counts as left out.

Checkpoints written since `task_cfg` was saved carry the whole task config; older ones give what their
EnvSpec shows (image size, action size, object count)."""

from __future__ import annotations

import dataclasses
import typing
from pathlib import Path

from disagg.tasks import GRASP_TASKS
from disagg.tasks.grasp import GraspTaskCfg
from disagg.tasks.grasp.actions import SYNERGY_NAMES
from disagg.tasks.grasp.robot import ARM_JOINTS, HAND_JOINTS

ACTION_DIMS = {6 + len(SYNERGY_NAMES): "palm", len(ARM_JOINTS) + len(HAND_JOINTS): "joint"}
"""Action size -> action space, for checkpoints that predate `task_cfg`."""
IMAGE_GROUPS = ("depth", "stereo_rgb")
"""Observation groups whose last two dimensions are the camera's (height, width)."""
LAYOUT = {"camera.resolution": "--resolution", "action": "--action"}
"""Task knobs that decide what the policy reads or sends: a given value other than the checkpoint's is refused
(flag named as the top-level one; `--env.camera.resolution` and `--env.action` say the same). The resolution
only where the policy reads an image: a State policy's cameras are only filmed."""
COMMAND_OWN = ("kind", "rewards.hold_s", "nconmax", "njmax", "jacobian", "cpu_graph", "backend", "backend_threads")
"""Task knobs never taken: the kind follows --task, the success hold is the command's own (eval's is 2 s), and
the simulator's buffers, Jacobian, graphs and backend are the command's (a policy trained on MuJoCo Warp plays
on classic MuJoCo and back: the same task, another engine)."""


def task_cfg_from_dict(cls, d: dict):
  """A dataclass (nested ones too) as `dataclasses.asdict` wrote it: lists back to tuples, paths back to
  Paths; keys the class no longer has are dropped, fields the dict lacks keep their defaults."""
  hints = typing.get_type_hints(cls)
  kwargs = {}
  for f in dataclasses.fields(cls):
    if f.name not in d or not f.init:
      continue
    value, hint = d[f.name], hints[f.name]
    if dataclasses.is_dataclass(hint) and isinstance(value, dict):
      value = task_cfg_from_dict(hint, value)
    elif isinstance(value, list):
      value = tuple(value)
    elif isinstance(value, str) and Path in typing.get_args(hint):
      value = Path(value)
    kwargs[f.name] = value
  return cls(**kwargs)


def trained_task_cfg(state: dict) -> GraspTaskCfg | None:
  """The grasp-task config a checkpoint was trained with (None for other tasks)."""
  if state.get("task") not in GRASP_TASKS:
    return None
  if state.get("task_cfg"):
    return task_cfg_from_dict(GraspTaskCfg, state["task_cfg"])
  cfg = GraspTaskCfg(kind=GRASP_TASKS[state["task"]])
  spec = state.get("spec", {})
  for group in spec.get("obs", []):
    if group["name"] in IMAGE_GROUPS:
      height, width = group["shape"][-2:]
      cfg.camera.resolution = f"{width}x{height}"
  cfg.action = ACTION_DIMS.get(spec.get("action_dim"), cfg.action)
  if spec.get("num_objects"):
    cfg.objects.num_objects = spec["num_objects"]
  return cfg


def _leaves(cfg, prefix: str = "") -> dict[str, object]:
  """{dotted field name: value} of a nested dataclass."""
  out = {}
  for f in dataclasses.fields(cfg):
    value = getattr(cfg, f.name)
    if dataclasses.is_dataclass(value):
      out |= _leaves(value, f"{prefix}{f.name}.")
    else:
      out[f"{prefix}{f.name}"] = value
  return out


def _set(cfg, dotted: str, value) -> None:
  *path, name = dotted.split(".")
  for part in path:
    cfg = getattr(cfg, part)
  setattr(cfg, name, value)


def _flag(dotted: str) -> str:
  return "--env." + dotted.replace("_", "-")


def take_from_checkpoint(cfg, state: dict, path: Path, flag: str, take_task: bool = True) -> list[str]:
  """Fill `cfg` (a TaskSelect) from checkpoint `state` where the command line left it at its defaults;
  returns the settings taken, as flags. `take_task` False (distillation: the student's task differs from the
  teacher's by design) keeps --task and takes the rest."""
  where = f"{flag} {path}"
  trained_task = state.get("task")
  taken: list[str] = []
  default = type(cfg)()
  if take_task and trained_task is not None:
    if cfg.task == default.task and trained_task != cfg.task:
      cfg.task = trained_task
      taken.append(f"--task {trained_task}")
    elif cfg.task != trained_task:
      raise ValueError(f"--task {cfg.task}: {where} was trained on {trained_task} (leave --task out to take it)")
  trained = trained_task_cfg(state)
  if trained is None or cfg.task not in GRASP_TASKS:
    return taken
  images = any(g["name"] in IMAGE_GROUPS for g in state.get("spec", {}).get("obs", []))
  layout = LAYOUT if images else {k: v for k, v in LAYOUT.items() if k != "camera.resolution"}
  top = {"camera.resolution": cfg.resolution, "action": cfg.action}
  given = _leaves(cfg.env)
  defaults = _leaves(GraspTaskCfg(kind=cfg.env.kind))
  for name, value in _leaves(trained).items():
    if name in COMMAND_OWN:
      continue
    asked = top.get(name) if top.get(name) is not None else (given[name] if given[name] != defaults[name] else None)
    if name in LAYOUT:
      if asked is not None and asked != value and name in layout:
        raise ValueError(f"{LAYOUT[name]} {asked}: {where} was trained with {LAYOUT[name]} {value} (leave it out "
                         f"to take it)")
      if asked is None and value != defaults[name]:
        setattr(cfg, "resolution" if name == "camera.resolution" else name, value)
        taken.append(f"{LAYOUT[name]} {value}")
      continue
    if asked is None and value != defaults[name]:
      _set(cfg.env, name, value)
      taken.append(f"{_flag(name)} {_show(value)}")
  return taken


def _show(value) -> str:
  """A value as its flag takes it (sequences space-separated)."""
  if isinstance(value, (tuple, list)):
    return " ".join(map(str, value))
  return str(value)


def say_taken(command: str, taken: list[str], path: Path) -> None:
  """Tell the user which settings came from the checkpoint (nothing when none did)."""
  if taken:
    print(f"[disagg] {command}: from {path}: {', '.join(taken)}")
