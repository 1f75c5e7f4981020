"""Teach a grasp policy the carry it lacks: DAgger of its actor toward the carry expert.

A State policy that lifts the object but holds it away from the goal (the PPO valley's far side: the lift pays
3 per step, the paper's object-to-goal term 0.1 there, docs/benchmarks.md "The carry") is fine-tuned by
imitation: the expert (`tasks/grasp/carry_expert.py`) is the policy's own frozen action mean until the object is
lifted, then a palm command that carries it over the goal and holds it with the grip that lifted it. Each
round rolls out --num-envs worlds for one episode length on the task as `disagg eval` runs it (randomization at
--adr, the 2 s success hold, episodes ending on it), the expert driving a share of the worlds (--expert-share,
falling round by round; 0 after its list) and the policy the rest, the policy's own learned noise (times
--noise-scale) on --noisy-share of them; every step of every world is labelled with the expert's action
(DAgger: the states are those the policy itself reaches), added to the rounds' data, and the actor's MLP is
fitted to all of it (Adam, mean squared error of the action means, none where the label sits on the box's
edge and the mean beyond it: the env clips both alike). Its normalizers, log-std and critic stay as they
were. Per round it prints the held successes (eval's: 2 s within 0.1 m of the goal, first episode of each
world) of the expert-driven worlds, of the policy's own worlds without and with noise, the median highest lift
and closest object-to-goal distance, and the fit's loss; the last rollout measures the last fit.

Writes --out/round_K.pt (the checkpoint after K fits: the input's contents, its actor replaced, with the
rounds' table under "carry_correction" and the input's own earlier corrections under its "previous"),
--out/last.pt (after the last) and --out/rounds.md, a table; `disagg eval --checkpoint OUT/last.pt` judges it
on the paper's task:

  python benchmarks/carry_correction.py --checkpoint out/grasp_learning/run/last.pt --out out/carry_correction
  disagg eval --checkpoint out/carry_correction/last.pt --num-envs 64 --episodes 64 --adr 0 --device cpu
"""

from __future__ import annotations

import argparse
import copy
import datetime
import json
import sys
import time
from pathlib import Path

import torch
from tqdm import tqdm

from disagg.provenance import commit

SETTLE_S = 1.0
"""The object's resting height is its lowest in an episode's first second (it is dropped onto the table)."""
FITTED = ("actor_mlp.", "mu.")
"""The parameters the correction fits: the actor's MLP and mean head (not its normalizers, log-std or critic)."""


def edge_aware_mse(mean: torch.Tensor, label: torch.Tensor, weight: torch.Tensor | None = None) -> torch.Tensor:
  """Mean squared error of action means [B, A] against labels [B, A] in [-1, 1], with no error where the label
  is on the box's edge and the mean beyond it on that side (the env clips both to the same action); `weight`
  [B]: each sample's weight in the mean (default: equal)."""
  diff = mean - label
  beyond = ((label >= 1.0) & (diff > 0)) | ((label <= -1.0) & (diff < 0))
  err = torch.where(beyond, torch.zeros_like(diff), diff).square()
  if weight is None:
    return err.mean()
  return (weight.unsqueeze(1) * err).sum() / (weight.sum() * err.shape[1])


def fit(student, data: dict[str, torch.Tensor], labels: torch.Tensor, weights: torch.Tensor, optimizer, steps: int,
        batch: int, generator: torch.Generator) -> float:
  """`steps` Adam steps on random mini-batches of `batch` samples of the data (each sample weighted by
  `weights` [S]); the last mini-batch's loss."""
  from disagg.rl.export import zero_state

  student.train()
  device = labels.device
  state, starts = zero_state(student, batch, device), torch.zeros(batch, dtype=torch.bool, device=device)
  loss = torch.zeros(())
  for _ in range(steps):
    idx = torch.randint(0, labels.shape[0], (batch,), generator=generator, device=device)
    mean = student.deploy_step({g: x[idx] for g, x in data.items()}, state, starts)[0]
    loss = edge_aware_mse(mean, labels[idx], weights[idx])
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()
  student.eval()
  return float(loss)


def rollout(envs, env, student, teacher, expert, drive: torch.Tensor, noisy: torch.Tensor, std: torch.Tensor,
            generator: torch.Generator, desc: str):
  """One episode length of every world: the observations of the actor's groups, the expert's labels and whether
  it carried (True) or gave the policy's own action, of every step, and per world its first episode's held
  success, highest lift and closest approach to the goal."""
  from disagg.rl.export import zero_state
  from disagg.tasks.grasp import mdp

  n, device = envs.spec.num_envs, envs.device
  obs = envs.reset()
  expert.reset()
  s_state, t_state = zero_state(student, n, device), zero_state(teacher, n, device)
  starts = torch.ones(n, dtype=torch.bool, device=device)
  seen, labels, carried = {g: [] for g in student.actor_groups}, [], []
  live = torch.ones(n, dtype=torch.bool, device=device)
  success = torch.zeros(n, dtype=torch.bool, device=device)
  rest = mdp.object_pos(env)[:, 2].clone()
  highest = torch.zeros(n, device=device)
  closest = torch.full((n,), float("inf"), device=device)
  for _ in tqdm(range(envs.spec.episode_length), desc=desc, unit="step", leave=False):
    with torch.no_grad():
      teacher_mean, t_state, _ = teacher.deploy_step(obs, t_state, starts)
      student_mean, s_state, _ = student.deploy_step(obs, s_state, starts)
      label = expert(teacher_mean)
    for g in seen:
      seen[g].append(obs[g].clone())
    labels.append(label)
    carried.append(expert.lifted.clone())
    action = torch.where(drive.unsqueeze(1), label, student_mean)
    noise = torch.randn(action.shape, generator=generator, device=device) * std
    action = (action + noisy.unsqueeze(1) * noise).clamp(-1.0, 1.0)
    batch = envs.step(action)
    expert.observe(batch.done)
    starts, obs = batch.done, batch.obs
    success |= live & batch.done & batch.episode_success
    live &= ~batch.done
    pos = mdp.object_pos(env)
    goal = mdp.goal_pos(env, expert.goal)
    rest = torch.where(live, torch.minimum(rest, pos[:, 2]), rest)
    highest = torch.where(live, torch.maximum(highest, pos[:, 2] - rest), highest)
    closest = torch.where(live, torch.minimum(closest, (pos - goal).norm(dim=-1)), closest)
  return ({g: torch.cat(v) for g, v in seen.items()}, torch.cat(labels), torch.cat(carried),
          {"success": success, "highest": highest, "closest": closest})


def counts(mask: torch.Tensor, success: torch.Tensor) -> str:
  """'successes/worlds' among the worlds of `mask` [N]."""
  return f"{int((success & mask).sum())}/{int(mask.sum())}"


def corrected(state: dict, student, rows: list[dict], args: argparse.Namespace) -> dict:
  """The input checkpoint's contents with its actor's fitted weights replaced and the correction's record."""
  out = copy.copy(state)
  weights = student.state_dict()
  out["policy"] = {k: (weights[k].detach().clone() if k.startswith(FITTED) else v) for k, v in state["policy"].items()}
  out["carry_correction"] = {"source": str(args.checkpoint), "rounds": rows, "command": " ".join(sys.argv),
                             "date": datetime.date.today().isoformat(), "commit": commit(),
                             "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
                             "previous": earlier_corrections(state)}
  return out


def earlier_corrections(state: dict) -> list[dict]:
  """The corrections an input checkpoint already went through, oldest first (a correction of a corrected file
  keeps its history)."""
  if "carry_correction" not in state:
    return []
  last = dict(state["carry_correction"])
  return [*last.pop("previous", []), last]


def table(rows: list[dict]) -> str:
  head = ("| round | fits | expert share | expert held | policy held | policy held, noisy | highest lift (median, m) "
          "| closest to goal (median, m) | samples | loss | s |\n" + "|---:" * 11 + "|\n")
  return head + "".join(
    f"| {r['round']} | {r['fits']} | {r['expert_share']:g} | {r['expert']} | {r['policy']} | {r['noisy']} "
    f"| {r['highest_m']:.3f} | {r['closest_m']:.3f} | {r['samples']} | {r['loss']} | {r['seconds']:.0f} |\n"
    for r in rows)


def run(args: argparse.Namespace) -> list[dict]:
  from disagg.config import EvalCfg
  from disagg.envs import LocalEnvs
  from disagg.eval.play import build_view_env, check_view_cfg, load_actor
  from disagg.rl.learner import atomic_save, read_checkpoint_file
  from disagg.tasks.grasp.carry_expert import CarryExpert

  cfg = EvalCfg(checkpoint=args.checkpoint, actions="policy", num_envs=args.num_envs, device=args.device,
                seed=args.seed, episodes=args.num_envs)
  cfg.env.backend = args.backend
  if args.objects is not None:
    cfg.env.objects.num_objects = args.objects
  task = check_view_cfg(cfg, args.checkpoint, "carry_correction")
  if task.action != "palm":
    raise SystemExit(f"--checkpoint {args.checkpoint}: acts with --action {task.action}; the carry expert "
                     "commands the palm actions")
  task.rewards.goal_scale_start, task.carry_assist_gain = None, 0.0  # the paper's task, as eval runs it
  env, _ = build_view_env(cfg, task, play=False)
  env.set_adr_progress(args.adr)
  envs = LocalEnvs(env)
  student = load_actor(args.checkpoint, envs.spec).model.to(envs.device).eval()
  if getattr(student, "recurrent", False) or not hasattr(student, "actor_mlp"):
    raise SystemExit(f"--checkpoint {args.checkpoint}: a recurrent actor or a student; the correction fits a "
                     "feed-forward `disagg train` actor")
  teacher = copy.deepcopy(student).eval().requires_grad_(False)
  state = read_checkpoint_file(args.checkpoint, "--checkpoint")
  expert = CarryExpert(env, task.table.goal, args.gain, args.lift_m, round(SETTLE_S / env.step_dt))
  params = [p for name, p in student.named_parameters() if name.startswith(FITTED)]
  optimizer = torch.optim.Adam(params, lr=args.learning_rate)
  generator = torch.Generator(device=envs.device).manual_seed(args.seed)
  with torch.no_grad():
    std = args.noise_scale * student.action_log_std().exp()  # [A]
  n = args.num_envs
  noisy = torch.arange(n, device=envs.device) >= n - round(n * args.noisy_share)
  data, labels, weights, rows = None, None, None, []
  args.out.mkdir(parents=True, exist_ok=True)
  for k in range(args.rounds + 1):
    share = args.expert_share[k] if k < len(args.expert_share) else 0.0
    drive = torch.rand(n, generator=generator, device=envs.device) < share
    start = time.time()
    seen, label, carried, got = rollout(envs, env, student, teacher, expert, drive, noisy, std, generator,
                               f"round {k}/{args.rounds} rollout")
    data = seen if data is None else {g: torch.cat([data[g], seen[g]]) for g in data}
    labels = label if labels is None else torch.cat([labels, label])
    weight = torch.where(carried, 1.0, args.anchor_weight)
    weights = weight if weights is None else torch.cat([weights, weight])
    row = {"round": k, "fits": k, "expert_share": share, "expert": counts(drive, got["success"]),
           "policy": counts(~drive & ~noisy, got["success"]), "noisy": counts(~drive & noisy, got["success"]),
           "highest_m": float(got["highest"].median()), "closest_m": float(got["closest"].median()),
           "samples": int(labels.shape[0]), "loss": "-"}
    if k < args.rounds:
      row["loss"] = f"{fit(student, data, labels, weights, optimizer, args.fit_steps, args.batch_size, generator):.5f}"
    row["seconds"] = time.time() - start
    rows.append(row)
    print(f"[carry] round {k}: expert share {share:g}, held successes: expert {row['expert']}, policy "
          f"{row['policy']}, noisy policy {row['noisy']} | highest lift {row['highest_m']:.3f} m, closest to goal "
          f"{row['closest_m']:.3f} m (medians) | fit loss {row['loss']} | {row['seconds']:.0f} s", flush=True)
    if k < args.rounds:
      atomic_save(corrected(state, student, rows, args), args.out / f"round_{k + 1}.pt")
  atomic_save(corrected(state, student, rows, args), args.out / "last.pt")
  (args.out / "rounds.md").write_text(table(rows))
  (args.out / "rounds.json").write_text(json.dumps(rows, indent=1))
  print(f"[carry] wrote {args.out / 'last.pt'} (after {args.rounds} fits) and {args.out / 'rounds.md'}")
  return rows


def _share(text: str) -> float:
  value = float(text)
  if not 0.0 <= value <= 1.0:
    raise argparse.ArgumentTypeError(f"{text}: a share in [0, 1]")
  return value


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--checkpoint", type=Path, required=True, help="a State policy with the palm actions")
  parser.add_argument("--out", type=Path, default=Path("out/carry_correction"), help="folder for the checkpoints")
  parser.add_argument("--rounds", type=int, default=1, help="fits (each after a rollout; one more rollout ends)")
  parser.add_argument("--num-envs", type=int, default=32, help="worlds per rollout, one episode length each")
  parser.add_argument("--expert-share", type=_share, nargs="+", default=[1.0, 0.5, 0.25],
                      help="share of the worlds the expert drives in rollouts 0, 1, ... (0 after the list)")
  parser.add_argument("--noisy-share", type=_share, default=0.5, help="share of the worlds acting with noise")
  parser.add_argument("--noise-scale", type=float, default=0.5, help="their noise: the policy's own std times this")
  parser.add_argument("--gain", type=float, default=0.2,
                      help="the expert's horizontal gain: tracked palm + gain x (goal - object) per step")
  parser.add_argument("--lift-m", type=float, default=0.25, help="the expert carries above this lift [m]")
  parser.add_argument("--anchor-weight", type=float, default=1.0,
                      help="weight of the steps before the lift (labelled with the policy's own action) in the fit")
  parser.add_argument("--fit-steps", type=int, default=1500, help="Adam steps per fit")
  parser.add_argument("--batch-size", type=int, default=4096, help="samples per Adam step")
  parser.add_argument("--learning-rate", type=float, default=1e-4, help="Adam's learning rate")
  parser.add_argument("--backend", choices=("mujoco", "warp"), default="mujoco", help="the physics of the rollouts")
  parser.add_argument("--adr", type=_share, default=0.0, help="randomization: an ADR progress in [0, 1]")
  parser.add_argument("--objects", type=int, default=None, help="procedural objects (the checkpoint's if not given)")
  parser.add_argument("--device", default="cpu")
  parser.add_argument("--seed", type=int, default=0)
  args = parser.parse_args(argv)
  for name in ("rounds", "num_envs", "fit_steps", "batch_size"):
    if getattr(args, name) < (0 if name == "rounds" else 1):
      parser.error(f"--{name.replace('_', '-')} {getattr(args, name)}: must be >= {0 if name == 'rounds' else 1}")
  for name in ("noise_scale", "gain", "lift_m", "learning_rate", "anchor_weight"):
    if not getattr(args, name) > 0 and not (name == "noise_scale" and args.noise_scale == 0):
      parser.error(f"--{name.replace('_', '-')} {getattr(args, name)}: must be > 0"
                   + (" (or 0: no noise)" if name == "noise_scale" else ""))
  if args.objects is not None and args.objects < 1:
    parser.error(f"--objects {args.objects}: must be >= 1")
  return args


def main(argv: list[str] | None = None) -> int:
  run(parse_args(argv))
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
