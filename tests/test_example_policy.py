"""examples/policies/grasp_state_cpu.pt, the README tour's State teacher: on the paper's task (level 0, full
gravity, normal resets) it reaches the cuboid, closes on it and lifts it off the table, as its docs say."""

from pathlib import Path

import pytest

POLICY = Path(__file__).parents[1] / "examples" / "policies" / "grasp_state_cpu.pt"


@pytest.fixture(scope="module")
def stages(load_benchmark):
  return load_benchmark("grasp_stages")


def test_the_example_policy_lifts_the_cuboid_from_the_table(stages):
  args = stages.parse_args(["--checkpoint", str(POLICY), "--num-envs", "1", "--seconds", "4"])
  r = stages.measure(args)
  assert r["reach"] == r["contact"] == r["lift"] == 1.0, r
  assert r["highest_lift_m"] > 0.2, r  # held well above the table, not nudged


def test_the_example_policy_carries_the_cuboid_to_a_held_success_under_randomization(tmp_path):
  """`disagg eval` at ADR progress 0.1 on classic MuJoCo (where its carry was taught): 16 randomized episodes,
  at least one held success (measured: 22 of 64, docs/benchmarks.md "The carry correction"; none of 16 would
  come at that rate once in about 800 runs)."""
  from disagg.config import EvalCfg
  from disagg.eval.evaluate import run_eval

  cfg = EvalCfg(checkpoint=POLICY, num_envs=16, episodes=16, adr="0.1", device="cpu", out=tmp_path)
  cfg.env.backend = "mujoco"
  r = run_eval(cfg)
  assert r["curriculum"] == "none" and r["backend"] == "mujoco" and r["episodes"] == 16, r
  assert r["episode_success_rate"] > 0, r
