"""Student learner bytes per env in distillation: the buffer (uint8 stereo pairs, float labels, LSTM states at
sequence starts) plus one mini-batch (gather its sequences, forward and backward of the student over its
L x B frames of both views), measured as a peak, for the default (DextrAH-RGB's stereo ResNet-18 +
transformer), the paper-sized CNN and the GroupNorm ResNet-18 encoders. `--schedule step` measures
DextrAH-RGB's update instead: no buffer, one step of all N envs forward and backward (horizon 1, one
mini-batch), so the per-env cost is the slope alone.

The method is `benchmarks/learner_memory.py`'s: on CUDA `torch.cuda.max_memory_allocated` above what is
allocated before the step; on CPU a fresh process per setting reads its peak resident memory (VmHWM, reset
through /proc/self/clear_refs just before the step) above its resident memory just before, with glibc's mmap
threshold fixed so freed blocks go back at once. The mini-batch's per-env cost is the slope over two
mini-batch sizes (weights, gradients, Adam's moments, allocator pools and the live encoder chunk cancel); the
intercept is printed as the fixed part. A learner of N envs in M mini-batches then holds, per env,
buffer / N + slope / M.

  python benchmarks/distill_memory.py                        # CPU, 160x120, dextrah, cnn and resnet18
  python benchmarks/distill_memory.py --schedule step --encoders dextrah
  python benchmarks/distill_memory.py --device cuda
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import subprocess
import sys

import torch

from disagg.capacity.measure import MMAP_THRESHOLD, reset_peak, resident
from disagg.envs.spec import EnvSpec, ObsSpec
from disagg.rl.distill_storage import DistillStorage
from disagg.rl.student import Student, StudentCfg

RESOLUTIONS = {"80x60": (60, 80), "160x120": (120, 160), "320x240": (240, 320)}
PROPRIO, ACTIONS, OBJECT_POS = 75, 11, 3  # the StereoRGB grasp task's sizes
MIB = 2 ** 20


def stereo_spec(num_envs: int, height: int, width: int) -> EnvSpec:
  return EnvSpec(obs=(ObsSpec("proprio", (PROPRIO,), "float32"), ObsSpec("stereo_rgb", (2, 3, height, width), "uint8"),
                      ObsSpec("object_pos", (OBJECT_POS,), "float32")),
                 action_dim=ACTIONS, num_envs=num_envs, episode_length=600)


def run_child(encoder: str, resolution: str, envs: int, minibatch_envs: int, horizon: int, device: str,
              encoder_chunk: int | None) -> dict:
  """This process's measurement: a student and the buffer of `envs` envs, one mini-batch of `minibatch_envs`."""
  torch.manual_seed(0)
  height, width = RESOLUTIONS[resolution]
  spec = stereo_spec(envs, height, width)
  cfg = StudentCfg(encoder=encoder)
  if encoder_chunk is not None:
    cfg.model.encoder_chunk = encoder_chunk
  student = Student(spec, cfg, ("proprio", "stereo_rgb"), OBJECT_POS).to(device)
  core = student.core
  storage = DistillStorage(spec, student.actor_groups, {"teacher_mean": ACTIONS, "teacher_log_std": ACTIONS,
                                                        "object_pos": OBJECT_POS}, horizon, horizon,
                           (core.layers, core.hidden), device)
  for t in storage.tensors():
    if t.dtype == torch.uint8:
      t.random_(0, 256)
    elif t.is_floating_point():
      t.normal_()
  optimizer = torch.optim.Adam(student.parameters(), lr=1e-4)

  def step(b: int) -> None:
    batch = storage.sequences(torch.arange(b, device=device))
    length, width_ = batch["starts"].shape
    x = student.features({g: x.flatten(0, 1) for g, x in batch["obs"].items()}).view(length, width_, -1)
    mean, aux = student.sequence(x, batch["state"], batch["starts"])
    labels = batch["labels"]
    loss = (mean - labels["teacher_mean"]).square().mean() + (aux - labels["object_pos"]).norm(dim=-1).mean()
    loss.backward()

  step(1)  # Adam's moments exist before the measured step, and the kernels have run once
  optimizer.step()
  optimizer.zero_grad(set_to_none=True)
  gc.collect()
  out = {"encoder": encoder, "envs": envs, "minibatch_envs": minibatch_envs, "storage_bytes": storage.nbytes(),
         "weights_bytes": 3 * sum(p.numel() * p.element_size() for p in student.parameters())}
  if torch.device(device).type == "cuda":
    torch.cuda.synchronize()
    before = torch.cuda.memory_allocated()
    torch.cuda.reset_peak_memory_stats()
    step(minibatch_envs)
    torch.cuda.synchronize()
    out["minibatch_peak_bytes"] = torch.cuda.max_memory_allocated() - before
  else:
    before = resident("VmRSS")
    reset_peak()
    step(minibatch_envs)
    out["minibatch_peak_bytes"] = resident("VmHWM") - before
  return out


def measure(encoder: str, resolution: str, envs: int, minibatch_envs: int, horizon: int, device: str,
            encoder_chunk: int | None) -> dict:
  args = dict(encoder=encoder, resolution=resolution, envs=envs, minibatch_envs=minibatch_envs, horizon=horizon,
              device=device, encoder_chunk=encoder_chunk)
  if torch.device(device).type == "cuda":
    out = run_child(**args)
    torch.cuda.empty_cache()
    return out
  env = os.environ | {"MALLOC_MMAP_THRESHOLD_": str(MMAP_THRESHOLD)}
  done = subprocess.run([sys.executable, __file__, "--child", json.dumps(args)], env=env, capture_output=True, text=True)
  last = done.stdout.strip().splitlines()[-1] if done.stdout.strip() else ""
  if done.returncode != 0 or not last.startswith("{"):
    raise RuntimeError(f"measuring {args} failed (exit {done.returncode}):\n{done.stderr[-3000:]}")
  return json.loads(last)


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--device", default="cpu")
  parser.add_argument("--resolution", default="160x120", choices=list(RESOLUTIONS))
  parser.add_argument("--encoders", nargs="+", default=["dextrah", "cnn", "resnet18"],
                      choices=["dextrah", "cnn", "resnet18"])
  parser.add_argument("--schedule", default="buffer", choices=["buffer", "step"],
                      help="step: DextrAH-RGB's update (no buffer; --horizon 1 --num-minibatches 1 implied)")
  parser.add_argument("--sizes", type=int, nargs=2, default=(2, 4), help="mini-batch envs of the slope")
  parser.add_argument("--num-minibatches", type=int, default=4)
  parser.add_argument("--horizon", type=int, default=16)
  parser.add_argument("--encoder-chunk", type=int, default=8,
                      help="frames per recompute chunk of the table; the slope sees the per-env part "
                           "only where the mini-batch outgrows one chunk")
  parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
  args = parser.parse_args()
  if args.child is not None:
    print(json.dumps(run_child(**json.loads(args.child))))
    return
  small, large = args.sizes
  if args.schedule == "step":
    args.horizon, args.num_minibatches = 1, 1
  if not 1 <= small < large:
    raise SystemExit(f"--sizes {small} {large}: need 1 <= small < large")
  device = "cuda:0" if args.device == "cuda" else args.device
  where = torch.cuda.get_device_name(0) if device.startswith("cuda") else \
    f"cpu ({platform.processor() or platform.machine()}, {os.cpu_count()} cores)"
  method = "max_memory_allocated" if device.startswith("cuda") else "peak RSS above the step's baseline, a fresh process per setting"
  model = StudentCfg().model
  print(f"student learner MiB per env on {where} ({method}); {args.resolution} stereo RGB (uint8), {args.schedule} "
        f"schedule, horizon {args.horizon}, the student's default sizes ({model.actor_rnn_layers} x "
        f"{model.actor_rnn_hidden} LSTM, MLP {list(model.actor_mlp)}); slope over mini-batches "
        f"of {small} and {large} envs; total = buffer / N + mini-batch slope / {args.num_minibatches}; "
        f"encoder chunk {args.encoder_chunk or 'default'}")
  print("| encoder | buffer per env | mini-batch per env (slope) | total per env | mini-batch fixed | weights + Adam |")
  print("|---|---|---|---|---|---|")
  for encoder in args.encoders:
    rows = [measure(encoder, args.resolution, b * args.num_minibatches, b, args.horizon, device, args.encoder_chunk)
            for b in (small, large)]
    slope = (rows[1]["minibatch_peak_bytes"] - rows[0]["minibatch_peak_bytes"]) / (large - small)
    storage = rows[0]["storage_bytes"] / rows[0]["envs"] if args.schedule == "buffer" else 0.0
    fixed = rows[0]["minibatch_peak_bytes"] - slope * small
    print(f"| {encoder} | {storage / MIB:.3f} | {slope / MIB:.3f} | {(storage + slope / args.num_minibatches) / MIB:.3f} "
          f"| {fixed / MIB:.0f} | {rows[0]['weights_bytes'] / MIB:.0f} |", flush=True)


if __name__ == "__main__":
  main()
