"""The robot's joint dynamics come from RobotCfg, its fingertips sit at the tips, the flange leaves the hand free."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from mjlab.entity import Entity

from disagg.tasks.grasp.robot import (
  ARM_JOINTS, FINGERTIP_BODIES, FINGERTIP_SITES, FLANGE_BODY, HAND_JOINTS, HAND_PREFIX, RobotCfg,
  home_joint_pos, kuka_allegro_cfg)


def _model(cfg: RobotCfg) -> mujoco.MjModel:
  return Entity(kuka_allegro_cfg(cfg)).compile()


def _dofs(model: mujoco.MjModel, joints) -> np.ndarray:
  return np.array([model.jnt_dofadr[model.joint(name).id] for name in joints])


def test_every_joint_takes_damping_armature_and_friction_from_the_config():
  cfg = RobotCfg(arm_passive_damping=0.3, arm_armature=0.2, arm_frictionloss=0.04,
                 finger_passive_damping=0.02, finger_armature=0.003, finger_frictionloss=0.005)
  model = _model(cfg)
  arm, fingers = _dofs(model, ARM_JOINTS), _dofs(model, HAND_JOINTS)
  np.testing.assert_allclose(model.dof_damping[arm], 0.3)
  np.testing.assert_allclose(model.dof_armature[arm], 0.2)
  np.testing.assert_allclose(model.dof_frictionloss[arm], 0.04)
  np.testing.assert_allclose(model.dof_damping[fingers], 0.02)
  np.testing.assert_allclose(model.dof_armature[fingers], 0.003)
  np.testing.assert_allclose(model.dof_frictionloss[fingers], 0.005)


def test_default_fingers_carry_no_passive_damping_on_top_of_the_pd():
  model = _model(RobotCfg())
  fingers = _dofs(model, HAND_JOINTS)
  np.testing.assert_allclose(model.dof_damping[fingers], 0.0)  # the menagerie XML says 1.0
  kv = -model.actuator_biasprm[[model.actuator(j).id for j in HAND_JOINTS], 2]
  np.testing.assert_allclose(kv, RobotCfg().finger_damping)


@pytest.mark.parametrize("field", ["arm_armature", "finger_passive_damping", "finger_frictionloss"])
def test_negative_joint_dynamics_are_refused(field):
  with pytest.raises(ValueError, match=field):
    RobotCfg(**{field: -0.1})


def _random_finger_pose(model, data, rng) -> None:
  home = home_joint_pos(RobotCfg())
  for j in range(model.njnt):
    name, (lo, hi) = model.joint(j).name, model.jnt_range[j]
    data.qpos[model.jnt_qposadr[j]] = rng.uniform(lo, hi) if name.startswith(HAND_PREFIX) else home[name]
  mujoco.mj_forward(model, data)


def test_fingertip_sites_sit_at_the_far_end_of_each_tip_capsule():
  model = _model(RobotCfg())
  data = mujoco.MjData(model)
  rng = np.random.default_rng(0)
  for _ in range(5):
    _random_finger_pose(model, data, rng)
    for body, site in zip(FINGERTIP_BODIES, FINGERTIP_SITES):
      body_id = model.body(body).id
      (geom,) = [g for g in range(model.ngeom)
                 if model.geom_bodyid[g] == body_id and model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE]
      radius, half = model.geom_size[geom, :2]
      axis = data.geom_xmat[geom].reshape(3, 3)[:, 2]
      end = data.geom_xpos[geom] + axis * (half + radius)
      np.testing.assert_allclose(data.site(site).xpos, end, atol=1e-6)
      # The end lies beyond the distal link: 4.1 cm past the finger's last frame, 5.5 cm on the thumb.
      reach = np.linalg.norm(data.site(site).xpos - data.xpos[body_id])
      assert reach == pytest.approx(0.055 if "th" in body else 0.041, abs=1e-4)


def test_the_flange_never_touches_the_hand():
  model = _model(RobotCfg())
  data = mujoco.MjData(model)
  rng = np.random.default_rng(1)
  flange = model.body(FLANGE_BODY).id
  for _ in range(50):
    _random_finger_pose(model, data, rng)
    bodies = {(model.geom_bodyid[c.geom1], model.geom_bodyid[c.geom2]) for c in data.contact[:data.ncon]}
    assert not any(flange in pair for pair in bodies)
