"""Domain-randomization ranges live in one structure an ADR curriculum can interpolate."""

from dataclasses import asdict

import pytest

from disagg.tasks.grasp.randomization import RandomizationCfg, nominal


def test_ranges_interpolate_from_initial_to_terminal():
  cfg = RandomizationCfg()
  assert asdict(cfg.ranges_at(0.0)) == asdict(cfg.initial)
  for name, value in asdict(cfg.ranges_at(1.0)).items():
    assert value == pytest.approx(asdict(cfg.terminal)[name]), name
  mid = cfg.ranges_at(0.5)
  lo = (cfg.initial.friction_scale[0] + cfg.terminal.friction_scale[0]) / 2
  assert mid.friction_scale[0] == pytest.approx(lo)


def test_terminal_ranges_contain_the_initial_ones():
  cfg = RandomizationCfg()
  for name, first in asdict(cfg.initial).items():
    last = asdict(cfg.terminal)[name]
    if isinstance(first, tuple):
      assert last[0] <= first[0] and last[1] >= first[1], name
    else:
      assert last >= first, name


def test_alpha_outside_unit_interval_is_refused():
  with pytest.raises(ValueError, match="ADR progress 1.5"):
    RandomizationCfg().ranges_at(1.5)


def test_nominal_is_no_randomization():
  r = nominal()
  assert r.friction_scale == (1.0, 1.0) and r.wrench_accel == 0.0 and r.spawn_rotation == 0.0
  assert r.joint_pos_reset == 0.0 and r.object_pos_noise == 0.0 and r.object_rot_bias == 0.0


def test_bad_ranges_are_refused_with_the_flag_and_what_is_accepted():
  from disagg.tasks.grasp.randomization import RandRanges

  with pytest.raises(ValueError, match=r"spawn-x \(0.1, -0.1\): must satisfy lo <= hi"):
    RandRanges(spawn_x=(0.1, -0.1))
  with pytest.raises(ValueError, match=r"object-mass-scale \(0.0, 1.0\): a scale must be > 0"):
    RandRanges(object_mass_scale=(0.0, 1.0))
  with pytest.raises(ValueError, match=r"joint-friction \(-0.1, 0.0\): must be >= 0"):
    RandRanges(joint_friction=(-0.1, 0.0))
  for name in ("wrench_accel", "joint_pos_reset", "object_pos_noise", "object_rot_bias"):
    with pytest.raises(ValueError, match=f"{name.replace('_', '-')} -1.0: must be >= 0"):
      RandRanges(**{name: -1.0})
  with pytest.raises(ValueError, match="--env.randomization.wrench-radius 0.0: must be > 0"):
    RandomizationCfg(wrench_radius=0.0)
