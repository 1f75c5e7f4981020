"""The experience buffer: env dtypes, hidden states only at sequence starts, analytical size."""

import pytest
import torch

from disagg.envs.spec import EnvSpec, ObsSpec
from disagg.rl.storage import RolloutStorage


def _depth_spec(n=64):
  return EnvSpec(obs=(ObsSpec("proprio", (75,), "float32"), ObsSpec("privileged", (50,), "float32"),
                      ObsSpec("depth", (1, 120, 160), "uint16")), action_dim=11, num_envs=n, episode_length=600)


def test_storage_bytes_match_the_analytical_count():
  h, n, a, seq = 16, 64, 11, 8
  storage = RolloutStorage(_depth_spec(n), ("proprio", "privileged", "depth"), h, seq,
                           {"actor": (2, 1024), "critic": (1, 1024)}, "cpu")
  per_step = 120 * 160 * 2 + (75 + 50) * 4  # observations in env dtype
  per_step += 2 * a * 4 + 5 * 4 + 2 * 1  # actions, means; log-prob, value, reward, advantage, return; 2 masks
  states = (h // seq) * (2 * 2 * 1024 + 2 * 1 * 1024) * 4  # (h, c) at each sequence start only
  analytical = h * n * per_step + n * states
  assert storage.nbytes() == pytest.approx(analytical, rel=0.05)
  assert storage.obs["depth"].dtype == torch.uint16 and storage.obs["depth"].shape == (h, n, 1, 120, 160)
  assert storage.states["actor"][0].shape == (h // seq, 2, n, 1024)


def test_sequence_length_must_divide_the_horizon():
  with pytest.raises(ValueError, match="--ppo.seq-len 5: must divide the horizon 16"):
    RolloutStorage(_depth_spec(4), ("proprio",), 16, 5, {"actor": (1, 8)}, "cpu")


def test_minibatches_split_envs_without_copying_the_buffer():
  storage = RolloutStorage(_depth_spec(8), ("proprio", "depth"), 4, 2, {"actor": (1, 3)}, "cpu")
  storage.obs["proprio"].copy_(torch.arange(4 * 8 * 75, dtype=torch.float32).view(4, 8, 75))
  parts = storage.minibatch_envs(2, torch.Generator().manual_seed(0))
  assert sorted(torch.cat(parts).tolist()) == list(range(8))
  batch = storage.sequences(parts[0])
  seqs = batch["obs"]["proprio"]  # [L=2, S*B=2*4, 75]
  assert seqs.shape == (2, 8, 75)
  env = int(parts[0][1])
  # sequence index s * B + b holds env b's steps s*L .. s*L+L-1
  assert torch.equal(seqs[:, 1], storage.obs["proprio"][0:2, env])
  assert torch.equal(seqs[:, 4 + 1], storage.obs["proprio"][2:4, env])
  assert batch["obs"]["depth"].dtype == torch.uint16
