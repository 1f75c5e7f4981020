"""The configs the command line exposes (tyro builds every flag from these dataclasses)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from disagg.tasks.grasp import GraspTaskCfg
from disagg.tasks.grasp.cameras import parse_resolution

Device = Literal["cpu", "cuda"]


@dataclass
class TaskSelect:
  """Which task to run, with the most used task knobs lifted to the top level."""

  task: str = "Disagg-Grasp-KukaAllegro-Depth"
  """Task name: Disagg-Grasp-KukaAllegro-{State,Depth,StereoRGB}."""
  num_envs: int = 16
  """Parallel environments (worlds)."""
  device: Device = "cuda"
  """Simulation device; falls back to cpu, with a warning, when no GPU is visible."""
  seed: int = 0
  """Seed of the environment's random streams."""
  resolution: str | None = None
  """Camera image size: 80x60, 160x120 or 320x240 (default: the task's, 160x120)."""
  objects: Path | None = None
  """Folder of OBJ/STL meshes to grasp instead of the procedural set."""
  action: Literal["joint", "palm"] | None = None
  """Action space: 'joint' (23-D) or 'palm' (11-D palm pose + synergies); default: the task's."""
  env: GraspTaskCfg | None = None
  """Every other task knob (e.g. --env.camera.noise.dropout-prob 0.1); its kind follows --task."""

  def resolved_task_cfg(self) -> GraspTaskCfg:
    """The task config with the top-level overrides applied; checks them before anything runs."""
    from disagg.tasks import task_cfg

    cfg = task_cfg(self.task)
    if self.env is not None:
      self.env.kind = cfg.kind
      cfg = self.env
    if self.num_envs < 1:
      raise ValueError(f"--num-envs {self.num_envs}: must be >= 1")
    if self.resolution is not None:
      cfg.camera.resolution = self.resolution
    parse_resolution(cfg.camera.resolution)
    if self.objects is not None:
      cfg.objects.objects_dir = self.objects
    if self.action is not None:
      cfg.action = self.action
    return cfg


@dataclass
class PlayCfg(TaskSelect):
  """`disagg play`: step a task with zero or random actions and save what its cameras see."""

  steps: int = 120
  """Environment steps to run."""
  actions: Literal["zero", "random"] = "random"
  """Actions to send: all zeros, or uniform in [-1, 1]."""
  out: Path = Path("out/play")
  """Folder for frames.png (a grid of several worlds) and video.mp4 (one world)."""
  grid_worlds: int = 8
  """Worlds shown in the frame grid (at most num_envs)."""
  video_fps: int = 30
  """Frame rate of the video (one frame every 60/video_fps policy steps)."""
  num_envs: int = field(default=8)
  """Parallel environments (worlds)."""
