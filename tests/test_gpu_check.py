"""The GPU check script runs end to end at toy sizes on the CPU, and its GPU-mode command lines are accepted by
`disagg train` (on a GPU it is run by hand)."""

from __future__ import annotations

import importlib.util
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "gpu_check.py"


def _gpu_check(monkeypatch):
  spec = importlib.util.spec_from_file_location("gpu_check", SCRIPT)
  module = importlib.util.module_from_spec(spec)
  monkeypatch.setitem(sys.modules, "gpu_check", module)  # its dataclasses look their module up there
  spec.loader.exec_module(module)
  return module


def test_gpu_check_quick_on_cpu():
  done = subprocess.run([sys.executable, str(SCRIPT), "--device", "cpu", "--quick"], capture_output=True, text=True,
                        timeout=900)
  assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
  table = done.stdout
  for part in ("uint16 ops", "sim 4 envs", "learner ours lean", "learner peers", "train 4 envs", "disagg 1 sim + 1 learner"):
    assert f"| {part}" in table, table
  resumed = [(int(a), int(b)) for a, b in re.findall(r"\| resume \| ok: iteration (\d+) -> (\d+)", table)]
  # the training run was stopped by Ctrl-C after its first checkpoint (iteration 2), the disagg run ran 2
  assert len(resumed) == 2 and resumed[0][0] >= 2 and resumed[1] == (2, 3), table
  assert all(b == a + 1 for a, b in resumed), table
  assert "FAILED" not in table


def test_gpu_check_refuses_cuda_without_a_gpu():
  done = subprocess.run([sys.executable, str(SCRIPT), "--device", "cuda"], capture_output=True, text=True, timeout=120)
  assert done.returncode == 2 and "--device cuda:0: no GPU is visible" in done.stderr, done.stderr


def test_the_gpu_mode_command_lines_are_accepted_by_disagg_train(monkeypatch, tmp_path):
  """Parsed and checked as `disagg train` does, on a faked one-GPU machine: every run the full check starts on
  cuda:0 (training, the sim + learner pair, their resumes) is accepted, and needs that GPU."""
  import tyro

  from disagg.cli import TYRO_FLAGS
  from disagg.config import TrainCfg
  from disagg.rl.train import check_train_cfg
  from disagg.runtime.topology import backend, layout

  check = _gpu_check(monkeypatch)
  sizes, device = check.FULL, "cuda:0"
  commands = [check.train_command(device, sizes, tmp_path), check.disagg_command(device, sizes, tmp_path),
              check.resume_command(device, sizes, tmp_path, sizes.disagg_envs, 3, *check.disagg_flags(device))]
  (tmp_path / "last.pt").write_bytes(b"")  # what --resume checks before any rank starts: that the file exists
  cfgs = []
  for cmd in commands:
    assert cmd[1:4] == ["-m", "disagg.cli", "train"]
    cfgs.append(tyro.cli(TrainCfg, args=cmd[4:], config=TYRO_FLAGS))
    with pytest.raises(ValueError, match="--device cuda:0: no GPU is visible here"):
      check_train_cfg(cfgs[-1])
  monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
  for cfg in cfgs:
    check_train_cfg(cfg)
  ranks = layout(cfgs[1].topology, num_gpus=1, device=cfgs[1].device)
  assert [p.device for p in ranks] == ["cuda:0", "cuda:0"] and backend(cfgs[1].topology, ranks) == "gloo"
