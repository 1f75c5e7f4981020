"""benchmarks/grasp_stages.py, where a grasp policy stops: the scripted grasp on the cube, domain randomization
as trained at ADR level 0, gets through the stages in order, and its contact is the fingertips' on the object."""

import pytest

EPISODES = 3
SECONDS = 9.0
"""Within the 10 s episode: the scripted grasp's script (4.1 s), then the rate-limited palm carrying the object
to the goal (at 5 s none was there yet)."""


@pytest.fixture(scope="module")
def stages(load_benchmark):
  return load_benchmark("grasp_stages")


def test_the_scripted_grasp_touches_before_it_lifts_and_lifts_before_it_succeeds(stages):
  args = stages.parse_args(["--task", "Disagg-Grasp-KukaAllegro-State", "--actions", "oracle",
                            "--num-envs", str(EPISODES), "--objects", "1", "--seconds", str(SECONDS)])
  r = stages.measure(args)
  assert r["episodes"] == EPISODES
  assert r["contact"] >= r["lift"] >= r["carry"] >= r["success"] > 0 and r["reach"] > 0, r
  assert r["contact_s"] > 0 and r["highest_lift_m"] > args.lift_m, r
  assert sum(p["share"] for p in r["phases"].values()) == pytest.approx(1.0)
  # The script closes its hand on the object: it carries with a tighter power curl than it approaches with.
  assert r["actions"]["carry"]["power_curl"] > r["actions"]["far"]["power_curl"], r["actions"]


@pytest.mark.parametrize("bad", [["--num-envs", "0"], ["--seconds", "0"], ["--action-noise", "-1"],
                                 ["--noise-correlation", "1"]])
def test_bad_values_are_refused(stages, bad, capsys):
  with pytest.raises(SystemExit):
    stages.parse_args(bad)
  assert bad[0] in capsys.readouterr().err
