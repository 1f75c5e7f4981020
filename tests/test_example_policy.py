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
