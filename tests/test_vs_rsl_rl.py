"""Our PPO against rsl_rl's, side by side on Mjlab-Cartpole-Swingup with mjlab's settings: from the same
weights, the same action noise and the same mini-batch order, three iterations (rollout, returns, normalizer,
adaptive rate, update) agree within floating-point tolerance. Episodes are cut to 0.6 s and the reset noise is
zeroed, so that time-outs, their bootstrap and resets happen inside the first rollout and both envs reset alike."""

import importlib.util
import tempfile
from dataclasses import asdict
from pathlib import Path

import pytest
import torch

pytest.importorskip("rsl_rl")

NUM_ENVS, HORIZON, ITERATIONS, EPISODE_S = 16, 32, 3, 0.6


def _benchmark():
  path = Path(__file__).resolve().parents[1] / "benchmarks" / "vs_rsl_rl.py"
  spec = importlib.util.spec_from_file_location("vs_rsl_rl", path)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module


@pytest.fixture
def short_cartpole(monkeypatch):
  """mjlab's env config with 12-step episodes and noise-free resets (both learners' envs then match)."""
  import mjlab.tasks.registry as registry

  load = registry.load_env_cfg

  def short(*args, **kwargs):
    cfg = load(*args, **kwargs)
    cfg.episode_length_s = EPISODE_S
    for event in cfg.events.values():
      event.params["position_range"] = event.params["velocity_range"] = (0.0, 0.0)
    return cfg

  monkeypatch.setattr(registry, "load_env_cfg", short)


@pytest.mark.parametrize("normalize", [True, False])
def test_three_iterations_equal_rsl_rl_from_the_same_weights_noise_and_minibatches(short_cartpole, monkeypatch,
                                                                                    normalize):
  from mjlab.rl import MjlabOnPolicyRunner, RslRlVecEnvWrapper
  from mjlab.tasks.registry import load_rl_cfg
  import rsl_rl.storage.rollout_storage as rsl_storage

  from disagg.envs.factory import make_env_group
  from disagg.rl import Learner
  from disagg.rl.storage import RolloutStorage

  vs = _benchmark()
  rl_cfg = load_rl_cfg(vs.TASK)
  rl_cfg.num_steps_per_env = HORIZON
  rl_cfg.actor.obs_normalization = rl_cfg.critic.obs_normalization = normalize
  theirs_env = RslRlVecEnvWrapper(vs._env(NUM_ENVS, 0, "cpu"), clip_actions=rl_cfg.clip_actions)
  with tempfile.TemporaryDirectory() as log_dir:
    alg = MjlabOnPolicyRunner(theirs_env, asdict(rl_cfg), log_dir, "cpu").alg
  ours = Learner(make_env_group(vs.TASK, NUM_ENVS, "cpu", 0), vs.mjlab_learner_cfg(HORIZON, normalize), "cpu")
  policy = ours.policy
  theirs = {"actor": alg.actor.mlp, "critic": alg.critic.mlp}
  pairs = [(policy.actor_mlp[0], theirs["actor"][0]), (policy.actor_mlp[2], theirs["actor"][2]),
           (policy.mu, theirs["actor"][4]), (policy.critic_mlp[0], theirs["critic"][0]),
           (policy.critic_mlp[2], theirs["critic"][2]), (policy.value, theirs["critic"][4])]
  with torch.no_grad():
    for mine, their in pairs:
      mine.weight.copy_(their.weight)
      mine.bias.copy_(their.bias)
    policy.std_param.copy_(alg.actor.distribution.std_param)

  # One noise tensor and one shuffle per iteration for both (rsl_rl reuses its shuffle for every epoch).
  gen = torch.Generator().manual_seed(123)
  noise = torch.randn(ITERATIONS, HORIZON, NUM_ENVS, 1, generator=gen)
  perms = [torch.randperm(NUM_ENVS * HORIZON, generator=gen) for _ in range(ITERATIONS)]
  at = {"iteration": 0, "theirs": 0, "ours": 0}
  dist = alg.actor.distribution

  def their_sample():
    t = at["theirs"]
    at["theirs"] += 1
    normal = dist._distribution
    return normal.mean + noise[at["iteration"], t] * normal.stddev if t < HORIZON else normal.mean  # update: unused

  def our_noise(self, action_dim):
    at["ours"] += 1
    return noise[at["iteration"], at["ours"] - 1]

  class Torch:  # rsl_rl's storage module sees torch with randperm replaced
    def __getattr__(self, name):
      return getattr(torch, name)

    @staticmethod
    def randperm(n, **kwargs):
      return perms[at["iteration"]].clone()

  monkeypatch.setattr(dist, "sample", their_sample)
  monkeypatch.setattr(rsl_storage, "torch", Torch())
  monkeypatch.setattr(Learner, "_noise", our_noise)
  monkeypatch.setattr(RolloutStorage, "minibatch_samples",
                      lambda self, k, generator: list(perms[at["iteration"]].chunk(k)))

  obs = theirs_env.get_observations()
  alg.train_mode()
  close = dict(rtol=1e-4, atol=1e-5)
  for iteration in range(ITERATIONS):
    at.update(iteration=iteration, theirs=0, ours=0)
    with torch.inference_mode():
      for _ in range(HORIZON):
        obs, rewards, dones, extras = theirs_env.step(alg.act(obs))
        alg.process_env_step(obs, rewards, dones, extras)
      alg.compute_returns(obs)
    ours.rollout()
    mine, their = ours.storage, alg.storage
    assert mine.dones.any(), "time-outs must happen inside the rollout"
    torch.testing.assert_close(mine.dones, their.dones.squeeze(-1).bool())
    for name, a, b in (("observations", mine.obs["actor"].reshape(HORIZON, NUM_ENVS, -1), their.observations["actor"]),
                       ("actions", mine.actions, their.actions), ("values", mine.values, their.values.squeeze(-1)),
                       ("rewards + time-out bootstrap", mine.rewards, their.rewards.squeeze(-1)),
                       ("returns", mine.returns, their.returns.squeeze(-1))):
      torch.testing.assert_close(a, b, **close, msg=lambda m, n=name, i=iteration: f"iteration {i}, {n}: {m}")
    if normalize:
      for group in ("actor", "critic"):
        norm, their_norm = policy.norms[group], getattr(alg, group).obs_normalizer
        torch.testing.assert_close(norm.mean.float(), their_norm.mean, **close)
        torch.testing.assert_close(norm.std.float(), their_norm.std, **close)
    their_losses = alg.update()
    our_losses = ours.ppo.update(mine, ours.shuffle_generator)
    assert our_losses["learning_rate"] == pytest.approx(alg.learning_rate, rel=1e-5), f"iteration {iteration}"
    assert our_losses["entropy"] == pytest.approx(their_losses["entropy"], rel=1e-5)
    for mine_layer, their_layer in pairs:
      torch.testing.assert_close(mine_layer.weight, their_layer.weight, **close)
      torch.testing.assert_close(mine_layer.bias, their_layer.bias, **close)
    torch.testing.assert_close(policy.std_param, dist.std_param, **close)
  theirs_env.close()
  ours.envs.close()
