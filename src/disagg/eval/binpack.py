"""`disagg binpack`: DextrAH's bin-packing protocol in simulation (the paper's continuous-grasping test).

Each world holds N objects on the table and a bin beside it (`tasks.grasp.binpack`). Per world, DextrAH's
deployment state machine (`dextrah_lab/deployment_scripts/kuka_allegro_state_machine.py`) runs:

  POLICY  the policy (or the scripted grasp) acts; once the object's height (the privileged target's for a
          teacher or the oracle, the auxiliary head's prediction for a student) exceeds `lift_height`,
          the hand's filtered synergy command is frozen and
  CARRY   a fixed motion takes the palm above the bin; once there
  RELEASE the hand opens; then
  RETURN  the palm goes home, with the hand open; there the attempt is judged, the next target chosen (the
          object left on the table nearest its centre) and POLICY engages with the policy's LSTM state reset
          (DextrAH zeroes it on every step the policy is disengaged).

An attempt not up within `attempt_s` goes home as not grasped. Success = objects deposited / attempts,
with a 95% Wilson interval; failures: not grasped, dropped on the carry (not in the hand when it opens),
outside the bin (released, but missed). results.json, frames.png (world 0 at its phase changes) and
video.mp4 (world 0) go to --out.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import torch
from tqdm import tqdm

from disagg.config import BinpackCfg, resolve_device
from disagg.eval import frames as fr
from disagg.eval.evaluate import RESULTS, wilson_interval
from disagg.eval.play import Actor, check_view_cfg
from disagg.tasks.grasp import mdp
from disagg.tasks.grasp.binpack import MachineCfg, check_binpack, make_binpack_env
from disagg.tasks.grasp.cameras import VIEWER_CAMERA

POLICY, CARRY, RELEASE, RETURN, DONE = range(5)
PHASES = ("policy", "carry", "release", "return", "done")
OUTCOMES = ("deposited", "not_grasped", "dropped_on_carry", "outside_bin")
OPEN_HAND = -1.0
"""Synergy action of every synergy while releasing and going home: their lowest activations, the open hand
(DextrAH's `open_pca_target` is its PCA minimums)."""
SNAPSHOTS = 12
"""Phase changes of world 0 shown in frames.png."""


class StateMachine:
  """Every world's phase, and the actions it sends: the policy's in POLICY, its own motions otherwise."""

  def __init__(self, env, m: MachineCfg, per_world: int, table_center: tuple[float, float]) -> None:
    self.env, self.m, self.per_world = env, m, per_world
    n, dev = env.num_envs, env.device
    self.term = env.action_manager.get_term(mdp.ACTION_TERM)
    self.phase = torch.full((n,), RETURN, dtype=torch.long, device=dev)  # DextrAH starts going home
    self.phase_t = torch.zeros(n, device=dev)  # [N] seconds in the phase
    self.attempt_t = torch.zeros(n, device=dev)  # [N] seconds since the attempt's POLICY began
    self.active = torch.zeros(n, dtype=torch.bool, device=dev)  # [N] an attempt is under way
    self.carried = torch.zeros(n, dtype=torch.bool, device=dev)  # [N] it reached CARRY
    self.held = torch.zeros(n, dtype=torch.bool, device=dev)  # [N] the object was in the hand at RELEASE
    self.done = torch.zeros(n, dtype=torch.long, device=dev)  # [N] attempts judged
    self.hand = torch.zeros(n, 5, device=dev)  # [N, 5] filtered synergy command
    self.euler = torch.zeros(n, 3, device=dev)  # [N, 3] the policy's last palm orientation action
    self.home = mdp.hand_points(env)[:, 0].clone()  # [N, 3] palm at the robot's home pose, env frame
    b = env.bin_cfg
    self.above_bin = torch.tensor([b.center[0], b.center[1], m.carry_height], device=dev)
    self.table_center = torch.tensor(table_center, device=dev)
    self.log: list[tuple[float, int, str]] = [(0.0, w, PHASES[RETURN]) for w in range(n)]
    """(time [s], world, phase entered) of every change."""
    self.attempts: list[dict] = []
    """One entry per judged attempt: world, object (set index), outcome, duration [s]."""
    self.time = 0.0

  def actions(self, policy_actions: torch.Tensor) -> torch.Tensor:
    """[N, 11] what each world sends: the policy's actions in POLICY, the machine's motion otherwise."""
    m, phase = self.m, self.phase
    engaged = phase == POLICY
    a = policy_actions.clone()
    self.hand = torch.where(engaged.unsqueeze(-1), m.hand_filter * a[:, 6:] + (1 - m.hand_filter) * self.hand,
                            self.hand)
    self.euler = torch.where(engaged.unsqueeze(-1), a[:, 3:6], self.euler)
    to_bin = ((phase == CARRY) | (phase == RELEASE)).unsqueeze(-1)
    a[:, 3:6] = torch.where(engaged.unsqueeze(-1), a[:, 3:6], torch.where(to_bin, self.euler, 0.0))
    hand = torch.where((phase == CARRY).unsqueeze(-1), self.hand, torch.full_like(self.hand, OPEN_HAND))
    a[:, 6:] = torch.where(engaged.unsqueeze(-1), a[:, 6:], hand)
    self.term.override_position(~engaged, torch.where(to_bin, self.above_bin.expand_as(self.home), self.home))
    return a

  def _enter(self, worlds: torch.Tensor, phase: int) -> None:
    self.phase[worlds] = phase
    self.phase_t[worlds] = 0.0
    for w in worlds.nonzero().flatten().tolist():
      self.log.append((round(self.time, 4), w, PHASES[phase]))

  def advance(self, height: torch.Tensor, carried_slot: torch.Tensor) -> torch.Tensor:
    """After a step: move each world on, given the object height the policy is judged by [N] and the slot
    each world lifted [N]; returns [N] bool, the worlds whose policy engages now (state to reset)."""
    m, env, dt = self.m, self.env, self.env.step_dt
    self.time += dt
    self.phase_t += dt
    self.attempt_t = torch.where(self.active, self.attempt_t + dt, self.attempt_t)
    palm = mdp.hand_points(env)[:, 0]
    phase = self.phase.clone()

    lifted = (phase == POLICY) & (height > m.lift_height)
    if bool(lifted.any()):
      env.set_target(lifted.nonzero().flatten(), carried_slot[lifted])
    self.carried |= lifted
    timed_out = (phase == POLICY) & ~lifted & (self.attempt_t >= m.attempt_s)
    self._enter(lifted, CARRY)
    self._enter(timed_out, RETURN)

    at_bin = (palm - self.above_bin).norm(dim=-1) < m.release_tolerance
    release = (phase == CARRY) & (at_bin | (self.phase_t >= m.motion_timeout_s))
    target = mdp.object_pos(env)  # [N, 3] each world's target, env frame
    self.held = torch.where(release, (target - palm).norm(dim=-1) < m.hold_radius, self.held)
    self._enter(release, RELEASE)
    self._enter((phase == RELEASE) & (self.phase_t >= m.release_s), RETURN)

    home = (palm - self.home).norm(dim=-1) < m.home_tolerance
    arrived = (phase == RETURN) & (((self.phase_t >= m.settle_s) & home) | (self.phase_t >= m.motion_timeout_s))
    self._judge(arrived & self.active, target)
    return self._engage(arrived)

  def _judge(self, worlds: torch.Tensor, target: torch.Tensor) -> None:
    if not bool(worlds.any()):
      return
    deposited = self.env.in_bin(target)
    outcome = torch.where(~self.carried, 1, torch.where(deposited, 0, torch.where(self.held, 3, 2)))
    index = self.env.object_index
    for w in worlds.nonzero().flatten().tolist():
      self.attempts.append({"world": w, "object": int(index[w]), "outcome": OUTCOMES[int(outcome[w])],
                            "duration_s": float(self.attempt_t[w])})
    self.done += worlds.long()
    self.active &= ~worlds

  def _engage(self, worlds: torch.Tensor) -> torch.Tensor:
    """Start the next attempt in `worlds` on the object left on the table nearest its centre; worlds with
    none left, or with all their attempts run, are done."""
    env = self.env
    pos = env.object_positions()  # [N, K, 3]
    left = env.on_table(pos)
    dist = torch.where(left, (pos[..., :2] - self.table_center).norm(dim=-1), math.inf)
    slot = dist.argmin(dim=-1)
    go = worlds & left.any(dim=-1) & (self.done < self.per_world)
    self._enter(worlds & ~go, DONE)
    if bool(go.any()):
      ids = go.nonzero().flatten()
      env.set_target(ids, slot[ids])
      env.episode_length_buf[ids] = 0  # the scripted grasp runs on the episode clock
      self.active |= go
      self.carried &= ~go
      self.held &= ~go
      self.attempt_t[go] = 0.0
      self._enter(go, POLICY)
    return go


def _check(cfg: BinpackCfg):
  """Refuse bad input before anything is built; returns the task config."""
  if cfg.attempts < 1:
    raise ValueError(f"--attempts {cfg.attempts}: must be >= 1")
  if cfg.actions == "policy" and cfg.checkpoint is None:
    raise ValueError("--actions policy: needs --checkpoint (a teacher or a student), or choose --actions oracle")
  task = check_view_cfg(cfg, cfg.checkpoint if cfg.actions == "policy" else None, "binpack")
  check_binpack(task, cfg.bin, cfg.objects)
  return task


def _viewer(env, scale: int):
  return fr.upscale(env.scene[VIEWER_CAMERA].data.rgb[0].cpu().numpy(), scale)


def run_binpack(cfg: BinpackCfg) -> dict:
  """Run the protocol; returns the results (also written to --out/results.json and summarized)."""
  from disagg.envs import LocalEnvs
  from disagg.tasks.grasp.oracle import BinpackOracle

  task = _check(cfg)
  task.viewer_camera = True  # the pictures show table and bin whatever the policy's sensors
  device = resolve_device(cfg.device)
  print(f"[disagg] building {cfg.num_envs} bin-packing worlds of {cfg.objects} objects ({cfg.task}) on {device}",
        flush=True)
  env = make_binpack_env(task, cfg.bin, cfg.num_envs, cfg.objects, device=device, seed=cfg.seed)
  envs = LocalEnvs(env)
  policy = cfg.checkpoint if cfg.actions == "policy" else None
  actor = Actor(cfg, envs, env, task, policy, oracle=BinpackOracle)  # refuses another task's checkpoint
  student = actor.model is not None and actor.kind == "student"
  per_world = math.ceil(cfg.attempts / cfg.num_envs)
  machine = StateMachine(env, cfg.machine, per_world, task.table.center)
  scale = max(1, 240 // task.camera.size[1])
  every = max(1, round(1.0 / (env.step_dt * cfg.video_fps)))
  video, snapshots = [], []

  obs = envs.reset()
  # the longest a world can take per attempt, with room for the motions: a stuck world cannot run forever
  limit = math.ceil(per_world * (cfg.machine.attempt_s + 3 * cfg.machine.motion_timeout_s + cfg.machine.release_s)
                    / env.step_dt) + math.ceil(cfg.machine.motion_timeout_s / env.step_dt)
  bar = tqdm(total=per_world * cfg.num_envs, desc=f"binpack {cfg.objects} objects", unit="attempt",
             dynamic_ncols=True)
  start, steps, resets = time.perf_counter(), 0, 0
  engaged = torch.zeros(cfg.num_envs, dtype=torch.bool, device=env.device)
  for step in range(limit):
    if actor.model is not None:  # DextrAH zeroes the LSTM state while disengaged: it engages from zero
      actor.starts = (machine.phase != POLICY) | engaged
    actions = machine.actions(actor(obs))
    batch = envs.step(actions)
    obs, steps = batch.obs, steps + cfg.num_envs
    resets += int(batch.bad_world.sum())  # LocalEnvs reset these worlds (NaN or buffer overflow): new tables
    if student:
      height = next(iter(actor.extras.values()))[:, 2]  # its one auxiliary output: the object position
      carried = env.object_positions()[..., 2].argmax(dim=-1)  # the object it lifted: the highest
    else:
      height, carried = mdp.object_pos(env)[:, 2], env.binpack_target.slot
    logged, judged = len(machine.log), len(machine.attempts)
    engaged = machine.advance(height, carried)
    if actor.oracle is not None and bool(engaged.any()):
      actor.oracle.retarget()
    bar.update(len(machine.attempts) - judged)
    if step % every == 0:
      video.append(_viewer(env, scale))
    if len(snapshots) < SNAPSHOTS and any(w == 0 for _, w, _ in machine.log[logged:]):
      snapshots.append(_viewer(env, scale))
    if bool((machine.phase == DONE).all()):
      break
  bar.close()
  wall = time.perf_counter() - start
  results = _results(cfg, machine, env, steps, wall, f"{actor.kind} {cfg.checkpoint}" if policy else "oracle")
  results["physics_resets"] = resets
  out = Path(cfg.out)
  out.mkdir(parents=True, exist_ok=True)
  fr.write_png(out / "frames.png", fr.grid(snapshots or [_viewer(env, scale)], columns=4))
  fr.write_video(out / "video.mp4", video, fps=cfg.video_fps)
  (out / RESULTS).write_text(json.dumps(results, indent=2) + "\n")
  _print(results, out)
  return results


def _results(cfg: BinpackCfg, machine: StateMachine, env, steps: int, wall: float, source: str) -> dict:
  attempts = machine.attempts
  n = len(attempts)
  if n == 0:
    raise RuntimeError(f"binpack: no attempt ended in {steps // cfg.num_envs} steps")
  deposits = sum(a["outcome"] == "deposited" for a in attempts)
  lo, hi = wilson_interval(deposits, n)
  robot_s = sum(a["duration_s"] for a in attempts)
  per_object: dict[int, list[int]] = {}
  for a in attempts:
    row = per_object.setdefault(a["object"], [0, 0])
    row[0] += 1
    row[1] += a["outcome"] == "deposited"
  in_bin = int(env.in_bin(env.object_positions()).sum())
  return {
    "task": cfg.task, "source": source, "num_envs": cfg.num_envs, "objects_per_world": cfg.objects,
    "attempts": n, "deposited": deposits, "success_rate": deposits / n, "success_wilson_95": [lo, hi],
    "failures": {o: sum(a["outcome"] == o for a in attempts) for o in OUTCOMES[1:]},
    "time_per_deposit_s": robot_s / deposits if deposits else None,
    "attempt_time_s": robot_s / n,
    "objects_in_bins": in_bin,
    "per_object": [{"object": i, "attempts": e, "deposited": s, "rate": s / e}
                   for i, (e, s) in sorted(per_object.items())],
    "sim_time_s": machine.time, "env_steps": steps, "wall_s": wall,
    "phase_log_world0": [(t, p) for t, w, p in machine.log if w == 0],
    "attempt_log": attempts,
  }


def _print(r: dict, out: Path) -> None:
  lo, hi = r["success_wilson_95"]
  tpd = r["time_per_deposit_s"]
  fails = ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in r["failures"].items())
  print(f"[disagg] binpack {r['task']}, {r['source']}, {r['num_envs']} worlds of {r['objects_per_world']} objects: "
        f"deposited {r['deposited']}/{r['attempts']} = {r['success_rate']:.3f} (95% Wilson [{lo:.3f}, {hi:.3f}]); "
        f"failures: {fails}; {'-' if tpd is None else f'{tpd:.1f}'} s of robot time per deposit "
        f"({r['attempt_time_s']:.1f} s per attempt); {r['objects_in_bins']} objects in the bins; "
        f"{r['env_steps']} env-steps in {r['wall_s']:.0f} s")
  print("| object | attempts | deposited | rate |\n|---:|---:|---:|---:|")
  for row in r["per_object"]:
    print(f"| {row['object']} | {row['attempts']} | {row['deposited']} | {row['rate']:.2f} |")
  print(f"[disagg] wrote {out / RESULTS}, {out / 'frames.png'} and {out / 'video.mp4'}")
