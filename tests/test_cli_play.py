"""`disagg play` writes its pictures, and refuses bad input before writing anything."""

import imageio.v2 as imageio

from disagg.cli import main


def test_play_writes_a_frame_grid_and_a_video(tmp_path, capsys):
  out = tmp_path / "play"
  code = main(["play", "--task", "Disagg-Grasp-KukaAllegro-Depth", "--num-envs", "2", "--steps", "3",
               "--resolution", "80x60", "--device", "cpu", "--out", str(out)])
  assert code == 0
  frames = imageio.imread(out / "frames.png")
  assert frames.ndim == 3 and frames.shape[2] == 3 and frames.std() > 1.0
  assert (out / "video.mp4").stat().st_size > 0
  assert "env-steps/s" in capsys.readouterr().out


def test_unsupported_resolution_is_refused_and_writes_nothing(tmp_path, capsys):
  out = tmp_path / "play"
  code = main(["play", "--num-envs", "2", "--steps", "2", "--resolution", "100x100", "--out", str(out)])
  assert code == 2
  assert "--resolution 100x100: must be one of 80x60, 160x120, 320x240" in capsys.readouterr().err
  assert not out.exists()


def test_bad_objects_folder_is_refused_and_writes_nothing(tmp_path, capsys):
  empty = tmp_path / "meshes"
  empty.mkdir()
  out = tmp_path / "play"
  code = main(["play", "--num-envs", "2", "--steps", "2", "--objects", str(empty), "--out", str(out)])
  assert code == 2
  assert f"--objects {empty}: holds no" in capsys.readouterr().err
  assert not out.exists()


def test_unknown_task_and_command_are_refused(capsys):
  assert main(["play", "--task", "Nope"]) == 2
  assert "--task Nope: unknown" in capsys.readouterr().err
  assert main(["fly"]) == 2
  assert "command fly: must be one of" in capsys.readouterr().err


def test_play_of_the_state_task_films_through_an_unobserved_camera(tmp_path):
  out = tmp_path / "state"
  code = main(["play", "--task", "Disagg-Grasp-KukaAllegro-State", "--num-envs", "2", "--steps", "2",
               "--resolution", "80x60", "--actions", "zero", "--device", "cpu", "--out", str(out)])
  assert code == 0
  assert imageio.imread(out / "frames.png").std() > 1.0


def test_play_runs_the_scripted_grasp_and_reports_its_success_rate(tmp_path, capsys):
  out = tmp_path / "oracle"
  code = main(["play", "--task", "Disagg-Grasp-KukaAllegro-State", "--num-envs", "1", "--steps", "30",
               "--resolution", "80x60", "--actions", "oracle", "--device", "cpu", "--out", str(out)])
  assert code == 0
  printed = capsys.readouterr().out
  assert "oracle actions" in printed and "success rate 0.000" in printed  # 0.5 s: still approaching
  assert imageio.imread(out / "frames.png").std() > 1.0 and (out / "video.mp4").stat().st_size > 0


def test_the_scripted_grasp_needs_the_palm_action_space(tmp_path, capsys):
  out = tmp_path / "oracle"
  code = main(["play", "--task", "Disagg-Grasp-KukaAllegro-State", "--num-envs", "1", "--steps", "2",
               "--action", "joint", "--actions", "oracle", "--device", "cpu", "--out", str(out)])
  assert code == 2
  assert "--actions oracle drives the palm action space" in capsys.readouterr().err
  assert not out.exists()
