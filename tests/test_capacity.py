"""The capacity plan's arithmetic on synthetic figures (DP against splits, fixed against per-env costs), and
the max-envs search, which stops cleanly at a memory cap."""

import pytest

from disagg.capacity import Figures, Node, learner_costs, plan, row
from disagg.capacity.measure import in_child, spec_to_json
from disagg.capacity.search import largest_that_fits
from disagg.envs.spec import EnvSpec, ObsSpec

MB, GB = 1e6, 1e9


def figures(**kw) -> Figures:
  base = dict(task="T", resolution="160x120", model="m", horizon=16, sim_fixed_bytes=1 * GB,
              sim_bytes_per_env=10 * MB, learner_fixed_bytes=1 * GB, storage_bytes_per_env=1 * MB,
              minibatch_fixed_bytes=1 * GB, minibatch_bytes_per_env=100 * MB, sim_steps_per_s=1000.0,
              infer_steps_per_s=4000.0, update_steps_per_s=2000.0)
  return Figures(**(base | kw))


NODE = Node(gpus=4, memory_bytes=48 * GB)


def by_name(rows):
  return {r.name: r for r in rows}


def test_a_per_env_mini_batch_peak_favours_data_parallel():
  """4 mini-batches: a learner pays 1 + 100 / 4 MB per env, so one learner GPU holds fewer envs than 4 DP GPUs."""
  rows = by_name(plan(figures(), NODE, num_minibatches=4))
  assert rows["DP"].envs == 4 * ((48 - 3) * 1000 // 36)  # per GPU: 45 GB / (10 + 26) MB
  assert rows["3+1"].envs == (48 - 2) * 1000 // 26 // 3 * 3  # the same envs on every sim
  assert rows["3+1"].limit == "learner GPUs"
  assert rows["2+2"].envs == 2 * ((48 - 2) * 1000 // 26) // 2 * 2
  assert rows["DP"].best and sum(r.best for r in rows.values()) == 1


def test_a_fixed_mini_batch_peak_is_paid_once_by_a_split():
  """2560 samples = 160 envs per mini-batch: a 16 GB peak every DP GPU pays; the split's sims limit it."""
  rows = by_name(plan(figures(), NODE, minibatch_samples=16 * 160))
  per_gpu = (48 - 1 - 2 - 16) * 1000 // 11
  assert rows["DP"].envs == 4 * (per_gpu - per_gpu % 160)  # whole mini-batches on every learner
  on_sims = 3 * ((48 - 1) * 1000 // 10)
  assert rows["3+1"].envs == on_sims - on_sims % 480  # and the same envs on every sim
  assert rows["3+1"].limit == "sim GPUs" and rows["3+1"].best
  assert rows["3+1"].envs > rows["DP"].envs


def test_costs_follow_the_mini_batch_mode():
  fig = figures()
  assert learner_costs(fig, 4, None) == (2 * GB, 26 * MB, 4)
  assert learner_costs(fig, None, 16 * 160) == (18 * GB, 1 * MB, 160)


def test_fixed_costs_beyond_a_gpu_leave_data_parallel_empty_and_a_split_standing():
  rows = by_name(plan(figures(minibatch_fixed_bytes=46 * GB), NODE, num_minibatches=1))
  assert rows["DP"].envs == 0 and "fixed costs" in rows["DP"].limit
  assert rows["3+1"].envs == 9  # 1 GB left for 101 MB envs: 9, and the 3 sims' 3 each
  assert rows["1+3"].envs == 27 and rows["1+3"].best


def test_rates_and_nodes():
  two = Node(gpus=4, memory_bytes=48 * GB, nodes=2)
  one, both = by_name(plan(figures(), NODE, num_minibatches=4)), by_name(plan(figures(), two, num_minibatches=4))
  assert one["DP"].steps_per_s == pytest.approx(4 / (1 / 1000 + 1 / 4000 + 1 / 2000))
  # 3 sims step 3000/s, faster than one learner infers (4000/s is not the limit), then the update waits
  assert one["3+1"].steps_per_s == pytest.approx(1 / (1 / 3000 + 1 / 2000))
  assert both["3+1"].envs == 2 * one["3+1"].envs and both["DP"].steps_per_s == pytest.approx(2 * one["DP"].steps_per_s)


def test_flags_form_the_topologies_the_runtime_has():
  rows = by_name(plan(figures(), NODE, num_minibatches=4))
  assert rows["2+1"].flags == f"--sims 2 --learners 1 --num-envs {rows['2+1'].envs // 2}"
  assert rows["2+2"].flags.startswith("--sims 1 --learners 2")
  assert rows["1+2"].flags == ""  # one sim would serve two learners
  assert len(rows) == 1 + 6  # DP and every S + L <= 4


@pytest.mark.parametrize("make, match", [
  (lambda: Node(gpus=0), "--gpus 0: must be >= 1"),
  (lambda: Node(memory_bytes=0), "--gpu-memory 0 GB: must be > 0"),
  (lambda: Node(nodes=0), "--nodes 0"),
  (lambda: row(figures(), NODE, 3, 2, num_minibatches=4), "3 sims \\+ 2 learners: cannot be formed on a node of 4"),
  (lambda: row(figures(), NODE, 0, 5, num_minibatches=4), "cannot be formed"),
  (lambda: plan(figures(), NODE, num_minibatches=4, minibatch_samples=16), "give exactly one"),
  (lambda: plan(figures(), NODE, minibatch_samples=20), "minibatch-samples 20: must be a positive multiple"),
  (lambda: plan(figures(sim_bytes_per_env=0), NODE, num_minibatches=4), "sim_bytes_per_env 0"),
])
def test_bad_input_is_refused_with_the_value_named(make, match):
  with pytest.raises(ValueError, match=match):
    make()


def test_figures_round_trip_through_json_and_refuse_another_version():
  fig = figures()
  assert Figures.from_json(fig.to_json()) == fig
  with pytest.raises(ValueError, match="version 0"):
    Figures.from_json(fig.to_json() | {"version": 0})


def test_the_search_brackets_the_largest_count_that_fits():
  low, high, tries = largest_that_fits(lambda n: n <= 1000, start=64, precision=0.05)
  assert [n for n, _ in tries[:5]] == [64, 128, 256, 512, 1024]
  assert low <= 1000 < high and high - low <= 0.05 * low
  assert all(ok == (n <= 1000) for n, ok in tries)
  assert largest_that_fits(lambda n: False, start=8)[:2] == (0, 1)
  assert largest_that_fits(lambda n: True, start=8, limit=100)[:2] == (64, None)


def test_a_learner_past_its_memory_cap_reports_out_of_memory_and_the_caller_goes_on():
  """Two fresh processes: 64 envs of a small model fit in 256 MB beyond the imports; 4,096 do not (their
  uint16 depth alone is 4,096 x 16 x 60 x 80 x 2 bytes = 629 MB)."""
  spec = spec_to_json(EnvSpec(obs=(ObsSpec("proprio", (8,), "float32"), ObsSpec("depth", (1, 60, 80), "uint16")),
                              action_dim=2, num_envs=1, episode_length=8))
  model = dict(conv_channels=[8, 16], actor_rnn_hidden=32, actor_rnn_layers=1, actor_mlp=[32], critic_rnn_hidden=32,
               critic_mlp=[32])

  def run(envs):
    return in_child(dict(kind="learner", layout="ours", spec=spec, model=model, envs=envs, device="cpu", horizon=16,
                         seq_len=16, minibatch_envs=envs // 4), memory_cap=256 * 2 ** 20)

  assert run(64)["storage_bytes"] > 64 * 16 * 60 * 80 * 2
  failed = run(4096)
  assert failed["out_of_memory"] and failed["error"]
