"""Tests run offline on CPU: the menagerie mirror beside the checkout, no GPU, quiet Warp."""

import os
from pathlib import Path

_ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("MENAGERIE_ROOT", str(_ROOT.parent / "shared" / "menagerie"))
os.environ["CUDA_VISIBLE_DEVICES"] = ""
os.environ.setdefault("MJLAB_WARP_QUIET", "1")

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def envs():
  """Built grasp envs, one per (task, action, resolution), shared across tests (building costs seconds)."""
  from disagg.tasks import make_env, task_cfg

  cache = {}

  def get(task: str, num_envs: int = 4, action: str = "palm", resolution: str = "80x60", play: bool = True):
    key = (task, num_envs, action, resolution, play)
    if key not in cache:
      cfg = task_cfg(task)
      cfg.action = action
      cfg.camera.resolution = resolution
      cache[key] = make_env(task, num_envs, cfg=cfg, play=play, seed=0)
    return cache[key]

  return get
