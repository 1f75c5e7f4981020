"""`disagg play`: step a task with zero, random or scripted (oracle) actions, report env-steps/s and the
success rate, save frames and a video."""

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
    depth = obs["depth"][:worlds, 0].cpu().numpy()  # [W, H, W] uint16
    return [fr.depth_to_rgb(d, near, far) for d in depth]
  if kind == "stereo_rgb":
    pairs = obs["stereo_rgb"][:worlds].cpu().numpy()  # [W, 2, 3, H, W] uint8
    return [np.concatenate([fr.chw_to_hwc(p[0]), fr.chw_to_hwc(p[1])], axis=1) for p in pairs]
  rgb = env.scene[VIEWER_CAMERA].data.rgb[:worlds].cpu().numpy()  # [W, H, W, 3] uint8
  return list(rgb)


class _Actor:
  """Where play's actions come from: zeros, uniform noise, the scripted grasp, or a checkpoint's policy
  (its mean)."""

  def __init__(self, cfg: PlayCfg, envs, env, task) -> None:
    self.cfg, self.envs = cfg, envs
    self.generator = torch.Generator(device=envs.device).manual_seed(cfg.seed)
    self.policy = self.oracle = None
    if cfg.checkpoint is None and cfg.actions == "oracle":
      from disagg.tasks.grasp.oracle import GraspOracle

      self.oracle = GraspOracle(env, task.table.goal)
    if cfg.checkpoint is not None:
      from disagg.rl.train import load_policy

      self.policy = load_policy(cfg.checkpoint, envs, envs.device)
      self.state = self.policy.initial_state(cfg.num_envs, envs.device)
      self.starts = torch.ones(cfg.num_envs, dtype=torch.bool, device=envs.device)

  @torch.no_grad()
  def __call__(self, obs) -> torch.Tensor:
    n, dim = self.cfg.num_envs, self.envs.spec.action_dim
    if self.policy is not None:
      mean, _, self.state = self.policy.act(obs, self.state, self.starts)
      return mean.clamp(-1.0, 1.0)
    if self.oracle is not None:
      return self.oracle()
    if self.cfg.actions == "zero":
      return torch.zeros(n, dim, device=self.envs.device)
    return torch.rand(n, dim, device=self.envs.device, generator=self.generator) * 2 - 1

  def observe(self, batch) -> None:
    if self.policy is not None:
      self.starts = batch.done


def run_play(cfg: PlayCfg) -> dict[str, float]:
  """Run the play loop; returns the measured figures (also printed)."""
  from disagg.envs import LocalEnvs
  from disagg.tasks import make_env

  task = cfg.resolved_task_cfg()
  if task is None:
    raise ValueError(f"--task {cfg.task}: play runs the grasp tasks")
  if cfg.steps < 1:
    raise ValueError(f"--steps {cfg.steps}: must be >= 1")
  if cfg.checkpoint is not None and not Path(cfg.checkpoint).is_file():
    raise ValueError(f"--checkpoint {cfg.checkpoint}: no such checkpoint")
  if cfg.actions == "oracle" and task.action != "palm":
    raise ValueError(f"--actions oracle drives the palm action space: --action {task.action} is not 'palm'")
  task.viewer_camera = task.kind == "state"
  device = resolve_device(cfg.device)
  print(f"[disagg] building {cfg.num_envs} worlds of {cfg.task} on {device} (MuJoCo Warp compiles its "
        "kernels on first use, then caches them)", flush=True)
  env = make_env(cfg.task, cfg.num_envs, device=device, cfg=task, play=True, seed=cfg.seed)
  envs = LocalEnvs(env)
  actor = _Actor(cfg, envs, env, task)
  worlds = min(cfg.grid_worlds, cfg.num_envs)
  near, far = task.camera.near, task.camera.far
  every = max(1, round(1.0 / (env.step_dt * cfg.video_fps)))
  scale = max(1, 240 // task.camera.size[1])

  obs = envs.reset()
  video, succeeded = [], torch.zeros(cfg.num_envs, dtype=torch.bool, device=envs.device)
  start, warm_steps = None, 0
  for step in tqdm(range(cfg.steps), desc=f"play {cfg.task}", unit="step", dynamic_ncols=True):
    if step == 1:  # the first step compiles kernels; time from the second one
      start, warm_steps = time.perf_counter(), 0
    batch = envs.step(actor(obs))
    actor.observe(batch)
    obs = batch.obs
    succeeded |= batch.episode_success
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
  # Play episodes end only on a held success (or the object leaving the workspace): success is the
  # fraction of worlds that held their object at the goal at least once.
  success_rate = float(succeeded.float().mean())
  figures = {"env_steps_per_s": steps_per_s, "success_rate": success_rate}
  source = f"policy {cfg.checkpoint}" if cfg.checkpoint else f"{cfg.actions} actions"
  hold = task.rewards.hold_s
  print(f"[disagg] {cfg.task}: {cfg.num_envs} envs on {device}, {source}, {steps_per_s:,.1f} env-steps/s "
        f"(excluding the first step), success rate {success_rate:.3f} (object held within "
        f"{task.rewards.success_threshold} m of the goal for {hold} s at least once in {cfg.steps} steps)")
  print(f"[disagg] wrote {out / 'frames.png'} and {out / 'video.mp4'}")
  return figures
