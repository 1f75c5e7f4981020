"""benchmarks/grasp_stages.py, where a grasp policy stops: the scripted grasp on the cube, domain randomization
as trained at ADR level 0, gets through the stages in order, and its contact is the fingertips' on the object."""

from pathlib import Path

import pytest
import torch

EPISODES = 4
SECONDS = 9.0
"""Within the 10 s episode: the scripted grasp's script (4.1 s), then the rate-limited palm carrying the object
to the goal (at 5 s none was there yet)."""


@pytest.fixture(scope="module")
def stages(load_benchmark):
  return load_benchmark("grasp_stages")


def test_the_scripted_grasp_touches_before_it_lifts_and_lifts_before_it_succeeds(stages):
  """Four objects, one episode each: one object's lockstep episodes can all miss (under the CPU's sparse
  Jacobian the cube's three dropped it at 7 cm), four show every stage."""
  args = stages.parse_args(["--task", "Disagg-Grasp-KukaAllegro-State", "--actions", "oracle",
                            "--num-envs", str(EPISODES), "--objects", str(EPISODES), "--seconds", str(SECONDS)])
  r = stages.measure(args)
  assert r["episodes"] == EPISODES
  assert r["contact"] >= r["lift"] >= r["carry"] >= r["success"] > 0 and r["reach"] > 0, r
  assert r["contact_s"] > 0 and r["highest_lift_m"] > args.lift_m, r
  assert sum(p["share"] for p in r["phases"].values()) == pytest.approx(1.0)
  # The script closes its hand on the object: it carries with a tighter power curl than it approaches with.
  assert r["actions"]["carry"]["power_curl"] > r["actions"]["far"]["power_curl"], r["actions"]


@pytest.mark.parametrize("bad", [["--num-envs", "0"], ["--seconds", "0"], ["--action-noise", "-1"],
                                 ["--noise-correlation", "1"], ["--demo-stage", "lifted"], ["--carry-after-m", "0"],
                                 ["--carry-gain", "-1"]])
def test_bad_values_are_refused(stages, bad, capsys):
  with pytest.raises(SystemExit):
    stages.parse_args(bad)
  assert bad[0] in capsys.readouterr().err


DEMOS = Path(__file__).parents[1] / "examples" / "demo_starts"


def test_demo_starts_start_every_episode_from_the_chosen_stage(stages):
  """From the recorded lifted states the object starts nearer the goal than from the closing ones (on the
  table, 0.46 m below it); a stage the file lacks is refused by name."""
  def nearest(stage: str) -> float:
    args = stages.parse_args(["--task", "Disagg-Grasp-KukaAllegro-State", "--actions", "zero", "--objects", "1",
                              "--num-envs", "2", "--seconds", "0.1", "--demo-starts",
                              str(DEMOS / "cuboid_to_goal.pt"), "--demo-stage", stage])
    r = stages.measure(args)
    assert "(" + stage + " states)" in r["source"]
    return r["closest_goal_m"]

  on_table = nearest("closing")
  assert on_table > 0.43 and nearest("lifted") < on_table - 0.02
  with pytest.raises(SystemExit, match="--demo-stage closing: .*cuboid.pt holds none"):
    stages.demo_stage_file(DEMOS / "cuboid.pt", "closing", Path("."))


@pytest.fixture(scope="module")
def ar_checkpoint(tmp_path_factory) -> Path:
  """A State teacher trained one iteration with AR(1) noise on its synergies only (rho 0 on the 6 palm dims,
  0.9 on the 5)."""
  from disagg.config import TrainCfg
  from disagg.envs.factory import make_env_group
  from disagg.rl import LearnerCfg, PPOCfg
  from disagg.rl.train import run_train
  from test_ppo import small_model

  task, log_dir = "Disagg-Grasp-KukaAllegro-State", tmp_path_factory.mktemp("ar_state")
  ppo = PPOCfg(horizon=4, seq_len=4, num_minibatches=1, noise_correlation=(0.0,) * 6 + (0.9,) * 5)
  cfg = TrainCfg(task=task, iterations=1, num_envs=2, device="cpu", log_dir=log_dir,
                 learner=LearnerCfg(ppo=ppo, model=small_model(actor_rnn_hidden=0, critic_rnn_hidden=0)))
  run_train(cfg, envs=make_env_group(task, 2, "cpu", seed=0), device="cpu")
  return log_dir / "last.pt"


def test_the_sampler_draws_the_learners_ar1_noise_restarting_with_each_episode_then_clips(stages):
  std, rho = torch.tensor([0.5, 2.0]), torch.tensor([0.9, 0.0])
  sampler = stages.PolicySampler(std, rho, 0.0, torch.Generator().manual_seed(3))
  replay = torch.Generator().manual_seed(3)
  mean = torch.tensor([[0.1, -0.2], [0.3, 0.4]])
  starts = [torch.tensor([True, True]), torch.tensor([False, False]), torch.tensor([True, False])]
  last = None
  for step in starts:
    noise = (sampler(mean, step) - mean) / std
    fresh = torch.randn(2, 2, generator=replay)
    expected = fresh if last is None else torch.where(step.unsqueeze(-1), fresh,
                                                      rho * last + (1 - rho * rho).sqrt() * fresh)
    torch.testing.assert_close(noise, expected)
    last = expected
  clipped = stages.PolicySampler(std * 100, rho, 1.0, torch.Generator().manual_seed(3))(mean, starts[0])
  assert clipped.abs().max() == 1.0


def test_sample_takes_the_checkpoints_own_stds_and_noise_correlation(stages, ar_checkpoint, monkeypatch):
  """Every step acts with the sampler's draw around the policy's unclipped mean, from the episode's start."""
  saved = torch.load(ar_checkpoint, map_location="cpu", weights_only=False)
  args = stages.parse_args(["--checkpoint", str(ar_checkpoint), "--num-envs", "2", "--seconds", "0.2",
                            "--sample"])
  calls, draw = [], stages.PolicySampler.__call__

  def spy(self, mean, starts):
    calls.append((mean.clone(), starts.clone(), draw(self, mean, starts)))
    return calls[-1][2]

  monkeypatch.setattr(stages.PolicySampler, "__call__", spy)
  r = stages.measure(args)
  assert len(calls) > 1 and calls[0][1].all() and not calls[1][1].any()
  for mean, _, action in calls:
    assert not torch.equal(action, mean.clamp(-1.0, 1.0))
  # the draws are what the envs got: the phases' mean actions, weighted by their shares, are the draws' mean
  applied = torch.stack([action for _, _, action in calls]).clamp(-1.0, 1.0).mean(dim=(0, 1))
  phases = [(p["share"], r["actions"][name]) for name, p in r["phases"].items() if p["share"] > 0]
  sent = torch.tensor([sum(share * row[a] for share, row in phases) for a in phases[0][1]])
  torch.testing.assert_close(sent, applied, rtol=1e-4, atol=1e-5)
  std = saved["policy"]["log_std"].exp()
  assert f"std {std.min().item():.3g} to {std.max().item():.3g}" in r["source"], r["source"]
  assert "noise correlation 0 0 0 0 0 0 0.9 0.9 0.9 0.9 0.9" in r["source"], r["source"]
  assert args.action_noise == 0.0 and args.noise_correlation == 0.0  # nothing manual on top


@pytest.mark.parametrize("manual", [["--action-noise", "0.1"], ["--noise-dims", "all"],
                                    ["--noise-correlation", "0"]])
def test_sample_is_refused_with_a_manual_noise_flag_or_without_a_checkpoint(stages, manual, capsys):
  with pytest.raises(SystemExit):
    stages.parse_args(["--checkpoint", "policy.pt", "--sample", *manual])  # refused before it is read
  assert f"--sample with {manual[0]}: --sample draws from the checkpoint's own stds" in capsys.readouterr().err
  with pytest.raises(SystemExit):
    stages.parse_args(["--sample"])
  assert "--sample without --checkpoint" in capsys.readouterr().err


def test_returns_fold_time_outs_and_terminations_as_the_learner_does(stages):
  """Two worlds, three steps, gamma 0.5: world 0 times out at step 1 then goes on past the window (bootstrapped
  with its last value), world 1 terminates at step 0 (nothing added) and then runs to the window's end."""
  rewards = torch.tensor([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])
  values = torch.tensor([[10.0, 20.0], [30.0, 40.0], [50.0, 60.0]])
  terminated = torch.tensor([[False, True], [False, False], [False, False]])
  truncated = torch.tensor([[False, False], [True, False], [False, False]])
  last = torch.tensor([100.0, 200.0])
  got = stages.discounted_returns(rewards, values, terminated, truncated, last, gamma=0.5)
  g = 0.5
  w0_2 = 5.0 + g * 100.0  # goes on after the window
  w0_1 = 3.0 + g * 30.0  # a time-out: its own value, nothing after
  w0_0 = 1.0 + g * w0_1
  w1_2 = 6.0 + g * 200.0
  w1_1 = 4.0 + g * w1_2
  w1_0 = 2.0  # a termination
  torch.testing.assert_close(got, torch.tensor([[w0_0, w1_0], [w0_1, w1_1], [w0_2, w1_2]]))


def test_critic_values_are_set_against_returns_per_phase_under_the_scripted_grasp(stages, ar_checkpoint, monkeypatch):
  """The critic is read at every step of each world's episode (its task taken from it); each phase's value is
  the mean of the values it gave there, denormalized by its run's value normalizer."""
  seen = []
  probe = stages.CriticProbe.__call__

  def spy(self, obs, starts):
    seen.append(probe(self, obs, starts))
    return seen[-1]

  folded, fold = [], stages.discounted_returns

  def spy_returns(rewards, values, terminated, truncated, last_value, gamma):
    folded.append((rewards, terminated, truncated))
    return fold(rewards, values, terminated, truncated, last_value, gamma)

  monkeypatch.setattr(stages.CriticProbe, "__call__", spy)
  monkeypatch.setattr(stages, "discounted_returns", spy_returns)
  args = stages.parse_args(["--actions", "oracle", "--critic", str(ar_checkpoint), "--num-envs", "2",
                            "--episode-s", "0.2"])  # 12 steps, then each world's time-out
  r = stages.measure(args)
  v = r["values"]
  steps = len(seen) - 1  # one more call: the value of the state the window ended on
  assert sum(v[p]["steps"] for p in stages.PHASES) == 2 * steps
  rewards, terminated, truncated = folded[0]
  # each step's own flags, not the env's buffer as the last step left it: one time-out per world, at the end
  assert truncated.shape == (steps, 2) and truncated[-1].all() and not truncated[:-1].any() and not terminated.any()
  paid = v["far"]["paid"] if v["near"]["steps"] == 0 else None
  if paid is not None:  # the rewards alone, discounted, from every state: more than one step's worth on average
    assert paid > rewards.mean().item() * 2
  assert v["far"]["steps"] > 0 and v["gamma"] == 0.998 and v["hold_s"] == 10.0  # episodes end as in training
  saved = torch.load(ar_checkpoint, map_location="cpu", weights_only=False)["ppo"]["value_norm"]
  assert float(saved["count"]) > 0  # the run's normalizer has learned something, so denormalizing matters
  assert all(torch.isfinite(x).all() for x in seen)
  assert torch.stack(seen[:-1]).mean().item() == pytest.approx(
    sum(v[p]["value"] * v[p]["steps"] for p in stages.PHASES if v[p]["steps"]) / (2 * steps), rel=1e-5)
  assert r["cage"]["far"]["palm_force_n"] >= 0 and r["cage"]["far"]["palm_lag_m"] is not None


def test_critic_is_refused_when_it_is_not_a_training_checkpoint(stages, tmp_path):
  bad = tmp_path / "notes.pt"
  bad.write_text("not a checkpoint")
  with pytest.raises(ValueError, match="--critic"):
    stages.measure(stages.parse_args(["--actions", "oracle", "--critic", str(bad), "--num-envs", "1"]))


def test_the_carry_assist_walks_only_lifted_worlds_palms_toward_the_goal_clipped_and_lets_go_of_dropped_ones(stages):
  from disagg.tasks.grasp.actions import PalmActionCfg

  palm = PalmActionCfg()  # x box 0.25..0.75: 0.25 m per action unit
  from disagg.tasks.grasp.carry_assist import CarryAssist

  assist = CarryAssist(3, palm.pos_lo, palm.pos_hi, gain=2.0, device="cpu")
  action = torch.zeros(3, 11)
  action[:, 0] = 0.9
  to_goal = torch.tensor([[-0.2, 0.0, 0.3]] * 3)  # 0.2 m short of the goal in x; z: the policy's to lift
  none = torch.zeros(3, dtype=torch.bool)
  assist.advance(0.25, to_goal, none)
  torch.testing.assert_close(assist(action), action)  # nothing lifted: the policy's own actions
  assist.engage(torch.tensor([True, False, True]))
  assist.advance(0.25, to_goal, none)
  out = assist(action)
  # 2 /s x 0.25 s x (-0.2 m / 0.25 m) = -0.4 units
  torch.testing.assert_close(out[:, 0], torch.tensor([0.9 - 0.4, 0.9, 0.9 - 0.4]))
  assert torch.equal(out[:, 1:], action[:, 1:])  # y (none to go), the height, orientation and fingers untouched
  assist.advance(0.25, to_goal / 2, torch.tensor([False, False, True]))  # nearer; world 2's episode ended: it lets go
  torch.testing.assert_close(assist(action)[:, 0], torch.tensor([0.9 - 0.6, 0.9, 0.9]))
  big = action.clone()
  big[:, 0] = -0.8
  assert (assist(big)[:, 0] >= -1.0).all()  # clipped to the box
  big[:, 0] = 1.4  # beyond the box: an engaged world's is clipped before its shift, the others' passed as given
  torch.testing.assert_close(assist(big)[:, 0], torch.tensor([1.0 - 0.6, 1.4, 1.4]))
  assist.advance(0.25, to_goal, torch.tensor([True, False, False]))  # world 0's object fell back: it lets go
  assert not assist.engaged.any() and torch.equal(assist(action), action)


def test_the_carry_assist_runs_on_the_palm_actions_and_says_so(stages):
  args = stages.parse_args(["--task", "Disagg-Grasp-KukaAllegro-State", "--actions", "zero", "--objects", "1",
                            "--num-envs", "1", "--seconds", "0.1", "--carry-assist"])
  r = stages.measure(args)  # the task's default palm actions: it runs, and says what it did
  assert "--carry-assist" in r["source"]
