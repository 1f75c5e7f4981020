"""`disagg play`: step a task with zero or random actions, report env-steps/s, save frames and a video."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from disagg.config import PlayCfg
from disagg.eval import frames as fr
from disagg.tasks.grasp.cameras import VIEWER_CAMERA


def resolve_device(device: str) -> str:
  """'cuda' -> 'cuda:0' when a GPU is visible, else 'cpu' with a warning."""
  if device == "cuda":
    if torch.cuda.is_available():
      return "cuda:0"
    print("[disagg] no GPU visible: running on cpu", file=sys.stderr)
    return "cpu"
  return device


def _pictures(env, obs, kind: str, near: float, far: float, worlds: int) -> list[np.ndarray]:
  """One [H, W, 3] uint8 picture per world for the first `worlds` worlds."""
  if kind == "depth":
    depth = obs["depth"]["depth"][:worlds, 0].cpu().numpy()  # [W, H, W] uint16
    return [fr.depth_to_rgb(d, near, far) for d in depth]
  if kind == "stereo_rgb":
    pairs = obs["stereo_rgb"]["stereo_rgb"][:worlds].cpu().numpy()  # [W, 2, 3, H, W] uint8
    return [np.concatenate([fr.chw_to_hwc(p[0]), fr.chw_to_hwc(p[1])], axis=1) for p in pairs]
  rgb = env.scene[VIEWER_CAMERA].data.rgb[:worlds].cpu().numpy()  # [W, H, W, 3] uint8
  return list(rgb)


def run_play(cfg: PlayCfg) -> dict[str, float]:
  """Run the play loop; returns the measured figures (also printed)."""
  from disagg.tasks import make_env

  task = cfg.resolved_task_cfg()
  if cfg.steps < 1:
    raise ValueError(f"--steps {cfg.steps}: must be >= 1")
  task.viewer_camera = task.kind == "state"
  device = resolve_device(cfg.device)
  print(f"[disagg] building {cfg.num_envs} worlds of {cfg.task} on {device} (MuJoCo Warp compiles its "
        "kernels on first use, then caches them)", flush=True)
  env = make_env(cfg.task, cfg.num_envs, device=device, cfg=task, play=True, seed=cfg.seed)
  generator = torch.Generator(device=env.device).manual_seed(cfg.seed)
  worlds = min(cfg.grid_worlds, cfg.num_envs)
  near, far = task.camera.near, task.camera.far
  every = max(1, round(1.0 / (env.step_dt * cfg.video_fps)))
  scale = max(1, 240 // task.camera.size[1])

  obs, _ = env.reset()
  action_dim = env.action_manager.total_action_dim
  video, successes = [], 0.0
  start, warm_steps = None, 0
  for step in tqdm(range(cfg.steps), desc=f"play {cfg.task}", unit="step", dynamic_ncols=True):
    if step == 1:  # the first step compiles kernels; time from the second one
      start, warm_steps = time.perf_counter(), 0
    if cfg.actions == "zero":
      action = torch.zeros(cfg.num_envs, action_dim, device=env.device)
    else:
      action = torch.rand(cfg.num_envs, action_dim, device=env.device, generator=generator) * 2 - 1
    obs, _, _, _, extras = env.step(action)
    successes += float(extras["success"].float().mean())
    warm_steps += 1
    if step % every == 0:
      video.append(fr.upscale(_pictures(env, obs, task.kind, near, far, 1)[0], scale))
  if device.startswith("cuda"):
    torch.cuda.synchronize()
  elapsed = time.perf_counter() - start if start is not None else float("nan")
  steps_per_s = warm_steps * cfg.num_envs / elapsed if cfg.steps > 1 else float("nan")

  out = Path(cfg.out)
  out.mkdir(parents=True, exist_ok=True)
  tiles = [fr.upscale(p, scale) for p in _pictures(env, obs, task.kind, near, far, worlds)]
  fr.write_png(out / "frames.png", fr.grid(tiles, columns=min(4, worlds)))
  fr.write_video(out / "video.mp4", video, fps=cfg.video_fps)
  figures = {"env_steps_per_s": steps_per_s, "success_rate": successes / cfg.steps}
  print(f"[disagg] {cfg.task}: {cfg.num_envs} envs on {device}, {steps_per_s:,.1f} env-steps/s "
        f"(excluding the first step), mean success {figures['success_rate']:.3f}")
  print(f"[disagg] wrote {out / 'frames.png'} and {out / 'video.mp4'}")
  return figures
