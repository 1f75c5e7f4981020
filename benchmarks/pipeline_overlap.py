"""What `--pipeline 2` hides: rollout time per step with 1 and 2 phases against a simulator of known cost.

The simulator rank serves envs whose step *sleeps* for a set time (scaled by the envs it steps, as a
GPU batch would), so it takes no CPU from the learner: it stands for a simulator on its own device.
The learner is the real one (paper-sized CNN -> LSTM policy, `RemoteEnvs`, storage) and runs whole
rollouts; the figure is rollout seconds per step and the part of it spent waiting in `receive`.
With one phase a step costs about inference + simulation; with two, about max(inference, simulation)
plus the per-message overheads, when both halves cost half.

  python benchmarks/pipeline_overlap.py --num-envs 256 --sim-ms 0 50 100 200
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from datetime import timedelta

import torch
import torch.distributed as dist

from disagg.envs.spec import EnvGroup, EnvSpec, ObsSpec, StepBatch


def spec(n: int) -> EnvSpec:
  return EnvSpec(obs=(ObsSpec("proprio", (75,), "float32"), ObsSpec("privileged", (50,), "float32"),
                      ObsSpec("depth", (1, 60, 80), "uint16")), action_dim=11, num_envs=n, episode_length=600)


class SleepingEnvs(EnvGroup):
  """Fixed observations; each step sleeps `seconds` (no CPU used)."""

  def __init__(self, n: int, seconds: float) -> None:
    self.spec, self.device, self.seconds = spec(n), torch.device("cpu"), seconds
    zeros = torch.zeros(n, dtype=torch.bool)
    self.batch = StepBatch(obs={"proprio": torch.randn(n, 75), "privileged": torch.randn(n, 50),
                                "depth": torch.randint(500, 1300, (n, 1, 60, 80)).to(torch.uint16)},
                           reward=torch.zeros(n), terminated=zeros, truncated=zeros, episode_return=torch.zeros(n),
                           episode_length=torch.zeros(n, dtype=torch.long), episode_success=zeros)

  def reset(self):
    return self.batch.obs

  def step(self, actions):
    time.sleep(self.seconds)
    return self.batch


def rank_main(rank: int, n: int, phases: int, sim_ms: float, rollouts: int, horizon: int) -> None:
  from disagg.rl.learner import Learner, LearnerCfg
  from disagg.rl.ppo import PPOCfg
  from disagg.runtime.remote import RemoteEnvs
  from disagg.runtime.sim_worker import run_sim

  dist.init_process_group("gloo", rank=rank, world_size=2, timeout=timedelta(seconds=600))
  if rank == 1:
    part = n // phases
    run_sim([SleepingEnvs(part, sim_ms / 1e3 * part / n) for _ in range(phases)], 0, "cpu")
  else:
    envs = RemoteEnvs((1,), "cpu", "cpu", step_timeout=600, phases=phases)
    learner = Learner(envs, LearnerCfg(ppo=PPOCfg(horizon=horizon)), "cpu")
    learner.rollout()  # warm-up
    start, waited = time.perf_counter(), 0.0
    for _ in range(rollouts):
      waited += learner.rollout()["perf/receive_s"]
    per_step = (time.perf_counter() - start) / (rollouts * horizon)
    print(f"| {n} | {sim_ms:g} | {phases} | {per_step * 1e3:.1f} | {waited / (rollouts * horizon) * 1e3:.1f} |",
          flush=True)
    envs.close()
  dist.destroy_process_group()


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--num-envs", type=int, default=256)
  parser.add_argument("--sim-ms", type=float, nargs="+", default=[0.0, 50.0, 100.0, 200.0],
                      help="simulated step time of all the sim's envs, ms")
  parser.add_argument("--rollouts", type=int, default=2)
  parser.add_argument("--horizon", type=int, default=16)
  parser.add_argument("--rank", type=int, default=None, help=argparse.SUPPRESS)
  parser.add_argument("--phases", type=int, default=1, help=argparse.SUPPRESS)
  args = parser.parse_args()
  if args.rank is not None:
    rank_main(args.rank, args.num_envs, args.phases, args.sim_ms[0], args.rollouts, args.horizon)
    return
  from disagg.runtime.launch import free_port

  print(f"rollout per step, 1 sleeping sim + 1 learner (gloo, CPU, {os.cpu_count()} cores, torch "
        f"{torch.get_num_threads()} threads), Depth 80x60, paper-sized policy, mean of {args.rollouts} rollouts "
        f"of {args.horizon} after one warm-up")
  print("| envs | sim step ms | phases | rollout ms / step | of which waiting in receive ms |")
  print("|---|---|---|---|---|")
  sys.stdout.flush()
  for sim_ms in args.sim_ms:
    for phases in (1, 2):
      env = {**os.environ, "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(free_port())}
      cmd = [sys.executable, __file__, "--num-envs", str(args.num_envs), "--sim-ms", str(sim_ms), "--rollouts",
             str(args.rollouts), "--horizon", str(args.horizon), "--phases", str(phases), "--rank"]
      procs = [subprocess.Popen([*cmd, str(r)], env=env) for r in range(2)]
      for p in procs:
        p.wait()


if __name__ == "__main__":
  main()
