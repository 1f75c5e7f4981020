"""Checkpoints: atomic, complete, and a resumed run is bitwise the uninterrupted one."""

import pytest
import torch

from disagg.rl import Learner, LearnerCfg, PPOCfg
from disagg.rl.learner import atomic_save
from disagg.tasks.toy import MemoryEnvs, PixelReachEnvs
from test_ppo import small_model


def _cfg():
  return LearnerCfg(ppo=PPOCfg(horizon=8, seq_len=4, num_minibatches=2, learning_rate=1e-3), model=small_model())


@pytest.mark.parametrize("env_cls", [MemoryEnvs, PixelReachEnvs])
def test_resume_is_bitwise_identical_to_an_uninterrupted_run(tmp_path, env_cls):
  straight = Learner(env_cls(16, seed=3), _cfg(), "cpu", seed=7)
  for _ in range(4):
    straight.iterate(4)

  first = Learner(env_cls(16, seed=3), _cfg(), "cpu", seed=7)
  for _ in range(2):
    first.iterate(4)
  first.save(tmp_path / "ckpt.pt")
  for _ in range(3):  # wander off: the resumed learner must not depend on anything left in memory
    first.iterate(4)
  resumed = Learner(env_cls(16, seed=99), _cfg(), "cpu", seed=123)
  resumed.load(tmp_path / "ckpt.pt")
  assert resumed.iteration == 2
  for _ in range(2):
    resumed.iterate(4)

  for (name, a), b in zip(straight.policy.state_dict().items(), resumed.policy.state_dict().values()):
    assert torch.equal(a, b), name
  assert resumed.ppo.learning_rate == straight.ppo.learning_rate


def test_checkpoint_write_is_atomic(tmp_path, monkeypatch):
  path = tmp_path / "last.pt"
  atomic_save({"iteration": 1}, path)

  def crash(obj, f):
    f.write(b"partial")
    raise RuntimeError("disk full")

  monkeypatch.setattr(torch, "save", crash)
  with pytest.raises(RuntimeError, match="disk full"):
    atomic_save({"iteration": 2}, path)
  monkeypatch.undo()
  assert torch.load(path)["iteration"] == 1
  assert [p.name for p in tmp_path.iterdir()] == ["last.pt"]


def test_checkpoint_from_another_env_is_refused(tmp_path):
  Learner(MemoryEnvs(16), _cfg(), "cpu").save(tmp_path / "m.pt")
  with pytest.raises(ValueError, match="env spec differs"):
    Learner(MemoryEnvs(8), _cfg(), "cpu").load(tmp_path / "m.pt")
