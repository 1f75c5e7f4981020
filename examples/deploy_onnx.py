"""Run an exported actor with onnxruntime one control step at a time, as a robot would.

    disagg train --task Disagg-Toy-PixelReach --num-envs 64 --iterations 30 --device cpu --log-dir runs/reach
    disagg export --checkpoint runs/reach/last.pt --format onnx --out out/reach
    python examples/deploy_onnx.py out/reach --toy Disagg-Toy-PixelReach   # the toy stands for the robot
    python examples/deploy_onnx.py out/reach                               # any export: made-up sensor readings

Running the policy needs only numpy, onnxruntime and the folder `disagg export` wrote: export.json names
each input (an observation group in its env dtype, then the LSTM state h, c [layers, N, hidden]) and
output (action, any extra predictions, h_out, c_out). The state is the caller's: feed each step's h_out,
c_out back as the next step's h, c, and zero an env's column where its episode starts. `--toy` borrows
one of disagg's toy tasks (an env group in PyTorch) to stand for the robot and its camera.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import onnxruntime

STATE = ("h", "c")


class Actor:
  """The exported actor and its LSTM state for `envs` robots: call it once per control step."""

  def __init__(self, folder: Path, envs: int) -> None:
    self.info = json.loads((folder / "export.json").read_text())
    self.session = onnxruntime.InferenceSession(str(folder / self.info["file"]), providers=["CPUExecutionProvider"])
    self.observed = [i for i in self.info["inputs"] if i["name"] not in STATE]
    self.state = {i["name"]: np.zeros([envs if d == "N" else d for d in i["shape"]], np.float32)
                  for i in self.info["inputs"] if i["name"] in STATE}  # [layers, envs, hidden] each
    self.outputs = [o["name"] for o in self.info["outputs"]]

  def start_episodes(self, envs) -> None:
    """The envs (a bool mask or indices) whose next step begins an episode: their state is zeroed."""
    for x in self.state.values():
      x[:, envs] = 0.0

  def __call__(self, obs: dict[str, np.ndarray]) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Observation groups [envs, ...] -> actions [envs, A] clipped as in training, and the extra outputs."""
    feed = {i["name"]: np.ascontiguousarray(obs[i["name"]], dtype=i["dtype"]) for i in self.observed}
    out = dict(zip(self.outputs, self.session.run(self.outputs, feed | self.state)))
    self.state = {k: out.pop(f"{k}_out") for k in self.state}
    action, clip = out.pop("action"), self.info["action_clip"]
    return (np.clip(action, -clip, clip) if clip > 0 else action), out


def run_toy(actor: Actor, task: str, envs: int, steps: int, seed: int) -> None:
  import torch

  from disagg.tasks.toy import TOY_TASKS

  env = TOY_TASKS[task](envs, seed=seed)
  obs, returns = env.reset(), []
  for _ in range(steps):
    action, _ = actor({k: v.numpy() for k, v in obs.items()})
    batch = env.step(torch.from_numpy(action))
    actor.start_episodes(batch.done.numpy())
    returns += batch.episode_return[batch.done].tolist()
    obs = batch.obs
  print(f"{task}: {len(returns)} episodes over {steps} steps of {envs} envs, mean return {np.mean(returns):.3f}")


def row(x: np.ndarray) -> str:
  return " ".join(f"{v:+.3f}" for v in x.ravel())


def run_made_up(actor: Actor, envs: int, steps: int, episode_length: int, seed: int) -> None:
  """Random readings of each input's dtype and shape; every env restarts every `episode_length` steps."""
  rng = np.random.default_rng(seed)
  for t in range(steps):
    if t % episode_length == 0:
      actor.start_episodes(np.arange(envs))
    obs = {}
    for i in actor.observed:
      shape = [envs, *i["shape"][1:]]
      high = {"uint16": 2000, "uint8": 256}.get(i["dtype"])
      obs[i["name"]] = rng.integers(0, high, shape) if high else rng.standard_normal(shape)
    action, extras = actor(obs)
    print(f"step {t:3d}  env 0: action {row(action[0])}" + "".join(f"  {k} {row(v[0])}" for k, v in extras.items()))


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("folder", type=Path, help="what `disagg export --format onnx --out FOLDER` wrote")
  parser.add_argument("--toy", help="a disagg toy task to act in (Disagg-Toy-PixelReach, Disagg-Toy-Memory)")
  parser.add_argument("--envs", type=int, default=16, help="robots (envs) stepped together")
  parser.add_argument("--steps", type=int, default=80, help="control steps")
  parser.add_argument("--episode-length", type=int, default=10, help="steps between restarts without --toy")
  parser.add_argument("--seed", type=int, default=0)
  args = parser.parse_args()
  actor = Actor(args.folder, args.envs)
  if args.toy:
    run_toy(actor, args.toy, args.envs, args.steps, args.seed)
  else:
    run_made_up(actor, args.envs, args.steps, args.episode_length, args.seed)


if __name__ == "__main__":
  main()
