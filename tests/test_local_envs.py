"""LocalEnvs turns an mjlab env's step into a StepBatch: every declared reward term, and the grasp
task's success, time to success and object index."""

import torch

from disagg.envs.factory import make_env_group
from disagg.envs.local import LocalEnvs

STATE = "Disagg-Grasp-KukaAllegro-State"


def test_any_mjlab_task_returns_each_declared_reward_term():
  group = make_env_group("Mjlab-Cartpole-Swingup", 2, "cpu", seed=0)
  assert group.spec.reward_terms and group.spec.num_objects == 0
  for _ in range(3):
    batch = group.step(torch.zeros(2, group.spec.action_dim))
  assert set(batch.reward_terms) == set(group.spec.reward_terms)
  assert all(t.shape == (2,) and t.dtype == torch.float32 for t in batch.reward_terms.values())
  assert torch.allclose(sum(batch.reward_terms.values()), batch.reward, atol=1e-6), "terms add up to the reward"
  assert batch.success is None and batch.object_index is None and batch.episode_time_to_success is None


def test_grasp_steps_carry_success_time_to_success_and_object_index(envs):
  group = LocalEnvs(envs(STATE))
  assert group.spec.num_objects == 140
  batch = group.step(torch.zeros(4, group.spec.action_dim))
  assert batch.success.dtype == torch.bool and batch.success.shape == (4,) and not batch.success.any()
  assert batch.object_index.dtype == torch.int64 and batch.object_index.tolist() == [0, 1, 2, 3]
  assert batch.episode_time_to_success.dtype == torch.float32
  assert (batch.episode_time_to_success == -1).all()
  assert set(batch.reward_terms) == set(group.spec.reward_terms)
