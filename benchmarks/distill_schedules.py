"""DextrAH-RGB's update schedule (`step`: an Adam step every env step, 1-step BPTT, no buffer) against ours
(`buffer`: epochs of mini-batches over an H-step rollout, H-step BPTT), at the same env steps, on the toy
(`Disagg-Toy-PixelReachDistill`, its optimal scripted teacher) or a grasp smoke run (`--task
Disagg-Grasp-KukaAllegro-StereoRGB --teacher CKPT`). Prints, per schedule, the student's action error
||mu_s - mu_t|| (its rollout mean) and, on the toy, its own return (it drives fresh envs with its means)
against env steps, and the learner's peak memory (CUDA max_memory_allocated; on CPU the process's peak RSS
growth during the run, a coarse figure).

  python benchmarks/distill_schedules.py --envs 32 --steps 320
  python benchmarks/distill_schedules.py --task Disagg-Grasp-KukaAllegro-StereoRGB --teacher T.pt --envs 4 --steps 64
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import torch

from disagg.capacity.measure import reset_peak, resident
from disagg.config import DistillCfg
from disagg.rl.distill import Distiller
from disagg.rl.teacher import load_teacher
from disagg.tasks.toy import PixelReachDistillEnvs

TOY = "Disagg-Toy-PixelReachDistill"


@torch.no_grad()
def toy_return(student, n: int = 64, episodes: int = 2) -> float:
  """Mean episode return of the student's action means on fresh toy envs (training mode off)."""
  student.eval()
  env = PixelReachDistillEnvs(n, seed=123)
  obs, state, starts, total = env.reset(), student.initial_state(n, "cpu"), torch.ones(n, dtype=torch.bool), 0.0
  for _ in range(episodes * env.episode_length):
    mean, state, _ = student.deploy_step(obs, state, starts)
    batch = env.step(mean.clamp(-1, 1))
    obs, starts, total = batch.obs, batch.done, total + float(batch.reward.sum())
  student.train()
  return total / (episodes * n)


def scripted_toy_teacher(path: Path) -> Path:
  sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
  from test_distill import scripted_teacher

  return scripted_teacher(path)


def fmt(row: dict) -> str:
  return " ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in row.items())


def run(schedule: str, args, teacher_path: Path, device: str) -> list[dict]:
  flags = ["--task", args.task, "--teacher", str(teacher_path), "--num-envs", str(args.envs), "--device", device,
           "--distill.schedule", schedule, "--distill.horizon", str(args.horizon), *args.extra]
  if schedule == "buffer":
    flags += ["--distill.seq-len", str(args.horizon)]
  import tyro

  cfg = tyro.cli(DistillCfg, args=flags)
  task_cfg = cfg.resolved_task_cfg()
  if args.task == TOY:
    envs = PixelReachDistillEnvs(args.envs, seed=cfg.seed)
  else:
    from disagg.envs.factory import make_env_group

    envs = make_env_group(cfg.task, cfg.num_envs, device, cfg.seed, task_cfg=task_cfg)
  distiller = Distiller(envs, cfg.resolved_distill_cfg(), load_teacher(teacher_path, device), device, cfg.task,
                        seed=cfg.seed)
  if device.startswith("cuda"):
    torch.cuda.reset_peak_memory_stats()
    before = torch.cuda.memory_allocated()
  else:
    before = resident("VmRSS")
    reset_peak()
  rows, steps, start = [], 0, time.perf_counter()
  while steps < args.steps:
    stats = distiller.iterate()
    steps += args.horizon * args.envs
    row = {"env_steps": steps, "action_error": stats["distill/action_error"],
           "object_pos_error_cm": stats["distill/object_pos_error_cm"]}
    if args.task == TOY and (len(rows) + 1) % args.eval_every == 0:
      row["student_return"] = toy_return(distiller.student)
    rows.append(row)
    print(schedule, fmt(row), flush=True)  # as it goes: a grasp smoke run takes minutes per iteration on a CPU
  peak = (torch.cuda.max_memory_allocated() - before) if device.startswith("cuda") else resident("VmHWM") - before
  rows[-1]["peak_mib"] = peak / 2 ** 20
  rows[-1]["wall_s"] = time.perf_counter() - start
  print(schedule, fmt({k: rows[-1][k] for k in ("env_steps", "peak_mib", "wall_s")}), flush=True)
  if hasattr(envs, "close"):
    envs.close()
  return rows


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--task", default=TOY)
  parser.add_argument("--teacher", type=Path, default=None, help="default on the toy: its scripted teacher")
  parser.add_argument("--envs", type=int, default=32)
  parser.add_argument("--steps", type=int, default=320, help="env steps (all envs) per schedule")
  parser.add_argument("--horizon", type=int, default=8)
  parser.add_argument("--eval-every", type=int, default=5, help="iterations between toy return evaluations")
  parser.add_argument("--device", default="cpu")
  parser.add_argument("--schedules", nargs="+", default=["step", "buffer"], choices=["step", "buffer"],
                      help="which to run, in this order (one per process makes the CPU peak RSS comparable)")
  parser.add_argument("extra", nargs="*", help="more `disagg distill` flags, after --")
  args = parser.parse_args()
  with tempfile.TemporaryDirectory() as tmp:
    teacher = args.teacher or scripted_toy_teacher(Path(tmp) / "teacher.pt")
    for schedule in args.schedules:
      run(schedule, args, teacher, args.device)


if __name__ == "__main__":
  main()
