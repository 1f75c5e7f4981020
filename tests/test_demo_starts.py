"""The demo-start curriculum: states recorded from the scripted grasp (benchmarks/record_demo_starts.py), a
share of resets started from them that falls with the level, the paper's task bitwise at the last level, and
the refusals."""

import pytest
import torch

from disagg.rl.curriculum import Curriculum, CurriculumCfg
from test_curriculum import assert_same_physics_over_resets

STATE = "Disagg-Grasp-KukaAllegro-State"
RECORD_WORLDS = 2


def test_the_share_of_demo_starts_falls_with_the_level_to_none_at_the_papers_task():
  c = Curriculum(CurriculumCfg(kind="demo", increments=4, threshold=0.3, min_resets=0))
  assert c.stats(None, 0.8) == {"curriculum/level": 0.0, "curriculum/demo_fraction": 0.8}
  assert c.update(0.5, 1) and c.stats(None, 0.8)["curriculum/demo_fraction"] == pytest.approx(0.6)
  for _ in range(3):
    c.update(0.5, 1)
  assert c.finished and c.stats(None, 0.8) == {"curriculum/level": 1.0, "curriculum/demo_fraction": 0.0}


@pytest.fixture(scope="module")
def demo_file(tmp_path_factory, load_benchmark):
  """The recorder's file from two scripted grasps of the cuboid."""
  recorder = load_benchmark("record_demo_starts")
  out = tmp_path_factory.mktemp("demos") / "cuboid.pt"
  args = recorder.argparse.Namespace(out=out, objects=1, num_envs=RECORD_WORLDS, adr=0.0, descend_at=[0.4], closing_at=[0.0, 0.4],
                                     lift_at=[0.4, 0.7], min_lift=0.03, seed=0, jacobian="dense")
  demos, rate = recorder.record(args)
  assert rate > 0 and set(demos.stage) == {"descending", "closing", "closed", "lifted"}
  kept = demos.source["kept"]
  assert demos.stage.count("closed") == kept and demos.stage.count("closing") == 2 * kept
  assert demos.stage.count("descending") == kept and len(demos) <= 6 * kept
  return out


def test_the_recorder_keeps_closing_closed_and_lifted_states_of_successful_grasps_with_their_source(demo_file):
  from disagg.tasks.grasp.demo_starts import SIZES, DemoStarts
  from disagg.tasks.grasp.robot import HAND_JOINTS

  demos = DemoStarts.load(demo_file, num_objects=1)
  stage = {s: torch.tensor([t == s for t in demos.stage]) for s in ("descending", "closing", "closed", "lifted")}
  z = demos.states["object_pose"][:, 2]
  # the lifted states hold the object above where it closed (one object, no randomization: every world alike)
  assert stage["lifted"].any() and (z[stage["lifted"]] >= z[stage["closed"]].max() + 0.03 - 1e-4).all()
  # the closing states' fingers stand further from the closed grip than the closed hands' own: they must close
  hand = demos.states["joint_pos"][:, -len(HAND_JOINTS):]
  grip = hand[stage["closed"]].mean(dim=0)
  assert (hand[stage["closing"]] - grip).norm(dim=-1).max() > (hand[stage["closed"]] - grip).norm(dim=-1).max() + 0.1
  # the descending hand is still above where it closes
  palm_z = demos.states["palm_pos"][:, 2]
  assert (palm_z[stage["descending"]] > palm_z[stage["closing"]].max() + 0.01).all()
  assert {k: v.shape[1] for k, v in demos.states.items()} == SIZES
  assert demos.source["command"].startswith("python benchmarks/record_demo_starts.py")
  assert demos.source["task"] == STATE and demos.source["objects"] == 1 and demos.source["date"]


def _env(demo_file, fraction: float | None, seed: int = 0, goal_scale_start: float | None = None,
         gravity_start: float = 0.0, carry_assist: tuple[float, float] = (0.0, 0.25)):
  """A State env of 4 worlds, the cuboid, DR on, 0.5 s episodes (real resets within a test's steps)."""
  from disagg.tasks import make_env, task_cfg

  cfg = task_cfg(STATE)
  cfg.objects.num_objects, cfg.episode_length_s = 1, 0.5
  cfg.rewards.goal_scale_start, cfg.gravity_start = goal_scale_start, gravity_start
  cfg.carry_assist_gain, cfg.carry_assist_height = carry_assist
  if fraction is not None:
    cfg.demo_starts, cfg.demo_start_fraction = str(demo_file), fraction
  return make_env(STATE, 4, cfg=cfg, seed=seed)


def test_the_goal_kernel_sharpens_with_the_level_to_the_papers_and_adr_takes_it_on_from_there():
  from disagg.tasks.grasp.env_cfg import RewardsCfg, curriculum_goal_scale

  r = RewardsCfg(goal_scale_start=5.0)  # the paper's: 15 at ADR 0, 20 at full ADR
  assert [curriculum_goal_scale(r, k, 4, 0.0) for k in range(5)] == [5.0, 7.5, 10.0, 12.5, 15.0]
  assert curriculum_goal_scale(r, 4, 4, 0.5) == 17.5  # the last level: ADR's own kernel, wherever ADR stands
  assert curriculum_goal_scale(RewardsCfg(), 0, 4, 0.0) == 15.0  # none set: the paper's at every level
  c = Curriculum(CurriculumCfg(kind="demo", increments=2, threshold=0.3, min_resets=0))
  assert c.stats(None, 0.5, (5.0, 15.0))["curriculum/goal_scale"] == 5.0
  c.update(0.5, 1)
  assert c.stats(None, 0.5, (5.0, 15.0))["curriculum/goal_scale"] == 10.0
  c.update(0.5, 1)
  assert c.stats(None, 0.5, (5.0, 15.0))["curriculum/goal_scale"] == 15.0 and "curriculum/goal_scale" not in c.stats(None, 0.5)


def test_a_wider_goal_kernel_pays_more_away_from_the_goal_on_the_same_physics_until_its_last_level():
  """All of g from the first level (gravity_start 1), so only the reward's kernel differs from the paper's."""
  plain, wide = _env(None, None), _env(None, None, goal_scale_start=5.0, gravity_start=1.0)
  wide.set_curriculum_level(0, 4)
  wide.set_adr_level(0, 10)  # ADR rewrites the reward terms: the curriculum's kernel stands
  assert wide.goal_scale == 5.0 and wide.reward_manager.get_term_cfg("object_to_goal").params["scale"] == 5.0
  for env in (plain, wide):
    env.reset()
  zero = torch.zeros(4, plain.action_manager.total_action_dim)
  weight = plain.reward_manager.get_term_cfg("object_to_goal").weight * plain.step_dt_scale
  for _ in range(3):
    terms = [env.step(zero)[4]["reward_terms"]["object_to_goal"] / weight for env in (plain, wide)]
    # exp(-5 d) = exp(-15 d) ** (1 / 3) on the same object: more, everywhere off the goal
    torch.testing.assert_close(terms[1], terms[0] ** (1 / 3), rtol=1e-4, atol=0)
    assert (terms[1] > 2 * terms[0]).all()
  wide.set_curriculum_level(4, 4)
  assert wide.goal_scale == 15.0
  for env in (plain, wide):
    env.reset()
  assert_same_physics_over_resets(plain, wide)  # and the same rewards, bitwise


def test_a_demo_start_puts_joints_object_and_grip_where_they_were_recorded(demo_file):
  from disagg.tasks.grasp import mdp
  from disagg.tasks.grasp.demo_starts import DemoStarts, read_state

  env = _env(demo_file, fraction=1.0)
  env.set_curriculum_level(0, 4)
  assert env.demo_fraction == 1.0
  env.reset()
  now = read_state(env, torch.arange(4))
  demos = DemoStarts.load(demo_file, 1)
  for world in range(4):  # each world is in one of the recorded states, exactly as recorded
    match = [row for row in range(len(demos))
             if torch.allclose(now["object_pose"][world], demos.states["object_pose"][row], atol=1e-5)]
    assert match, (world, now["object_pose"][world])
    for name in ("joint_pos", "palm_pos", "palm_quat", "finger_targets"):
      torch.testing.assert_close(now[name][world], demos.states[name][match[0]], atol=1e-5, rtol=0)
  term = env.action_manager.get_term(mdp.ACTION_TERM)
  # the grip goes on: finger targets tighter than the joints the object holds apart, not reset to them
  assert (term.finger_targets - env.scene["robot"].data.joint_pos[:, term._finger_ids]).abs().max() > 1e-3


def test_half_way_half_the_resets_and_at_the_last_level_the_papers_task_bitwise(demo_file):
  half, end, plain = _env(demo_file, fraction=0.5), _env(demo_file, fraction=0.5), _env(demo_file, None)
  half.set_curriculum_level(2, 4)
  assert half.demo_fraction == pytest.approx(0.25)
  end.set_curriculum_level(1, 4)
  end.set_curriculum_level(4, 4)
  assert end.demo_fraction == 0.0
  for env in (end, plain):
    env.reset()
  assert_same_physics_over_resets(plain, end)  # 30-step episodes, DR on


def test_a_bad_file_or_a_curriculum_without_one_is_refused_by_name(demo_file, tmp_path):
  from disagg.config import TrainCfg
  from disagg.rl import LearnerCfg
  from disagg.rl.train import check_train_cfg
  from disagg.tasks.grasp.demo_starts import DemoStarts

  with pytest.raises(ValueError, match="--env.demo-starts nope.pt: no such file"):
    DemoStarts.load("nope.pt", 1)
  junk = tmp_path / "junk.pt"
  torch.save({"policy": {}}, junk)
  with pytest.raises(ValueError, match="not a start-state file"):
    DemoStarts.load(junk, 1)
  with pytest.raises(ValueError, match=r"holds objects \[0\]; the task has 0"):
    DemoStarts.load(demo_file, 0)
  demo = LearnerCfg(curriculum=CurriculumCfg(kind="demo"))
  with pytest.raises(ValueError, match="--learner.curriculum.kind demo: needs --env.demo-starts FILE"):
    check_train_cfg(TrainCfg(task=STATE, learner=demo))
  cfg = TrainCfg(task=STATE, learner=LearnerCfg(curriculum=CurriculumCfg(kind="gravity")))
  cfg.env.demo_starts = str(demo_file)
  with pytest.raises(ValueError, match="read only under --learner.curriculum.kind demo"):
    check_train_cfg(cfg)
  ok = TrainCfg(task=STATE, learner=demo)
  ok.env.demo_starts, ok.env.objects.num_objects = str(demo_file), 1
  check_train_cfg(ok)


def test_the_carry_assist_walks_lifted_palms_toward_the_goal_weakens_with_the_level_and_is_gone_at_the_last():
  """Engaged from 1 mm above the table (so every resting object counts as lifted), all of g from the start."""
  from disagg.tasks.grasp import mdp
  from disagg.tasks.grasp.actions import PalmActionCfg

  plain, assisted = _env(None, None), _env(None, None, gravity_start=1.0, carry_assist=(4.0, 0.001))
  assisted.set_curriculum_level(2, 4)
  assert assisted._assist.gain == 2.0  # 4 /s x (1 - 2/4)
  for env in (plain, assisted):
    env.reset()
  zero = torch.zeros(4, plain.action_manager.total_action_dim)
  assisted.step(zero)  # the resting objects engage it after this step
  assert assisted._assist.engaged.all() and torch.equal(assisted._assist.offset, torch.zeros(4, 3))
  before = mdp.goal_pos(assisted, assisted._goal) - mdp.object_pos(assisted)
  _, _, terminated, truncated, _ = assisted.step(zero)
  assert not (terminated | truncated).any()
  half = (torch.tensor(PalmActionCfg().pos_hi) - torch.tensor(PalmActionCfg().pos_lo)) / 2
  expected = 2.0 * assisted.step_dt * (mdp.goal_pos(assisted, assisted._goal) - mdp.object_pos(assisted)) / half
  expected[:, 2] = 0.0  # the height stays the policy's
  torch.testing.assert_close(assisted._assist.offset, expected)
  assert (before[:, 2] > 0.3).all()  # the goal is above: the assist does not lift
  assisted.step(zero)
  sent = assisted.action_manager.action  # what the action term got: the zero action, its palm x, y shifted
  torch.testing.assert_close(sent[:, :2], expected[:, :2], atol=1e-3, rtol=0.05)
  assert torch.equal(sent[:, 2:], zero[:, 2:])
  assisted.set_curriculum_level(4, 4)
  assert assisted._assist is None
  for env in (plain, assisted):
    env.reset()
  assert_same_physics_over_resets(plain, assisted)
