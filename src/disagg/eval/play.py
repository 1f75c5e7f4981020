"""`disagg play`: step a task with zero, random or scripted (oracle) actions, report env-steps/s and the
success rate, save frames and a video. Its pieces (env builder, actor, recorder) are what `disagg eval`
runs too."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from disagg.config import PlayCfg, ViewCfg, resolve_device
from disagg.eval import frames as fr
from disagg.envs.from_checkpoint import say_taken, take_from_checkpoint
from disagg.tasks.grasp.cameras import VIEWER_CAMERA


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


class Actor:
  """Where play's actions come from: zeros, uniform noise, the scripted grasp, or a checkpoint's actor (the
  mean of a `disagg train` policy or a `disagg distill` student, as deployed: its actor groups alone)."""

  def __init__(self, cfg: ViewCfg, envs, env, task, checkpoint: Path | None, oracle=None) -> None:
    """`cfg.actions` says where the actions come from unless a `checkpoint` is given; `oracle`: the scripted
    grasp's class (default `GraspOracle`)."""
    self.cfg, self.envs = cfg, envs
    self.generator = torch.Generator(device=envs.device).manual_seed(cfg.seed)
    self.model = self.oracle = None
    self.extras: dict[str, torch.Tensor] = {}
    """The model's extra outputs of the last step (a student's auxiliary object position)."""
    self.mean: torch.Tensor | None = None
    """The model's action mean of the last step [N, A] before the clip: what training added its noise to."""
    if checkpoint is None and cfg.actions == "oracle":
      if oracle is None:
        from disagg.tasks.grasp.oracle import GraspOracle as oracle

      self.oracle = oracle(env, task.table.goal)
    if checkpoint is not None:
      from disagg.rl.export import zero_state

      item = load_actor(checkpoint, envs.spec)
      self.model, self.clip, self.kind = item.model.to(envs.device).eval(), item.action_clip, item.kind
      self.state = zero_state(self.model, cfg.num_envs, envs.device)
      self.starts = torch.ones(cfg.num_envs, dtype=torch.bool, device=envs.device)

  @torch.no_grad()
  def __call__(self, obs) -> torch.Tensor:
    n, dim = self.cfg.num_envs, self.envs.spec.action_dim
    if self.model is not None:
      mean, self.state, self.extras = self.model.deploy_step(obs, self.state, self.starts)
      self.mean = mean
      return mean.clamp(-self.clip, self.clip) if self.clip > 0 else mean  # as training sent them
    if self.oracle is not None:
      return self.oracle()
    if self.cfg.actions == "zero":
      return torch.zeros(n, dim, device=self.envs.device)
    return torch.rand(n, dim, device=self.envs.device, generator=self.generator) * 2 - 1

  def observe(self, batch) -> None:
    if self.model is not None:
      self.starts = batch.done


def load_actor(path: Path, spec):
  """A checkpoint's actor (policy or student, on the CPU) after checking that the env `spec` gives it every
  observation group it reads, in its shape and dtype, and takes its actions; else a ValueError naming the
  checkpoint and both layouts."""
  from disagg.rl.export import load_exportable

  item = load_exportable(path)
  groups = item.model.actor_groups
  wanted = [(g, tuple(item.spec.group(g).shape), item.spec.group(g).dtype) for g in groups]
  have = [(o.name, tuple(o.shape), o.dtype) for o in spec.obs]
  if not set(wanted) <= set(have) or item.spec.action_dim != spec.action_dim:
    raise ValueError(f"--checkpoint {path}: trained on observations {wanted} with {item.spec.action_dim} actions; "
                     f"this task has {have} with {spec.action_dim} (another task, resolution, action space or "
                     "--env.objects.num-objects: the object observation holds a one-hot of the object set)")
  return item


class Recorder:
  """The video of world 0 (a frame every 60/video_fps steps) and, at the end, a grid of several worlds."""

  def __init__(self, cfg: ViewCfg, env, task) -> None:
    self.env, self.kind, self.fps = env, task.kind, cfg.video_fps
    self.enabled = task.backend == "warp"
    """Pictures need MuJoCo Warp's renderer; under --env.backend mujoco none are made (and that is said)."""
    if not self.enabled:
      print("[disagg] --env.backend mujoco: no frames.png or video.mp4 (cameras render through MuJoCo Warp; "
            "play the checkpoint with --env.backend warp for pictures)", flush=True)
    self.near, self.far = task.camera.near, task.camera.far
    self.worlds = min(cfg.grid_worlds, cfg.num_envs)
    self.every = max(1, round(1.0 / (env.step_dt * cfg.video_fps)))
    self.scale = max(1, 240 // task.camera.size[1])
    self.video: list[np.ndarray] = []
    self.grid: list[np.ndarray] | None = None
    """The grid worlds' pictures frames.png shows (see `observe`)."""

  def observe(self, step: int, obs, stale: torch.Tensor | None = None) -> None:
    """Every `every` steps a video frame of world 0 and the grid worlds' pictures; the grid is kept for
    frames.png only when none of its worlds is `stale` ([N] bool: just reset, or past its counted episodes),
    so frames.png shows the episodes, not the resets that end them."""
    if not self.enabled or step % self.every:
      return
    pictures = _pictures(self.env, obs, self.kind, self.near, self.far, self.worlds)
    self.video.append(fr.upscale(pictures[0], self.scale))
    if stale is None or not bool(stale[: self.worlds].any()):
      self.grid = [p.copy() for p in pictures]  # the camera's buffer is rendered into in place: keep a copy

  def write(self, out: Path, obs) -> None:
    """frames.png (the grid worlds at the last frame `observe` kept, else as `obs` shows them) and video.mp4
    in `out`."""
    out.mkdir(parents=True, exist_ok=True)
    if not self.enabled:
      return
    pictures = self.grid if self.grid is not None else _pictures(self.env, obs, self.kind, self.near, self.far,
                                                                 self.worlds)
    tiles = [fr.upscale(p, self.scale) for p in pictures]
    fr.write_png(out / "frames.png", fr.grid(tiles, columns=min(4, self.worlds)))
    fr.write_video(out / "video.mp4", self.video, fps=self.fps)


def check_view_cfg(cfg: ViewCfg, checkpoint: Path | None, command: str, flag: str = "--checkpoint"):
  """The grasp-task config of a play or eval run, after refusing what it cannot run; the task, resolution,
  action space and task knobs the command line leaves out come from the checkpoint (and are said); `flag`
  names the checkpoint in errors."""
  if checkpoint is not None:
    from disagg.rl.learner import read_checkpoint_file

    state = read_checkpoint_file(checkpoint, flag)
    if not isinstance(state, dict):
      raise ValueError(f"{flag} {checkpoint}: not a disagg checkpoint")
    say_taken(command, take_from_checkpoint(cfg, state, checkpoint, flag), checkpoint)
  task = cfg.resolved_task_cfg()
  if task is None:
    raise ValueError(f"--task {cfg.task}: {command} runs the grasp tasks")
  if cfg.actions == "oracle" and task.action != "palm":
    raise ValueError(f"--actions oracle drives the palm action space: --action {task.action} is not 'palm'")
  return task


def build_view_env(cfg: ViewCfg, task, play: bool):
  """The env (`play`: no randomization, endless episodes; else as trained) and its device; the state task
  gets the unobserved viewer camera for the pictures."""
  from disagg.tasks import make_env

  task.viewer_camera = task.kind == "state" and task.backend == "warp"
  device = resolve_device(cfg.device)
  print(f"[disagg] building {cfg.num_envs} worlds of {cfg.task} on {device} (MuJoCo Warp compiles its "
        "kernels on first use, then caches them)", flush=True)
  env = make_env(cfg.task, cfg.num_envs, device=device, cfg=task, play=play, seed=cfg.seed)
  return env, device


def run_play(cfg: PlayCfg) -> dict[str, float]:
  """Run the play loop; returns the measured figures (also printed)."""
  from disagg.envs import LocalEnvs

  task = check_view_cfg(cfg, cfg.checkpoint, "play")
  if cfg.steps < 1:
    raise ValueError(f"--steps {cfg.steps}: must be >= 1")
  env, device = build_view_env(cfg, task, play=True)
  envs = LocalEnvs(env)
  actor = Actor(cfg, envs, env, task, cfg.checkpoint)
  recorder = Recorder(cfg, env, task)

  obs = envs.reset()
  succeeded = torch.zeros(cfg.num_envs, dtype=torch.bool, device=envs.device)
  start, warm_steps = None, 0
  for step in tqdm(range(cfg.steps), desc=f"play {cfg.task}", unit="step", dynamic_ncols=True):
    if step == 1:  # the first step compiles kernels; time from the second one
      start, warm_steps = time.perf_counter(), 0
    batch = envs.step(actor(obs))
    actor.observe(batch)
    obs = batch.obs
    succeeded |= batch.episode_success
    warm_steps += 1
    recorder.observe(step, obs, batch.done)
  if device.startswith("cuda"):
    torch.cuda.synchronize()
  elapsed = time.perf_counter() - start if start is not None else float("nan")
  steps_per_s = warm_steps * cfg.num_envs / elapsed if cfg.steps > 1 else float("nan")

  out = Path(cfg.out)
  recorder.write(out, obs)
  # Play episodes end only on a held success (or the object leaving the workspace): success is the
  # fraction of worlds that held their object at the goal at least once.
  success_rate = float(succeeded.float().mean())
  figures = {"env_steps_per_s": steps_per_s, "success_rate": success_rate}
  source = f"policy {cfg.checkpoint}" if cfg.checkpoint else f"{cfg.actions} actions"
  hold = task.rewards.hold_s
  print(f"[disagg] {cfg.task}: {cfg.num_envs} envs on {device}, {source}, {steps_per_s:,.1f} env-steps/s "
        f"(excluding the first step), success rate {success_rate:.3f} (object held within "
        f"{task.rewards.success_threshold} m of the goal for {hold} s at least once in {cfg.steps} steps)")
  if recorder.enabled:
    print(f"[disagg] wrote {out / 'frames.png'} and {out / 'video.mp4'}")
  return figures
