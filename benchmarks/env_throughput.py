"""Env-steps/s against num_envs for every grasp task variant, and the simulator's memory per world.

Each (variant, num_envs) point runs in a fresh process, so its memory is its own: on CPU the process's
peak resident memory (VmHWM, reset just before the env is built) above its resident memory then, which
sees what building, resetting, stepping and rendering held at once; on a GPU the growth of device memory
in use from before the env to after the timed steps (cudaMemGetInfo, which sees Warp's allocations as well
as torch's, but no transient peak between the two readings).
A line fitted through the world counts splits memory into a fixed part and a per-world part.
`--settings old new` runs every point under MuJoCo Warp's settings before CPU tuning (contact pool 64 and 400
rows per world, mjlab's 'auto' Jacobian, no graph capture) and under the device's defaults
(`sim_settings`); on CPU each task also gets classic MuJoCo's one-thread rate on the same compiled model
(`mj_step` x decimation per env-step, one world, the same zero actions: the arm holds its start pose), the
ceiling a batched CPU simulator is judged against.

  python benchmarks/env_throughput.py --device cpu --num-envs 64 128 --variants State "Depth 80x60" --settings old new
  python benchmarks/env_throughput.py --device cpu --num-envs 4 16 64 --steps 20
  python benchmarks/env_throughput.py --device cuda --num-envs 256 1024 4096 --steps 100
  python benchmarks/env_throughput.py --device cpu --num-envs 1 4 --variants State "Binpack30 State"
  python benchmarks/env_throughput.py --device cpu --num-envs 64 128 --variants State --backends warp mujoco --threads 1 2
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
import time

VARIANTS = {
  "State": ("Disagg-Grasp-KukaAllegro-State", "160x120", 0),
  "Depth 80x60": ("Disagg-Grasp-KukaAllegro-Depth", "80x60", 0),
  "Depth 160x120": ("Disagg-Grasp-KukaAllegro-Depth", "160x120", 0),
  "Depth 320x240": ("Disagg-Grasp-KukaAllegro-Depth", "320x240", 0),
  "StereoRGB 160x120": ("Disagg-Grasp-KukaAllegro-StereoRGB", "160x120", 0),
  "Binpack30 State": ("Disagg-Grasp-KukaAllegro-State", "160x120", 30),
  "Binpack30 Depth 160x120": ("Disagg-Grasp-KukaAllegro-Depth", "160x120", 30),
}
"""Name -> (task, resolution, objects per world: 0 for the grasp task's one, else the bin-packing scene's)."""
SETTINGS = {"old": {"nconmax": 64, "njmax": 400, "jacobian": "auto", "cpu_graph": False},
            "new": {}}
"""Name -> task-config overrides: 'old' the settings before CPU tuning, 'new' the device's defaults (both
MuJoCo Warp); 'mujoco:K' (from `--backends mujoco --threads K`) classic MuJoCo on K threads."""


def settings_overrides(settings: str) -> dict:
  """The task-config overrides of a settings name ('NAME:K': K threads)."""
  name, _, threads = settings.partition(":")
  if name == "mujoco":
    return {"backend": "mujoco", "backend_threads": int(threads)}
  return SETTINGS[name]


def _memory_bytes(device: str, peak: bool = False) -> int:
  """Device memory in use (cuda), or this process's resident memory: its peak since `reset_peak` if `peak`."""
  if device.startswith("cuda"):
    import torch

    torch.cuda.synchronize()
    free, total = torch.cuda.mem_get_info()
    return total - free
  from disagg.capacity.measure import resident

  return resident("VmHWM" if peak else "VmRSS")


def _timed(fn, steps: int, device: str) -> float:
  """Seconds for `steps` calls of fn, synchronized on a GPU."""
  import torch

  if device.startswith("cuda"):
    torch.cuda.synchronize()
  start = time.perf_counter()
  for _ in range(steps):
    fn()
  if device.startswith("cuda"):
    torch.cuda.synchronize()
  return time.perf_counter() - start


def classic_rate(env, steps: int) -> float:
  """Env-steps/s of classic MuJoCo on one thread, on the env's compiled model (one world, zero controls)."""
  import mujoco

  model = env.sim.mj_model
  data = mujoco.MjData(model)
  data.qpos[:] = env.sim.data.qpos[0].cpu().numpy()
  mujoco.mj_forward(model, data)
  decimation = env.cfg.decimation
  for _ in range(decimation * 10):
    mujoco.mj_step(model, data)
  start = time.perf_counter()
  for _ in range(steps * decimation):
    mujoco.mj_step(model, data)
  return steps / (time.perf_counter() - start)


def worker(variant: str, num_envs: int, steps: int, warmup: int, device: str, settings: str = "new") -> dict:
  """One point: env-steps/s of full steps (physics, rewards, resets, rendering) and, for camera tasks, of
  rendering alone (`sim.sense()`: BVH refit and ray casting of the same scene), and the memory it took."""
  import torch

  from disagg.tasks import make_env, task_cfg

  task, resolution, objects = VARIANTS[variant]
  if device.startswith("cuda"):
    torch.cuda.init()
  before = _memory_bytes(device)
  if not device.startswith("cuda"):
    from disagg.capacity.measure import reset_peak

    reset_peak()
  cfg = task_cfg(task)
  cfg.camera.resolution = resolution
  for name, value in settings_overrides(settings).items():
    setattr(cfg, name, value)
  if objects:
    from disagg.tasks.grasp.binpack import make_default_scene

    env = make_default_scene(cfg, num_envs, objects, device=device)
  else:
    env = make_env(task, num_envs, device=device, cfg=cfg, seed=0)
  env.reset()
  action = torch.zeros(num_envs, env.action_manager.total_action_dim, device=env.device)
  for _ in range(warmup):
    env.step(action)
    env.sim.sense()
  elapsed = _timed(lambda: env.step(action), steps, device)
  result = {"variant": variant, "num_envs": num_envs, "settings": settings,
            "env_steps_per_s": steps * num_envs / elapsed, "memory_bytes": _memory_bytes(device, peak=True) - before}
  if cfg.kind != "state":
    result["render_steps_per_s"] = steps * num_envs / _timed(env.sim.sense, steps, device)
  if not device.startswith("cuda"):
    result["classic_env_steps_per_s"] = classic_rate(env, max(steps * 10, 500))
  return result


def _fit(points: list[tuple[int, int]]) -> tuple[float, float]:
  """Least-squares line memory = fixed + per_world * num_envs."""
  n = len(points)
  mx = sum(x for x, _ in points) / n
  my = sum(y for _, y in points) / n
  sxx = sum((x - mx) ** 2 for x, _ in points)
  slope = sum((x - mx) * (y - my) for x, y in points) / sxx if sxx else float("nan")
  return my - slope * mx, slope


def _hardware(device: str) -> str:
  if device.startswith("cuda"):
    import torch

    return torch.cuda.get_device_name(0)
  return f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores"


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--device", default="cpu", help="cpu or cuda")
  parser.add_argument("--num-envs", type=int, nargs="+", default=[4, 16, 64], help="world counts (>= 2 of them)")
  parser.add_argument("--steps", type=int, default=20, help="timed steps per point")
  parser.add_argument("--warmup", type=int, default=3, help="untimed steps first (kernel compilation)")
  parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS), metavar="V")
  parser.add_argument("--settings", nargs="+", default=["new"], choices=list(SETTINGS),
                      help="MuJoCo Warp settings: 'old' (before CPU tuning), 'new' (the device's defaults)")
  parser.add_argument("--backends", nargs="+", default=["warp"], choices=["warp", "mujoco"],
                      help="physics backends: 'warp' (MuJoCo Warp, under each --settings), 'mujoco' (classic MuJoCo)")
  parser.add_argument("--threads", type=int, nargs="+", default=[1],
                      help="threads per point, one point per count: torch's, and the mujoco backend's pool "
                           "(MuJoCo Warp's CPU kernels run on one; 1: one core, as a sim of `disagg train`)")
  parser.add_argument("--json", default=None, help="also write the results here")
  parser.add_argument("--worker", nargs=3, metavar=("VARIANT", "NUM_ENVS", "SETTINGS"), help=argparse.SUPPRESS)
  args = parser.parse_args()
  device = "cuda:0" if args.device == "cuda" else args.device

  if any(k < 1 for k in args.threads):
    parser.error(f"--threads {args.threads}: each must be >= 1")
  if args.worker:
    import torch

    torch.set_num_threads(args.threads[0])
    print(json.dumps(worker(args.worker[0], int(args.worker[1]), args.steps, args.warmup, device, args.worker[2])))
    return
  if len(set(args.num_envs)) < 2:
    parser.error(f"--num-envs {args.num_envs}: give at least two different world counts")

  all_settings = ([f"{name}:{k}" for name in args.settings for k in args.threads] if "warp" in args.backends else [])
  all_settings += [f"mujoco:{k}" for k in args.threads] if "mujoco" in args.backends else []
  results = []
  for variant in args.variants:
    for settings in all_settings:
      for n in args.num_envs:
        cmd = [sys.executable, __file__, "--device", args.device, "--steps", str(args.steps),
               "--warmup", str(args.warmup), "--threads", settings.partition(":")[2], "--worker", variant, str(n),
               settings]
        proc = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "MJLAB_WARP_QUIET": "1"})
        if proc.returncode != 0:
          print(f"{variant} x {n} ({settings}): failed\n{proc.stderr[-2000:]}", file=sys.stderr)
          continue
        results.append(json.loads(proc.stdout.strip().splitlines()[-1]))
        r = results[-1]
        print(f"  {variant:<18} {settings:<8} {n:>6} envs  {r['env_steps_per_s']:>10.1f} env-steps/s  "
              f"{r['memory_bytes'] / 2**20:>8.1f} MiB", file=sys.stderr, flush=True)

  print(f"\nenv throughput on {device} ({_hardware(device)}), {datetime.date.today()}, settings:threads per row, "
        f"zero actions, palm action space, {args.steps} timed steps after {args.warmup} warm-up")
  counts = sorted(set(args.num_envs))
  classic = "" if args.device.startswith("cuda") else " | classic MuJoCo, 1 thread | best / classic"
  print("| variant | settings | " + " | ".join(f"{n} envs" for n in counts) + " | fixed MiB | per-world MiB"
        + classic + " |")
  print("|---" * (len(counts) + 4 + (2 if classic else 0)) + "|")
  for variant in args.variants:
    for settings in all_settings:
      rows = {r["num_envs"]: r for r in results if r["variant"] == variant and r["settings"] == settings}
      if not rows:
        continue
      fixed, per_world = _fit([(n, r["memory_bytes"]) for n, r in rows.items()])
      cells = [f"{rows[n]['env_steps_per_s']:.1f}" if n in rows else "-" for n in counts]
      line = f"| {variant} | {settings} | " + " | ".join(cells) + f" | {fixed / 2**20:.1f} | {per_world / 2**20:.3f}"
      if classic:
        ceiling = max(r["classic_env_steps_per_s"] for r in rows.values())
        best = max(r["env_steps_per_s"] for r in rows.values())
        line += f" | {ceiling:.0f} | {best / ceiling:.3f}"
      print(line + " |")
  if args.json:
    with open(args.json, "w") as f:
      json.dump({"device": device, "hardware": _hardware(device), "results": results}, f, indent=1)


if __name__ == "__main__":
  main()
