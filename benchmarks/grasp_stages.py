"""Where does a grasp policy stop? The share of episodes that get as far as each stage of the grasp.

One episode per world, the env as trained (`disagg eval`'s: randomization at `--adr`, episodes ending on
time-out, held success or the object leaving the workspace), with a checkpoint's policy, or the scripted
grasp / random actions as references. Per episode it records, over its steps:

  reach    the farthest palm/fingertip point within --reach-m of the object centre (the reach term's distance)
  contact  a fingertip pressing on the object (> --contact-n N; a sensor that filters out the table's contacts)
  lift     the object --lift-m above where it rested after landing (its lowest height in the first second)
  carry    the object within --carry-m of the goal
  success  the object within the success threshold of the goal (`success/instant`'s flag)

and prints the share of episodes reaching each stage, with the median closest hand distance, the median
time in contact and the median highest lift. It also splits the steps by where the object and hand are at
each one (far: hand beyond --reach-m; near: within it, object not lifted; lifted: --lift-m above rest, away
from the goal; carry: within --carry-m of the goal) and prints each phase's share of steps and its mean
reward per step, term by term (weighted, before mjlab's dt scaling): what a learner gains by moving from one
phase to the next. With the palm actions it prints each phase's mean action too (clipped to [-1, 1], the palm
box's x y z roll pitch yaw, then the synergies): whether a policy near the object closes its hand (power curl
toward +1) and raises its palm (z toward +1), as the scripted grasp does.

  python benchmarks/grasp_stages.py --checkpoint out/grasp_learning/run/last.pt --num-envs 16
  python benchmarks/grasp_stages.py --task Disagg-Grasp-KukaAllegro-State --actions oracle --num-envs 16

`--action-noise S` adds N(0, S^2) to every action (`--noise-dims` palm or fingers: to those only), as PPO's
exploration around its mean: how much noise the scripted grasp survives is how much a learner's initial
std may be for the lift to be seen at all:

  python benchmarks/grasp_stages.py --task Disagg-Grasp-KukaAllegro-State --actions oracle --num-envs 8 \
      --objects 1 --action-noise 0.37 --noise-dims fingers

`--sample` acts with a checkpoint's policy as training did: its mean plus its own learned std per dim times
noise, AR(1)-correlated as its run's --learner.ppo.noise-correlation (restarting with each episode), clipped
as training sent the actions. It takes none of the manual noise flags:

  python benchmarks/grasp_stages.py --checkpoint docs/grasp_learning_ar/run/last.pt --num-envs 16 --sample

`--critic CHECKPOINT` reads a `disagg train` checkpoint's critic along the episodes, whatever acts (its task
settings are taken when no --checkpoint is given): per phase of the state it sees, its value (denormalized, as
its learner stores values) against the discounted return the episode then realised (its run's gamma and reward
scale; a time-out or the last measured step bootstraps with the critic's value, as the learner's targets do;
beside it the return the episode paid alone, without that bootstrap). Episodes then end as in training (a
success only after `--hold-s`, 10 s, so not within a 10 s episode), unless --hold-s says otherwise. Where
value and return part is where the critic has not learned what the next phase pays. Beside them: the tracked
palm height minus the palm's (how far the pose controller lags) and the palm's and fingertips' forces on the
object:

  python benchmarks/grasp_stages.py --actions oracle --critic out/grasp_learning/run/last.pt --num-envs 16

`--carry-assist` (palm actions) adds to a world's palm x and y actions, once its object is --carry-after-m
above rest, a shift that integrates the object's horizontal offset from the goal (--carry-gain per second, in
the palm box's action units, clipped to the box; the height stays the policy's): the policy's own grasp,
fingers and lift with its palm walked over the goal, which says whether the grasp it learned would hold the
object on the way, i.e. whether only the palm's horizontal command stands between its lift and a success:

  python benchmarks/grasp_stages.py --checkpoint out/grasp_learning/run/last.pt --num-envs 16 --carry-assist

`--demo-starts FILE` starts every episode from the file's recorded states (benchmarks/record_demo_starts.py;
`--demo-stage` picks one stage of them: descending, closing, closed or lifted) instead of the task's reset,
as the demo-start curriculum does: how far a policy gets from each step of the scripted grasp. The summary's
median closest object-to-goal distance says how near the goal a lifted object was carried:

  python benchmarks/grasp_stages.py --checkpoint out/grasp_learning/run/last.pt --num-envs 16 \
      --demo-starts examples/demo_starts/cuboid_to_goal.pt --demo-stage closing
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
from pathlib import Path

import torch
from tqdm import tqdm

STAGES = ("reach", "contact", "lift", "carry", "success")
PHASES = ("far", "near", "lifted", "carry")
NOISE_DIMS = {"all": slice(None), "palm": slice(0, 6), "fingers": slice(6, None)}
"""--noise-dims -> the palm actions' dims it adds noise to (6 palm pose, then the 5 synergies)."""
PALM_DIMS = ("x", "y", "z", "roll", "pitch", "yaw")
"""The palm actions' first 6 dims (the commanded pose in its box); the synergies follow."""
SETTLE_S = 1.0
"""The object's resting height is its lowest in the episode's first second (it is dropped onto the table)."""
DEMO_STAGES = ("all", "descending", "closing", "closed", "lifted")
"""--demo-stage: the recorded stages (benchmarks/record_demo_starts.py), or all of them."""
MANUAL_NOISE = {"action_noise": 0.0, "noise_dims": "all", "noise_correlation": 0.0}
"""The manual noise flags (as argparse names them) and what each is when not given; `--sample` takes none."""


class CriticProbe:
  """A `disagg train` checkpoint's critic as its learner reads it: each step's value of the observations,
  denormalized as the learner stores values, with its run's gamma and reward scale."""

  def __init__(self, policy, value_norm, gamma: float, reward_scale: float, n: int, device) -> None:
    self.policy, self.value_norm, self.gamma, self.reward_scale = policy, value_norm, gamma, reward_scale
    self.state = policy.initial_state(n, device)

  @classmethod
  def from_checkpoint(cls, path: Path, n: int, device) -> "CriticProbe":
    from disagg.rl.normalizers import RunningNorm
    from disagg.rl.teacher import frozen_policy, read_checkpoint

    state = read_checkpoint(path, "--critic")
    ppo = state["config"]["ppo"]
    value_norm = None
    if ppo["normalize_value"]:
      value_norm = RunningNorm(())
      value_norm.load_state_dict(state["ppo"]["value_norm"])
      value_norm = value_norm.to(device)
    return cls(frozen_policy(state, device), value_norm, float(ppo["gamma"]), float(ppo["reward_scale"]), n, device)

  @torch.no_grad()
  def __call__(self, obs: dict[str, torch.Tensor], starts: torch.Tensor) -> torch.Tensor:
    """[N] the value of `obs` (its recurrent state restarting where `starts`), denormalized."""
    _, value, self.state = self.policy.act(obs, self.state, starts)
    return self.value_norm.denormalize(value) if self.value_norm is not None else value


def discounted_returns(rewards: torch.Tensor, values: torch.Tensor, terminated: torch.Tensor,
                       truncated: torch.Tensor, last_value: torch.Tensor, gamma: float) -> torch.Tensor:
  """[T, N] the discounted return realised from each step, folded as the learner folds its targets: a time-out
  adds gamma x the value of the step it ended on (rsl_rl's bootstrap), a termination nothing, and an episode
  still going after the last step continues with `last_value` [N] (the value of the state it reached)."""
  out = torch.zeros_like(rewards)
  ahead = last_value
  for t in reversed(range(rewards.shape[0])):
    reward = rewards[t] + gamma * values[t] * (truncated[t] & ~terminated[t]).float()
    ahead = reward + gamma * ahead * (~(terminated[t] | truncated[t])).float()
    out[t] = ahead
  return out


class PolicySampler:
  """A checkpoint policy's actions as its training drew them, from the policy's mean [N, A] before the
  clip: mean + std * e_t, e_t the learner's action noise (AR(1) of correlation `rho` [A] inside an episode,
  drawn afresh at its start; independent draws for `rho` None), clipped to +-`clip` (0: no clip)."""

  def __init__(self, std: torch.Tensor, rho: torch.Tensor | None, clip: float, generator: torch.Generator) -> None:
    from disagg.rl.learner import correlated_noise

    self.std, self.rho, self.clip, self.generator = std, rho, clip, generator
    self.correlate = correlated_noise
    self.noise: torch.Tensor | None = None  # [N, A] each env's standardized noise of the last step

  @classmethod
  def from_checkpoint(cls, path: Path, model, clip: float, generator: torch.Generator) -> "PolicySampler":
    """The sampler of `model`'s Gaussian (its learned std) with the noise correlation of the run that saved
    `path` (none in checkpoints older than the flag)."""
    from disagg.rl.learner import read_checkpoint_file
    from disagg.rl.ppo import PPOCfg

    config = read_checkpoint_file(path, "--checkpoint").get("config", {})
    given = tuple(config.get("ppo", {}).get("noise_correlation") or ())
    with torch.no_grad():
      std = model.action_log_std().exp()  # [A]
    rho = PPOCfg(noise_correlation=given).noise_rho(std.shape[-1])
    return cls(std, None if rho is None else rho.to(std.device), clip, generator)

  def __call__(self, mean: torch.Tensor, starts: torch.Tensor) -> torch.Tensor:
    """This step's actions [N, A] for the envs' means and episode starts [N] bool."""
    fresh = torch.randn(mean.shape, generator=self.generator, device=mean.device)
    if self.rho is None or self.noise is None:  # the first step starts every episode
      self.noise = fresh
    else:
      self.noise = torch.where(starts.unsqueeze(-1), fresh, self.correlate(self.noise, fresh, self.rho))
    action = mean + self.noise * self.std
    return action.clamp(-self.clip, self.clip) if self.clip > 0 else action

  def describe(self) -> str:
    rho = "none" if self.rho is None else " ".join(f"{r:g}" for r in self.rho.tolist())
    return (f" sampled from its own Gaussian (std {self.std.min().item():.3g} to {self.std.max().item():.3g}, "
            f"noise correlation {rho})")


def demo_stage_file(path: Path, stage: str, folder: Path) -> Path:
  """`path`'s start states of `stage` (all: the file itself) as a file in `folder`; a SystemExit naming
  --demo-stage when the file holds none of it."""
  from disagg.tasks.grasp.demo_starts import DemoStarts

  try:
    demos = DemoStarts.load(path, num_objects=None)  # the env checks the objects against its own set
  except ValueError as err:
    raise SystemExit(str(err).replace("--env.demo-starts", "--demo-starts")) from None
  if stage == "all":
    return path
  try:
    demos = demos.of_stage(stage)
  except ValueError as err:
    raise SystemExit(f"--demo-stage {stage}: {path} holds none ({str(err).split('(', 1)[1]}") from None
  out = folder / f"{stage}.pt"
  demos.save(out)
  return out


def measure(args: argparse.Namespace) -> dict:
  from disagg.config import EvalCfg
  from disagg.tasks.grasp.carry_assist import CarryAssist
  from disagg.envs import LocalEnvs
  from disagg.eval.evaluate import adr_progress
  from disagg.eval.play import Actor, build_view_env, check_view_cfg
  from disagg.rl.learner import correlated_noise
  from disagg.tasks.grasp import mdp
  from disagg.tasks.grasp.actions import SYNERGY_NAMES
  from disagg.tasks.grasp.env_cfg import EVAL_HOLD_S, OBJECT_CONTACT_SENSOR, PALM_CONTACT_SENSOR, TRAIN_HOLD_S
  from disagg.tasks.grasp.robot import PALM_BODY

  cfg = EvalCfg(task=args.task, checkpoint=args.checkpoint, actions="policy" if args.checkpoint else args.actions,
                num_envs=args.num_envs, device=args.device, seed=args.seed, episodes=args.num_envs)
  if args.objects is not None:
    cfg.env.objects.num_objects = args.objects
  if args.episode_s is not None:
    cfg.env.episode_length_s = args.episode_s
  cfg.env.rewards.hold_s = args.hold_s if args.hold_s is not None else (
    TRAIN_HOLD_S if args.critic is not None else EVAL_HOLD_S)  # the critic's episodes end as its run's did
  if args.demo_starts is not None:  # every reset from the recorded states (the demo curriculum's share at 1)
    folder = Path(tempfile.mkdtemp(prefix="grasp_stages_"))
    cfg.env.demo_starts = str(demo_stage_file(args.demo_starts, args.demo_stage, folder))
    cfg.env.demo_start_fraction = 1.0
  if cfg.checkpoint is not None:
    task = check_view_cfg(cfg, cfg.checkpoint, "grasp_stages")
  else:  # the critic's task, when it reads one
    task = check_view_cfg(cfg, args.critic, "grasp_stages", flag="--critic")
  task.object_contact_sensor = True  # unobserved: the policy sees what it was trained on
  # the paper's task: --demo-starts sets a curriculum level only for its starts, not a run's other terms
  task.rewards.goal_scale_start, task.carry_assist_gain = None, 0.0
  env, _ = build_view_env(cfg, task, play=False)
  env.set_adr_progress(adr_progress(args.adr, None))
  if args.demo_starts is not None:
    env.set_curriculum_level(0, 1)  # before the first reset: every episode starts from a recorded state
    shutil.rmtree(folder)  # the env has read the states
  envs = LocalEnvs(env)
  actor = Actor(cfg, envs, env, task, cfg.checkpoint)
  sampler = None
  if args.sample:
    sampler = PolicySampler.from_checkpoint(cfg.checkpoint, actor.model, actor.clip,
                                            torch.Generator(device=envs.device).manual_seed(args.seed))
  goal = task.table.goal
  n, device = cfg.num_envs, envs.device
  critic = CriticProbe.from_checkpoint(args.critic, n, device) if args.critic is not None else None
  record = {k: [] for k in ("value", "reward", "terminated", "truncated", "phase", "live")}  # per step [N]
  state_phase = torch.zeros(n, dtype=torch.long, device=device)  # [N] the phase of the state acted from
  starts = torch.ones(n, dtype=torch.bool, device=device)  # [N] the critic's recurrent state restarts
  palm_id = env.scene["robot"].find_bodies(PALM_BODY)[0]
  action_term = env.action_manager.get_term(mdp.ACTION_TERM)
  tracks_palm = hasattr(action_term, "tracked_pose")  # the palm actions' pose controller (not the joint actions)
  phase_lag = torch.zeros(len(PHASES), device=device)  # summed tracked - actual palm height, m
  phase_force = torch.zeros(len(PHASES), 2, device=device)  # summed palm, fingertip force on the object, N
  settle_steps = round(SETTLE_S / env.step_dt)
  live = torch.ones(n, dtype=torch.bool, device=device)  # [N] still in its first episode
  reached = {s: torch.zeros(n, dtype=torch.bool, device=device) for s in STAGES}
  closest = torch.full((n,), float("inf"), device=device)  # [N] m
  nearest_goal = torch.full((n,), float("inf"), device=device)  # [N] m, the object's closest to the goal
  rest = torch.full((n,), float("inf"), device=device)  # [N] resting height, m
  highest = torch.zeros(n, device=device)  # [N] highest lift above rest, m
  touching = torch.zeros(n, device=device)  # [N] steps with a fingertip pressing on the object
  terms = env.reward_manager.active_terms
  phase_reward = torch.zeros(len(PHASES), len(terms), device=device)  # summed weighted reward per step
  phase_steps = torch.zeros(len(PHASES), device=device)
  dims, palm_dims = envs.spec.action_dim, len(PALM_DIMS) + len(SYNERGY_NAMES)
  action_names = PALM_DIMS + SYNERGY_NAMES if dims == palm_dims else tuple(f"a{i}" for i in range(dims))
  phase_action = torch.zeros(len(PHASES), dims, device=device)  # summed action ([-1, 1]) per step
  noise = torch.Generator(device=device).manual_seed(args.seed)
  if args.noise_dims != "all" and dims != palm_dims:
    raise SystemExit(f"--noise-dims {args.noise_dims}: needs the palm actions ({palm_dims} dims), not {dims}")
  noise_mask = torch.zeros(dims, device=device)  # [A] 1 where noise is added
  noise_mask[NOISE_DIMS[args.noise_dims]] = 1.0
  rho = args.noise_correlation
  drawn = None  # [N, A] this episode's noise so far (one episode per world: it never restarts)
  assist = None
  if args.carry_assist:
    if dims != palm_dims:
      raise SystemExit(f"--carry-assist: needs the palm actions ({palm_dims} dims), not {dims}")
    assist = CarryAssist(n, action_term.cfg.palm.pos_lo, action_term.cfg.palm.pos_hi, args.carry_gain, device)
  obs = envs.reset()
  steps = envs.spec.episode_length if args.seconds is None else min(envs.spec.episode_length,
                                                                     round(args.seconds / env.step_dt))
  for step in tqdm(range(steps), desc="grasp stages", unit="step"):
    if critic is not None:
      record["value"].append(critic(obs, starts))
      record["phase"].append(state_phase.clone())
      record["live"].append(live.clone())
    starts = actor.starts if sampler is not None else None  # before the step's call: this step's own
    action = actor(obs)
    if sampler is not None:
      action = sampler(actor.mean, starts)
    if args.action_noise > 0:  # PPO's exploration around this mean: N(action, std), clipped by the action box
      fresh = torch.randn(action.shape, generator=noise, device=action.device)
      drawn = fresh if drawn is None else correlated_noise(drawn, fresh, rho)  # as the learner's
      action = action + args.action_noise * noise_mask * drawn
    if assist is not None:
      action = assist(action)
    batch = envs.step(action)
    actor.observe(batch)
    obs = batch.obs
    if critic is not None:
      record["reward"].append(batch.reward * critic.reward_scale)
      record["terminated"].append(batch.terminated.clone())  # mjlab rewrites its flags' buffers in place
      record["truncated"].append(batch.truncated.clone())
    d_hand = mdp._hand_distance(env)  # [N] after the step (for a world just reset: its new episode's: masked)
    z = mdp.object_pos(env)[:, 2]
    d_goal = mdp._goal_distance(env, goal)
    force = env.scene[OBJECT_CONTACT_SENSOR].data.force.norm(dim=-1).amax(dim=-1)  # [N] largest on the object, N
    palm_force = env.scene[PALM_CONTACT_SENSOR].data.force.norm(dim=-1).amax(dim=-1)  # [N] N
    palm_z = env.scene["robot"].data.body_link_pos_w[:, palm_id[0], 2]  # [N] world frame
    lag = action_term.tracked_pose[0][:, 2] - palm_z if tracks_palm else torch.zeros_like(palm_z)  # [N] m
    now = live & ~batch.done
    if step < settle_steps:
      rest = torch.where(now, torch.minimum(rest, z), rest)
    lift = torch.where(torch.isfinite(rest), z - rest, torch.zeros_like(z))
    closest = torch.where(now, torch.minimum(closest, d_hand), closest)
    nearest_goal = torch.where(now, torch.minimum(nearest_goal, d_goal), nearest_goal)
    highest = torch.where(now & (step >= settle_steps), torch.maximum(highest, lift), highest)
    reached["reach"] |= now & (d_hand <= args.reach_m)
    pressing = now & (force > args.contact_n)
    reached["contact"] |= pressing
    touching += pressing.float()
    reached["lift"] |= now & (step >= settle_steps) & (lift >= args.lift_m)
    if assist is not None:
      carried = now & (step >= settle_steps) & (lift >= args.carry_after_m)
      assist.advance(env.step_dt, mdp.goal_pos(env, goal) - mdp.object_pos(env), batch.done | ~carried)
      assist.engage(carried)
    reached["carry"] |= now & (d_goal <= args.carry_m)
    reached["success"] |= live & batch.success  # the step's own flag, before any reset
    phase = torch.where(d_goal <= args.carry_m, 3, torch.where((step >= settle_steps) & (lift >= args.lift_m), 2,
                        torch.where(d_hand <= args.reach_m, 1, 0)))  # [N]
    rewards = env.reward_manager._step_reward  # [N, terms] weight x value of this step (mjlab's, before dt)
    applied = action.clamp(-1.0, 1.0)  # [N, A] as the action term reads it
    for k in range(len(PHASES)):
      mask = now & (phase == k)
      phase_steps[k] += mask.sum()
      phase_reward[k] += rewards[mask].sum(dim=0)
      phase_action[k] += applied[mask].sum(dim=0)
      phase_lag[k] += lag[mask].sum()
      phase_force[k, 0] += palm_force[mask].sum()
      phase_force[k, 1] += force[mask].sum()
    state_phase = phase
    starts = batch.done
    live &= ~batch.done
    if not bool(live.any()):
      break
  cage = {p: {"palm_lag_m": float(phase_lag[k] / phase_steps[k]) if phase_steps[k] and tracks_palm else None,
              "palm_force_n": float(phase_force[k, 0] / phase_steps[k]) if phase_steps[k] else None,
              "fingertip_force_n": float(phase_force[k, 1] / phase_steps[k]) if phase_steps[k] else None}
          for k, p in enumerate(PHASES)}
  values = None
  if critic is not None:
    rec = {k: torch.stack(v) for k, v in record.items()}  # [T, N]
    returns = discounted_returns(rec["reward"], rec["value"], rec["terminated"], rec["truncated"],
                                 critic(obs, starts), critic.gamma)
    zero = torch.zeros_like(rec["value"])
    paid = discounted_returns(rec["reward"], zero, rec["terminated"], rec["truncated"], zero[0], critic.gamma)
    values = {"critic": str(args.critic), "gamma": critic.gamma, "hold_s": cfg.env.rewards.hold_s}
    for k, p in enumerate(PHASES):
      mask = rec["live"] & (rec["phase"] == k)
      steps_k = int(mask.sum())
      values[p] = {"steps": steps_k, "value": float(rec["value"][mask].mean()) if steps_k else None,
                   "return": float(returns[mask].mean()) if steps_k else None,
                   "paid": float(paid[mask].mean()) if steps_k else None}
  source = f"policy {cfg.checkpoint}" if cfg.checkpoint else f"{cfg.actions} actions"
  if sampler is not None:
    source += sampler.describe()
  if args.demo_starts is not None:
    source += f", every episode from {args.demo_starts} ({args.demo_stage} states)"
  if assist is not None:
    source += (f", palm carried toward the goal once the object is {args.carry_after_m} m up "
               f"(--carry-assist, gain {args.carry_gain} /s)")
  if args.action_noise > 0:
    source += f" + N(0, {args.action_noise}^2) noise on {args.noise_dims}"
    if rho > 0:
      source += f", step-to-step correlation {rho}"
  return {"source": source, "episodes": n,
          "adr": args.adr, **{s: float(reached[s].float().mean()) for s in STAGES},
          "closest_hand_m": float(closest.median()), "highest_lift_m": float(highest.median()),
          "closest_goal_m": float(nearest_goal.median()),
          "contact_s": float(touching.median()) * env.step_dt,
          "phases": {p: {"share": float(phase_steps[k] / phase_steps.sum()),
                         **{t: float(phase_reward[k, i] / phase_steps[k]) if phase_steps[k] else None
                            for i, t in enumerate(terms)}} for k, p in enumerate(PHASES)},
          "actions": {p: {a: float(phase_action[k, i] / phase_steps[k]) if phase_steps[k] else None
                          for i, a in enumerate(action_names)} for k, p in enumerate(PHASES)},
          "cage": cage, "values": values}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--checkpoint", type=Path, default=None, help="a policy (its task settings are taken)")
  parser.add_argument("--actions", choices=("oracle", "random", "zero"), default="oracle",
                      help="without --checkpoint: the scripted grasp, random or zero actions")
  parser.add_argument("--task", default="Disagg-Grasp-KukaAllegro-Depth", help="(a checkpoint's is taken)")
  parser.add_argument("--num-envs", type=int, default=16, help="worlds, one episode each")
  parser.add_argument("--seconds", type=float, default=None,
                      help="measure only each episode's first seconds (default: the whole episode)")
  parser.add_argument("--objects", type=int, default=None, help="procedural objects (a checkpoint's is taken)")
  parser.add_argument("--adr", default="0", help="randomization ranges: an ADR progress in [0, 1] or 'terminal'")
  parser.add_argument("--sample", action="store_true",
                      help="with --checkpoint: draw each action from the policy's own Gaussian (its learned stds "
                           "and its run's noise correlation), as training did, instead of acting with its mean")
  parser.add_argument("--action-noise", type=float, default=None,
                      help="std of Gaussian noise added to every action (a policy's exploration around its mean; "
                           "default 0)")
  parser.add_argument("--noise-dims", choices=list(NOISE_DIMS), default=None,
                      help="which palm-action dims get --action-noise: all (default), the palm pose or the finger "
                           "synergies")
  parser.add_argument("--noise-correlation", type=float, default=None,
                      help="step-to-step correlation of --action-noise in [0, 1) (AR(1), as the learner's "
                           "--learner.ppo.noise-correlation; default 0: independent draws)")
  parser.add_argument("--critic", type=Path, default=None,
                      help="a `disagg train` checkpoint whose critic's values are set against the realised returns, "
                           "per phase (whatever acts)")
  parser.add_argument("--episode-s", type=float, default=None,
                      help="episode length in seconds (default: the task's, 10 s)")
  parser.add_argument("--hold-s", type=float, default=None,
                      help="seconds at the goal that end an episode as a success (default: eval's 2 s, or with "
                           "--critic training's 10 s)")
  parser.add_argument("--demo-starts", type=Path, default=None,
                      help="start every episode from this file's recorded states (benchmarks/record_demo_starts.py)")
  parser.add_argument("--demo-stage", choices=DEMO_STAGES, default="all",
                      help="with --demo-starts: only the states of this stage of the scripted grasp")
  parser.add_argument("--carry-assist", action="store_true",
                      help="palm actions: once a world's object is --carry-after-m up, add to its palm's x and y "
                           "actions a shift integrating the object's horizontal offset from the goal (the policy's "
                           "own grasp and lift, its palm walked over the goal: does that grasp hold on the way?)")
  parser.add_argument("--carry-after-m", type=float, default=0.15,
                      help="with --carry-assist: the lift above rest [m] at which the carry starts")
  parser.add_argument("--carry-gain", type=float, default=2.0,
                      help="with --carry-assist: how fast the palm's shift integrates the object's offset from the "
                           "goal [1/s]")
  parser.add_argument("--reach-m", type=float, default=0.1)
  parser.add_argument("--contact-n", type=float, default=1.0,
                      help="fingertip force on the object [N] that counts as contact")
  parser.add_argument("--lift-m", type=float, default=0.05)
  parser.add_argument("--carry-m", type=float, default=0.2)
  parser.add_argument("--device", default="cpu")
  parser.add_argument("--seed", type=int, default=0)
  args = parser.parse_args(argv)
  manual = [f"--{name.replace('_', '-')}" for name in MANUAL_NOISE if getattr(args, name) is not None]
  if args.sample and manual:
    parser.error(f"--sample with {' '.join(manual)}: --sample draws from the checkpoint's own stds and noise "
                 f"correlation; give either --sample or the manual noise flags (--action-noise, --noise-dims, "
                 f"--noise-correlation)")
  if args.sample and args.checkpoint is None:
    parser.error("--sample without --checkpoint: it samples a checkpoint policy's own Gaussian")
  for name, default in MANUAL_NOISE.items():
    if getattr(args, name) is None:
      setattr(args, name, default)
  if args.demo_stage != "all" and args.demo_starts is None:
    parser.error(f"--demo-stage {args.demo_stage}: needs --demo-starts FILE")
  if args.num_envs < 1:
    parser.error(f"--num-envs {args.num_envs}: must be >= 1")
  if not args.carry_after_m > 0:
    parser.error(f"--carry-after-m {args.carry_after_m}: must be > 0 (a lift above rest, m)")
  if not args.carry_gain > 0:
    parser.error(f"--carry-gain {args.carry_gain}: must be > 0 (1/s)")
  if args.episode_s is not None and not args.episode_s > 0:
    parser.error(f"--episode-s {args.episode_s}: must be > 0 (or left out: the task's 10 s)")
  if args.hold_s is not None and not args.hold_s > 0:
    parser.error(f"--hold-s {args.hold_s}: must be > 0 (or left out: eval's 2 s, training's 10 s with --critic)")
  if args.seconds is not None and not args.seconds > 0:
    parser.error(f"--seconds {args.seconds}: must be > 0 (or left out: the whole episode)")
  if not args.action_noise >= 0:
    parser.error(f"--action-noise {args.action_noise}: must be >= 0 (0: the actions as they are)")
  if not 0.0 <= args.noise_correlation < 1.0:
    parser.error(f"--noise-correlation {args.noise_correlation}: must lie in [0, 1) (0: independent draws)")
  return args


def main() -> None:
  r = measure(parse_args())
  print(f"\n{r['source']}, {r['episodes']} episodes at ADR {r['adr']}: "
        + ", ".join(f"{s} {r[s]:.2f}" for s in STAGES)
        + f"; median closest hand {r['closest_hand_m'] * 100:.1f} cm, median time in contact {r['contact_s']:.1f} s, "
        f"median highest lift {r['highest_lift_m'] * 100:.1f} cm, median closest object-to-goal "
        f"{r['closest_goal_m'] * 100:.1f} cm")
  terms = [t for t in next(iter(r["phases"].values())) if t != "share"]
  print("\n| phase | share of steps | reward per step | " + " | ".join(terms) + " |\n" + "|---" * (len(terms) + 3) + "|")
  for name, row in r["phases"].items():
    cells = [f"{row[t]:.4f}" if row[t] is not None else "-" for t in terms]
    total = f"{sum(row[t] for t in terms):.4f}" if row[terms[0]] is not None else "-"
    print(f"| {name} | {row['share']:.2f} | {total} | " + " | ".join(cells) + " |")
  names = list(next(iter(r["actions"].values())))
  print("\nmean action per phase ([-1, 1]):\n| phase | " + " | ".join(names) + " |\n" + "|---" * (len(names) + 1) + "|")
  for name, row in r["actions"].items():
    print(f"| {name} | " + " | ".join(f"{v:+.2f}" if v is not None else "-" for v in row.values()) + " |")
  print("\nthe palm per phase (tracked - actual height; mean force on the object over the phase's steps):\n"
        "| phase | palm lag, cm | palm force, N | largest fingertip force, N |\n|---|---|---|---|")
  for name, row in r["cage"].items():
    cells = [f"{row['palm_lag_m'] * 100:+.2f}" if row["palm_lag_m"] is not None else "-"]
    cells += [f"{row[k]:.2f}" if row[k] is not None else "-" for k in ("palm_force_n", "fingertip_force_n")]
    print(f"| {name} | " + " | ".join(cells) + " |")
  if r["values"] is not None:
    v = r["values"]
    print(f"\ncritic of {v['critic']} (gamma {v['gamma']}, success after {v['hold_s']:g} s at the goal) per "
          "phase of the state it saw; return: as the learner's targets (time-outs bootstrapped with the critic), "
          "paid: the episode's rewards alone:\n"
          "| phase | steps | critic value | realised return | value - return | paid |\n|---|---|---|---|---|---|")
    for name in PHASES:
      row = v[name]
      if row["steps"]:
        print(f"| {name} | {row['steps']} | {row['value']:.3f} | {row['return']:.3f} | "
              f"{row['value'] - row['return']:+.3f} | {row['paid']:.3f} |")
      else:
        print(f"| {name} | 0 | - | - | - | - |")


if __name__ == "__main__":
  main()
