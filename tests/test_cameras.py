"""Camera placement, depth encoding and the depth-noise model."""

import math

import numpy as np
import pytest
import torch

from disagg.tasks.grasp.cameras import (
  CameraCfg, DepthNoiseCfg, camera_poses, corrupt_depth, metres_to_millimetres, parse_resolution)


def test_supported_resolutions_and_a_clear_error_otherwise():
  assert parse_resolution("80x60") == (80, 60) and parse_resolution("320x240") == (320, 240)
  with pytest.raises(ValueError, match=r"--resolution 100x100: must be one of 80x60, 160x120, 320x240"):
    parse_resolution("100x100")
  with pytest.raises(ValueError, match="--resolution"):
    CameraCfg(resolution="640x480")


def test_horizontal_fov_is_48_degrees():
  cfg = CameraCfg(resolution="160x120")
  fovy = math.radians(cfg.fovy_deg)
  assert math.degrees(2 * math.atan(math.tan(fovy / 2) * 160 / 120)) == pytest.approx(48.0)


def test_camera_is_about_a_metre_from_the_table_and_stereo_pair_is_65mm_apart():
  cfg = CameraCfg()
  (pos, _), = camera_poses(cfg, "depth").values()
  assert 0.85 < np.linalg.norm(np.subtract(pos, (0.5, 0.0, 0.25))) < 1.15
  left, right = (np.array(p) for p, _ in camera_poses(cfg, "stereo_rgb").values())
  assert np.linalg.norm(left - right) == pytest.approx(0.065)


def test_millimetres_clip_and_misses_read_far():
  depth = torch.tensor([0.0, -1.0, float("inf"), float("nan"), 0.2, 0.75, 2.0])
  mm = metres_to_millimetres(depth, 0.5, 1.3)
  assert mm.dtype == torch.uint16
  assert mm.to(torch.int32).tolist() == [1300, 1300, 1300, 1300, 500, 750, 1300]


def test_noise_off_by_default_and_each_corruption_changes_the_image():
  assert not DepthNoiseCfg().enabled
  torch.manual_seed(0)
  clean = torch.full((4, 1, 60, 80), 0.9)
  for cfg in (DepthNoiseCfg(dropout_prob=0.2), DepthNoiseCfg(random_pixel_prob=0.2),
              DepthNoiseCfg(correlated_std=0.02), DepthNoiseCfg(stick_prob=1.0, num_sticks=3)):
    noisy = corrupt_depth(clean, cfg, 0.5, 1.3)
    assert noisy.shape == clean.shape and not torch.equal(noisy, clean), cfg
    mm = metres_to_millimetres(noisy, 0.5, 1.3).to(torch.int32)
    assert mm.min() >= 500 and mm.max() <= 1300


def test_dropout_rate_matches_its_probability():
  torch.manual_seed(0)
  noisy = corrupt_depth(torch.full((8, 1, 120, 160), 0.9), DepthNoiseCfg(dropout_prob=0.1), 0.5, 1.3)
  assert (noisy == 1.3).float().mean().item() == pytest.approx(0.1, abs=0.01)


def test_compiled_depth_camera_has_the_configured_fovy(envs):
  env = envs("Disagg-Grasp-KukaAllegro-Depth", resolution="80x60")
  cam = env.sim.mj_model.camera("table/depth_cam")
  assert cam.fovy[0] == pytest.approx(CameraCfg(resolution="80x60").fovy_deg)
  fovy = env.sim.model.cam_fovy
  per_world = fovy[:, cam.id] if fovy.ndim == 2 else fovy[cam.id].expand(env.num_envs)
  assert torch.allclose(per_world.float(), torch.tensor(CameraCfg(resolution="80x60").fovy_deg))
  sensor = env.scene["depth_cam"]
  assert tuple(sensor.data.depth.shape[1:3]) == (60, 80)
