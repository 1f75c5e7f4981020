"""The scripted grasp (tasks/grasp/oracle.py) through the palm actions, domain randomization on: it lifts
an object it can hold, and a world whose object is not up at the lift check starts a new attempt."""

import pytest
import torch

from disagg.tasks import make_env, task_cfg
from disagg.tasks.grasp import mdp
from disagg.tasks.grasp.actions import SYNERGY_NAMES
from disagg.tasks.grasp.env_cfg import EVAL_HOLD_S, OBJECT_CONTACT_SENSOR
from disagg.tasks.grasp.oracle import THUMB_SYNERGIES, GraspOracle, OracleCfg

STATE = "Disagg-Grasp-KukaAllegro-State"
NUM_ENVS = 6  # objects 000_cuboid .. 005, the first of each procedural shape
HELD = 2
"""Held successes (2 s at the goal) the oracle must reach among them at the initial ranges."""
UNREACHABLE_M = 1.0
"""A lift check height no object reaches by the check: every world must start a new attempt then."""
GRIP_N = 1.0
"""Fingertip force on the object that counts as contact (grasp_stages' --contact-n default)."""


def _run(oracle_cfg: OracleCfg, seconds: float = 0.0):
  """Steps the oracle to shortly after its lift check, then on to `seconds`; returns the env, the oracle
  (with `hands`, the synergy actions of each step, and `restarted`, each world's attempt start then) and
  each world's object bottom above its grasp-time height [m] then (an object lifted and dropped reads low),
  and which worlds ended an episode with a held success. `oracle.grip` holds each step's largest fingertip
  force on the object [N] ([steps] of [N]), from the sensor grasp_stages reads."""
  cfg = task_cfg(STATE)
  cfg.action = "palm"
  cfg.rewards.hold_s = EVAL_HOLD_S
  cfg.object_contact_sensor = True
  env = make_env(STATE, NUM_ENVS, cfg=cfg, seed=0)
  env.reset()
  oracle = GraspOracle(env, cfg.table.goal, oracle_cfg)
  check = round((oracle._t_lift + oracle_cfg.lift_check_s + 0.2) / env.step_dt)
  held = torch.zeros(NUM_ENVS, dtype=torch.bool)
  oracle.hands = []  # [steps] the synergy actions [N, 5] of each step
  oracle.grip = []
  for step in range(max(check, round(seconds / env.step_dt))):
    action = oracle()
    oracle.hands.append(action[:, 6:].clone())
    *_, extras = env.step(action)
    oracle.grip.append(env.scene[OBJECT_CONTACT_SENSOR].data.force.norm(dim=-1).amax(dim=-1).cpu())
    held |= extras["episode"]["success"].cpu()
    if step + 1 == check:
      _, bottom, _, _ = oracle._object_shape()
      rise = (bottom - oracle._grasp_bottom).cpu()
      oracle.restarted = oracle._attempt_start.clone()
  return env, oracle, rise, held


def test_the_oracle_holds_objects_at_the_goal_and_retries_only_those_it_missed():
  c = OracleCfg()
  script_s = c.approach_s + c.descend_s + c.close_s + c.lift_s
  env, oracle, rise, held = _run(c, seconds=script_s + EVAL_HOLD_S + 0.5)
  assert held.sum() >= HELD, f"held successes {held.tolist()} (rise after the check {rise.tolist()})"
  assert (oracle.restarted[held] == 0).all(), "an object carried to the goal was never judged missed"
  # The object sensor reads nothing while the hand is in the air, and the fingertips' grip on every held object.
  grip = torch.stack(oracle.grip)  # [steps, N]
  approach = round(c.approach_s / env.step_dt)
  assert (grip[:approach] == 0).all(), grip[:approach].amax(dim=0)
  after_close = grip[round(oracle._t_close / env.step_dt):]
  assert (after_close[:, held].amax(dim=0) > GRIP_N).all(), after_close.amax(dim=0)
  # The hand opens, then the thumb closes alone for thumb_lead_s, then the fingers follow.
  dt = env.step_dt
  assert c.thumb_lead_s > 0
  at = lambda t: oracle.hands[round(t / dt)]  # noqa: E731
  thumb = torch.tensor([n in THUMB_SYNERGIES for n in SYNERGY_NAMES])
  assert torch.equal(at(oracle._t_close - dt), oracle._open)
  lead = at(oracle._t_close + 0.5 * c.thumb_lead_s)
  assert torch.equal(lead[:, thumb], oracle._closed[:, thumb]) and torch.equal(lead[:, ~thumb], oracle._open[:, ~thumb])
  assert torch.equal(at(oracle._t_close + c.thumb_lead_s + dt), oracle._closed)


def test_an_object_not_up_at_the_check_starts_a_new_attempt():
  env, oracle, rise, _ = _run(OracleCfg(lift_check_height=UNREACHABLE_M))
  t_check = oracle._t_lift + oracle.cfg.lift_check_s
  torch.testing.assert_close(oracle._attempt_start, torch.full((NUM_ENVS,), t_check), atol=2 * env.step_dt, rtol=0)
  # the new attempt opens the hand and heads back over the object
  action = oracle()
  assert torch.equal(action[:, 6:], oracle._open)
  palm = mdp.hand_points(env)[:, 0]
  assert (palm[:, 2] > oracle._grasp_bottom + oracle.cfg.palm_height).all(), palm


def test_bad_oracle_timings_are_refused():
  with pytest.raises(ValueError, match="OracleCfg.lift_check_s -1"):
    OracleCfg(lift_check_s=-1)
  with pytest.raises(ValueError, match=r"OracleCfg.thumb_lead_s 0.9: must be in \[0, close_s 0.8\)"):
    OracleCfg(thumb_lead_s=0.9)
