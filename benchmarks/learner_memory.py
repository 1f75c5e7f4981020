"""Learner bytes per environment: our storage vs the layout peers use, plus one PPO mini-batch's activations.

Ours: observations in env dtype (uint16 depth), LSTM (h, c) only at each sequence start, mini-batches
gathered by env index. Peers (rsl_rl / rl_games through Isaac Lab): float32 observations and an LSTM
state stored at every step, and recurrent mini-batches built as padded float32 copies of the observations.
Activations are the tensors autograd saves for the backward of one mini-batch (measured with
saved-tensor hooks), divided by its env count, and are the same network for both.

  python benchmarks/learner_memory.py                 # CPU: storage and activations per env
  python benchmarks/learner_memory.py --device cuda   # also torch.cuda.max_memory_allocated, 1024 envs
"""

from __future__ import annotations

import argparse
import time

import torch

from disagg.envs.spec import EnvGroup, EnvSpec, ObsSpec
from disagg.rl import Learner, LearnerCfg, PPOCfg
from disagg.rl.storage import RolloutStorage

RESOLUTIONS = {"80x60": (60, 80), "160x120": (120, 160), "320x240": (240, 320)}
PROPRIO, PRIVILEGED, ACTIONS = 75, 50, 11  # the Depth grasp task's group sizes


def depth_spec(num_envs: int, height: int, width: int, image_dtype: str = "uint16") -> EnvSpec:
  return EnvSpec(obs=(ObsSpec("proprio", (PROPRIO,), "float32"), ObsSpec("privileged", (PRIVILEGED,), "float32"),
                      ObsSpec("depth", (1, height, width), image_dtype)),
                 action_dim=ACTIONS, num_envs=num_envs, episode_length=600)


class FakeDepthEnvs(EnvGroup):
  """Random observations of the Depth task's shapes, so the learner can run without a simulator."""

  def __init__(self, spec: EnvSpec, device) -> None:
    self.spec, self.device = spec, torch.device(device)

  def _obs(self):
    n = self.spec.num_envs
    out = {"proprio": torch.randn(n, PROPRIO, device=self.device),
           "privileged": torch.randn(n, PRIVILEGED, device=self.device)}
    h, w = self.spec.group("depth").shape[1:]
    out["depth"] = torch.randint(500, 1300, (n, 1, h, w), device=self.device).to(torch.uint16)
    return out

  def reset(self):
    return self._obs()

  def step(self, actions):
    from disagg.envs.spec import StepBatch

    n = self.spec.num_envs
    zeros = torch.zeros(n, dtype=torch.bool, device=self.device)
    return StepBatch(obs=self._obs(), reward=torch.zeros(n, device=self.device), terminated=zeros, truncated=zeros,
                     episode_return=torch.zeros(n, device=self.device), episode_length=torch.zeros(n, dtype=torch.long,
                     device=self.device), episode_success=zeros)

  def close(self):
    pass


def activation_bytes(learner: Learner, envs_in_batch: int) -> tuple[int, int]:
  """(saved-for-backward bytes, gathered observation bytes) of one mini-batch of `envs_in_batch` envs."""
  storage = learner.storage
  batch = storage.sequences(torch.arange(envs_in_batch, device=storage.device))
  gathered = sum(t.numel() * t.element_size() for t in batch["obs"].values())
  weights = {p.untyped_storage().data_ptr() for p in learner.policy.parameters()}
  storages: dict[int, int] = {}

  def pack(t):  # count each saved storage once, and not the weights autograd keeps references to
    ptr = t.untyped_storage().data_ptr()
    if ptr not in weights:
      storages[ptr] = t.untyped_storage().nbytes()
    return t

  with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
    mean, value = learner.ppo.evaluate(batch)
    (mean.square().mean() + value.square().mean()).backward()
  learner.policy.zero_grad(set_to_none=True)
  return sum(storages.values()), gathered


def peer_storage_bytes(spec_f32: EnvSpec, horizon: int, state_shapes) -> int:
  """Float32 observations and an LSTM state at every step (sequence length 1 keeps one per step)."""
  groups = spec_f32.names
  return RolloutStorage(spec_f32, groups, horizon, 1, state_shapes, "meta").nbytes()


def measure(h: int, w: int, args, device, recompute: bool) -> dict[str, float]:
  """Per-env bytes of our learner and of the peer layout at one resolution."""
  spec = depth_spec(args.num_envs, h, w)
  cfg = LearnerCfg(ppo=PPOCfg(horizon=args.horizon, seq_len=args.horizon))
  cfg.model.recompute_encoder = recompute
  learner = Learner(FakeDepthEnvs(spec, device), cfg, device)
  learner.rollout()
  batch_envs = args.num_envs // args.num_minibatches
  saved, gathered = activation_bytes(learner, batch_envs)
  states = {k: (c.layers, c.hidden) for k, c in (("actor", learner.policy.actor_core),
                                                ("critic", learner.policy.critic_core))}
  peer_spec = depth_spec(args.num_envs, h, w, image_dtype="float32")
  padded = sum(s.nbytes for s in peer_spec.obs) * args.horizon * batch_envs  # padded float32 copy of the batch
  n = args.num_envs
  return {"storage": learner.storage.nbytes() / n, "activations": (saved + gathered) / n,
          "peer_storage": peer_storage_bytes(peer_spec, args.horizon, states) / n, "saved": saved / n,
          "peer_activations": (saved + padded) / n}


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--device", default="cpu")
  parser.add_argument("--num-envs", type=int, default=16, help="envs of the CPU measurement (bytes scale linearly)")
  parser.add_argument("--num-minibatches", type=int, default=4, help="PPO mini-batches (a mini-batch is N/M envs)")
  parser.add_argument("--horizon", type=int, default=16)
  parser.add_argument("--gpu-envs", type=int, default=1024, help="envs of the GPU peak-memory run (160x120)")
  args = parser.parse_args()
  device = "cuda:0" if args.device == "cuda" else args.device
  mib = 2 ** 20

  print(f"learner MiB per env on {device}: storage + activations of one PPO mini-batch (N/{args.num_minibatches} "
        f"envs) / N; paper depth model (CNN [16,32,64,128] -> LSTM 2x1024 -> MLP [512,512,256]; critic LSTM "
        f"1024 -> MLP [1024,512]), horizon {args.horizon}")
  print("| resolution | ours storage | ours activations | ours total | peers storage | peers activations | "
        "peers total | ours / peers | ours without encoder recompute / peers |")
  print("|---|---|---|---|---|---|---|---|---|")
  for name, (h, w) in RESOLUTIONS.items():
    lean = measure(h, w, args, device, recompute=True)
    full = measure(h, w, args, device, recompute=False)
    ours = lean["storage"] + lean["activations"]
    ours_full = full["storage"] + full["activations"]
    peers = full["peer_storage"] + full["peer_activations"]
    print(f"| {name} | {lean['storage'] / mib:.3f} | {lean['activations'] / mib:.3f} | {ours / mib:.3f} | "
          f"{full['peer_storage'] / mib:.3f} | {full['peer_activations'] / mib:.3f} | {peers / mib:.3f} | "
          f"{ours / peers:.3f} | {ours_full / peers:.3f} |")
  if device.startswith("cuda"):
    spec = depth_spec(args.gpu_envs, 120, 160)
    learner = Learner(FakeDepthEnvs(spec, device), LearnerCfg(ppo=PPOCfg(horizon=args.horizon)), device)
    torch.cuda.synchronize()
    torch.cuda.reset_peak_memory_stats()
    start = time.perf_counter()
    learner.iterate(1)
    torch.cuda.synchronize()
    print(f"\n{torch.cuda.get_device_name(0)}: one full iteration, {args.gpu_envs} envs, 160x120: "
          f"max_memory_allocated {torch.cuda.max_memory_allocated() / 2**30:.2f} GiB, "
          f"{time.perf_counter() - start:.2f} s")


if __name__ == "__main__":
  main()
