"""Where a recorded file came from: the commit of the checkout that wrote it."""

from __future__ import annotations

import subprocess
from pathlib import Path


def commit() -> str | None:
  """The checkout's commit (HEAD), or None outside a git checkout."""
  try:
    return subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).parent, capture_output=True, text=True,
                          check=True).stdout.strip()
  except (OSError, subprocess.CalledProcessError):
    return None
