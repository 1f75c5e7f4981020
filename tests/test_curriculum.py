"""The gravity curriculum: its rule on synthetic counts, the learner deciding it (and holding ADR back until
it ends), the level in checkpoints, and the grasp env's object gravity (weightless at the start, the
paper's task bitwise at the end)."""

import pytest
import torch

from disagg.rl import Learner, LearnerCfg, PPOCfg
from disagg.rl.adr import AdrCfg
from disagg.rl.curriculum import Curriculum, CurriculumCfg
from test_adr import ToldSuccessEnvs
from test_ppo import small_model

STATE = "Disagg-Grasp-KukaAllegro-State"


def test_the_level_rises_with_success_after_enough_resets_and_ends_at_the_papers_task():
  c = Curriculum(CurriculumCfg(kind="gravity", increments=2, threshold=0.3, min_resets=50))
  assert c.active and not c.finished and c.stats(0.25) == {"curriculum/level": 0.0, "curriculum/gravity": 0.25}
  assert not c.update(0.9, 49)  # too few resets
  assert c.update(0.3, 1) and c.level == 1  # the threshold itself is enough
  assert c.stats(0.25)["curriculum/gravity"] == pytest.approx(0.625)
  assert not c.update(0.29, 500)
  assert c.update(0.5, 0) and c.finished and c.stats(0.25) == {"curriculum/level": 1.0, "curriculum/gravity": 1.0}
  assert not c.update(1.0, 10_000) and c.level == 2  # never past K
  assert c.state_dict() == {"kind": "gravity", "level": 2, "increments": 2, "resets_since_change": 10_000}


def test_no_curriculum_is_the_papers_task_throughout():
  c = Curriculum(CurriculumCfg())
  assert not c.active and c.finished and not c.update(1.0, 10_000) and c.stats(0.0) == {}


@pytest.mark.parametrize("flag, value, message", [
  ("kind", "mass", "--learner.curriculum.kind mass: must be one of none, gravity"),
  ("increments", 0, "--learner.curriculum.increments 0"), ("threshold", 0.0, "--learner.curriculum.threshold 0.0"),
  ("min_resets", -1, "--learner.curriculum.min-resets -1")])
def test_bad_curriculum_settings_are_refused_by_name(flag, value, message):
  with pytest.raises(ValueError, match=message):
    CurriculumCfg(**{flag: value})


class CurriculumEnvs(ToldSuccessEnvs):
  """ToldSuccessEnvs that also record every curriculum level they are set to."""

  def __init__(self, rate: float) -> None:
    super().__init__(rate)
    self.curriculum_levels = []

  def set_curriculum_level(self, level, increments):
    self.curriculum_levels.append((level, increments))


def _cfg(curriculum: CurriculumCfg, **adr) -> LearnerCfg:
  return LearnerCfg(ppo=PPOCfg(horizon=8, seq_len=4, num_minibatches=2), model=small_model(),
                    adr=AdrCfg(**adr), curriculum=curriculum)


def test_the_learner_ends_the_curriculum_before_adr_starts_and_tells_the_envs():
  envs = CurriculumEnvs(rate=0.9)
  learner = Learner(envs, _cfg(CurriculumCfg(kind="gravity", increments=3, min_resets=0), increments=4, min_resets=0),
                    "cpu", task_cfg={"gravity_start": 0.4})
  logged = [learner.iterate(20) for _ in range(7)]
  # one level per rollout (min_resets 0): the curriculum first, then ADR from the rollout after it ended
  assert [s["curriculum/level"] for s in logged] == pytest.approx([1 / 3, 2 / 3, 1, 1, 1, 1, 1])
  assert [s["adr/increments"] for s in logged] == [0, 0, 0, 1, 2, 3, 4]
  assert [s["curriculum/gravity"] for s in logged[:3]] == pytest.approx([0.6, 0.8, 1.0])
  assert envs.curriculum_levels == [(k, 3) for k in range(4)]  # built at 0, then each new level once
  assert envs.levels == [(k, 4) for k in range(5)]


def test_resume_restores_the_curriculum_and_a_run_without_one_trains_the_papers_task(tmp_path, capsys):
  gravity = CurriculumCfg(kind="gravity", increments=5, min_resets=4)
  first = Learner(CurriculumEnvs(rate=1.0), _cfg(gravity), "cpu")
  for _ in range(2):
    first.iterate(6)
  first.save(tmp_path / "ckpt.pt")
  envs = CurriculumEnvs(rate=1.0)
  resumed = Learner(envs, _cfg(gravity), "cpu")
  resumed.load(tmp_path / "ckpt.pt")
  assert resumed.curriculum.state_dict() == first.curriculum.state_dict() and resumed.curriculum.level >= 1
  assert envs.curriculum_levels[-1] == (first.curriculum.level, 5)
  with pytest.raises(ValueError, match="--learner.curriculum.increments 3: the checkpoint's curriculum has 5"):
    Learner(CurriculumEnvs(rate=1.0), _cfg(CurriculumCfg(kind="gravity", increments=3)), "cpu").load(tmp_path / "ckpt.pt")
  plain = CurriculumEnvs(rate=1.0)
  Learner(plain, _cfg(CurriculumCfg()), "cpu").load(tmp_path / "ckpt.pt")
  assert plain.curriculum_levels == [] and "this run trains the paper's task" in capsys.readouterr().out
  first_plain = Learner(CurriculumEnvs(rate=1.0), _cfg(CurriculumCfg()), "cpu")
  first_plain.save(tmp_path / "plain.pt")
  with pytest.raises(ValueError, match=r"the checkpoint ran curriculum .none. \(resume with the same kind\)"):
    Learner(CurriculumEnvs(rate=1.0), _cfg(gravity), "cpu").load(tmp_path / "plain.pt")


def test_a_task_without_a_curriculum_refuses_one_by_name():
  from disagg.config import TrainCfg
  from disagg.rl.train import check_train_cfg

  cfg = TrainCfg(task="Disagg-Toy-Memory", learner=_cfg(CurriculumCfg(kind="gravity")))
  with pytest.raises(ValueError, match="--learner.curriculum.kind gravity: task Disagg-Toy-Memory has no curriculum"):
    check_train_cfg(cfg)


@pytest.fixture(scope="module")
def grasp_envs():
  """Three State envs of 4 worlds with DR on and 0.5 s episodes (real resets within the test's steps)."""
  from disagg.tasks import make_env, task_cfg

  cfg = task_cfg(STATE)
  cfg.episode_length_s = 0.5
  return [make_env(STATE, 4, cfg=cfg, seed=0) for _ in range(3)]


def _object_z(env) -> torch.Tensor:
  from disagg.tasks.grasp import mdp

  return mdp.object_pos(env)[:, 2].clone()


def assert_same_physics_over_resets(plain, other, steps: int = 40) -> None:
  """Step both envs with the same random actions over several resets (DR on): their physics and rewards stay
  bitwise equal."""
  generator = torch.Generator().manual_seed(1)
  shape = (plain.num_envs, plain.action_manager.total_action_dim)
  resets = 0
  for _ in range(steps):
    action = torch.rand(shape, generator=generator) * 2 - 1
    outs = [env.step(action) for env in (plain, other)]
    assert torch.equal(outs[0][1], outs[1][1])  # and the same reward: the paper's terms, weights and kernels
    resets += int(outs[0][2].sum() + outs[0][3].sum())
  assert resets >= 4
  assert torch.equal(plain.sim.data.qpos, other.sim.data.qpos) and torch.equal(plain.sim.data.qvel, other.sim.data.qvel)


def test_the_object_is_weightless_at_the_start_and_the_last_level_is_the_papers_task_bitwise(grasp_envs):
  start, plain, end = grasp_envs
  start.set_curriculum_level(0, 4)
  end.set_curriculum_level(3, 4)
  end.set_curriculum_level(4, 4)  # through a lighter level back to all of g
  assert (start.object_gravity, plain.object_gravity, end.object_gravity) == (0.0, 1.0, 1.0)
  for env in grasp_envs:
    env.reset()
  spawn = _object_z(start)
  zero = torch.zeros(4, start.action_manager.total_action_dim)
  for _ in range(12):  # still: the hand never reaches the object
    for env in grasp_envs:
      env.step(zero)
  assert torch.allclose(_object_z(start), spawn, atol=1e-4), (_object_z(start), spawn)  # hangs where it spawned
  assert (_object_z(plain) < spawn - 0.02).all()  # falls to the table
  assert_same_physics_over_resets(plain, end)
  with pytest.raises(ValueError, match="curriculum level 5 of 4"):
    end.set_curriculum_level(5, 4)
