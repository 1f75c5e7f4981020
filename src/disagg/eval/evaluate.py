"""`disagg eval`: episodes of a checkpoint's policy (or play's scripted or random actions) at an ADR level,
with the paper's figures: instantaneous success rate, per-episode success with a 95% Wilson interval,
time to success and a per-object table; results.json, frames.png and video.mp4 in --out.

It runs play's machinery (the same env builder, actor and recorder) on the env as trained: randomization
on at the chosen ranges, episodes ending on time-out, held success or the object leaving the workspace.
Every env runs the same number of episodes, so the short ones (early successes) are not over-counted.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import torch
from tqdm import tqdm

from disagg.config import EvalCfg
from disagg.eval.play import Recorder, Actor, build_view_env, check_view_cfg
from disagg.rl.rollout_stats import object_table_markdown

RESULTS = "results.json"
Z_95 = 1.959963984540054
"""The standard normal quantile of a two-sided 95% interval."""
ADR_WORDS = ("terminal", "current")


def wilson_interval(successes: int, n: int, z: float = Z_95) -> tuple[float, float]:
  """The Wilson score interval of a success probability from `successes` out of `n` trials."""
  if n < 1 or not 0 <= successes <= n:
    raise ValueError(f"{successes} successes of {n} trials: need n >= 1 and 0 <= successes <= n")
  p, z2 = successes / n, z * z
  centre = (p + z2 / (2 * n)) / (1 + z2 / n)
  half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / (1 + z2 / n)
  return max(0.0, centre - half), min(1.0, centre + half)


def adr_progress(value: str, checkpoint_state: dict | None) -> float:
  """--adr as an ADR progress in [0, 1]: 'terminal' is 1, 'current' the checkpoint's k / K."""
  if value == "terminal":
    return 1.0
  if value == "current":
    if checkpoint_state is None or "adr" not in checkpoint_state:
      raise ValueError("--adr current: needs a --checkpoint that holds an ADR level")
    adr = checkpoint_state["adr"]
    return adr["level"] / adr["increments"]
  try:
    alpha = float(value)
  except ValueError:
    alpha = math.nan
  if not 0.0 <= alpha <= 1.0:
    raise ValueError(f"--adr {value}: must be one of {', '.join(ADR_WORDS)} or an ADR progress in [0, 1]")
  return alpha


def _check(cfg: EvalCfg) -> tuple[object, dict | None, float]:
  """Refuse bad input before anything is built or written; returns the task config, the checkpoint (if
  any) and the ADR progress."""
  if cfg.actions == "policy" and cfg.checkpoint is None:
    raise ValueError("--actions policy: needs --checkpoint (or choose --actions oracle, random or zero)")
  if cfg.episodes < 1:
    raise ValueError(f"--episodes {cfg.episodes}: must be >= 1")
  task = check_view_cfg(cfg, cfg.checkpoint, "eval")
  state = torch.load(cfg.checkpoint, map_location="cpu", weights_only=False) if cfg.checkpoint else None
  return task, state, adr_progress(cfg.adr, state)


def run_eval(cfg: EvalCfg) -> dict:
  """Run the evaluation; returns the results (also written to --out/results.json and summarized)."""
  from disagg.envs import LocalEnvs

  task, state, alpha = _check(cfg)
  env, device = build_view_env(cfg, task, play=False)
  env.set_adr_progress(alpha)  # before the first reset, so the first episodes draw from these ranges too
  envs = LocalEnvs(env)
  policy = cfg.checkpoint if cfg.actions == "policy" else None
  actor = Actor(cfg, envs, env, task, policy)  # a checkpoint of another layout is refused here
  recorder = Recorder(cfg, env, task)

  n, per_env = cfg.num_envs, math.ceil(cfg.episodes / cfg.num_envs)
  ended = torch.zeros(n, dtype=torch.long, device=envs.device)  # [N] episodes counted per env
  held = torch.zeros(n, dtype=torch.long, device=envs.device)  # [N] of them held successes
  timed = torch.zeros(n, device=envs.device)  # [N] summed times to success of those
  objects = torch.zeros(2, max(envs.spec.num_objects, 1), dtype=torch.long, device=envs.device)  # ended, held
  instant, steps = torch.zeros((), device=envs.device), 0  # instantaneous success flags summed, env-steps
  obs = envs.reset()
  start = time.perf_counter()
  limit = per_env * envs.spec.episode_length  # every env ends an episode within episode_length steps
  for step in tqdm(range(limit), desc=f"eval {cfg.task}", unit="step", dynamic_ncols=True):
    batch = envs.step(actor(obs))
    actor.observe(batch)
    obs = batch.obs
    instant += batch.success.sum()
    steps += n
    counted = batch.done & (ended < per_env)
    success = counted & batch.episode_success
    ended += counted
    recorder.observe(step, obs, batch.done | (ended >= per_env))  # frames.png: the counted episodes, not a reset
    held += success
    timed += torch.where(success, batch.episode_time_to_success, 0.0)
    objects[0].index_add_(0, batch.object_index, counted.long())
    objects[1].index_add_(0, batch.object_index, success.long())
    if bool((ended >= per_env).all()):
      break
  wall = time.perf_counter() - start
  episodes, successes = int(ended.sum()), int(held.sum())
  if episodes < n * per_env:
    raise RuntimeError(f"eval: {episodes} episodes ended in {limit} steps, expected {n * per_env}")

  lo, hi = wilson_interval(successes, episodes)
  rows = objects.tolist()
  # eval runs the paper's task: no curriculum level is ever set here, so the object feels all of g and
  # every reset is the paper's
  gravity, demo = getattr(env, "object_gravity", 1.0), getattr(env, "demo_fraction", 0.0)
  curriculum = ("none" if gravity == 1.0 and demo == 0.0 else
                f"gravity {gravity:.3f} g" if gravity != 1.0 else f"demo starts {demo:.3f}")
  results = {
    "task": cfg.task, "source": f"{actor.kind} {cfg.checkpoint}" if policy else f"{cfg.actions} actions",
    "curriculum": curriculum, "backend": task.backend, "adr_progress": alpha, "randomization": task.randomization.enabled, "num_envs": n, "episodes": episodes,
    "episode_success_rate": successes / episodes, "episode_success_wilson_95": [lo, hi],
    "instant_success_rate": float(instant) / steps, "time_to_success_s": float(timed.sum()) / successes if successes else None,
    "per_object": [{"object": i, "episodes": e, "successes": s, "rate": s / e}
                   for i, (e, s) in enumerate(zip(*rows)) if e] if envs.spec.num_objects else [],
    "env_steps": steps, "wall_s": wall,
  }
  if state is not None and "adr" in state:
    adr = state["adr"]
    results |= {"checkpoint_adr_inc": adr["level"] / adr["increments"],
                "checkpoint_full_adr": adr["level"] == adr["increments"]}
  if state is not None and state.get("task_curriculum", {}).get("kind", "none") != "none":
    trained = state["task_curriculum"]
    results["checkpoint_curriculum"] = f"{trained['kind']} {trained['level']}/{trained['increments']}"
  out = Path(cfg.out)
  recorder.write(out, obs)
  (out / RESULTS).write_text(json.dumps(results, indent=2) + "\n")
  tts = results["time_to_success_s"]
  print(f"[disagg] eval {cfg.task}, {results['source']}, curriculum {curriculum}, ADR progress {alpha:.3f}: episode success "
        f"{successes}/{episodes} = {successes / episodes:.3f} (95% Wilson [{lo:.3f}, {hi:.3f}]), instantaneous SR "
        f"{results['instant_success_rate']:.3f}, time to success {'-' if tts is None else f'{tts:.2f} s'}")
  if envs.spec.num_objects:
    print(object_table_markdown(*rows, skip_empty=True))
  pictures = f", {out / 'frames.png'} and {out / 'video.mp4'}" if recorder.enabled else ""
  print(f"[disagg] wrote {out / RESULTS}{pictures}")
  return results
