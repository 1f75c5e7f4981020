"""The GPU check script runs end to end at toy sizes on the CPU (on a GPU it is run by hand)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "gpu_check.py"


def test_gpu_check_quick_on_cpu():
  done = subprocess.run([sys.executable, str(SCRIPT), "--device", "cpu", "--quick"], capture_output=True, text=True,
                        timeout=900)
  assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
  table = done.stdout
  for part in ("sim 4 envs", "learner ours lean", "learner peers", "train 4 envs", "disagg 1 sim + 1 learner"):
    assert f"| {part}" in table, table
  assert table.count("| resume | ok: iteration 2 -> 3") == 2, table
  assert "FAILED" not in table


def test_gpu_check_refuses_cuda_without_a_gpu():
  done = subprocess.run([sys.executable, str(SCRIPT), "--device", "cuda"], capture_output=True, text=True, timeout=120)
  assert done.returncode == 2 and "no GPU is visible" in done.stderr
