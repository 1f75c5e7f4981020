"""Reading a run's TensorBoard scalars back, and writing a protocol's table (benchmarks, experiment
protocols and plots use these)."""

from __future__ import annotations

import json
from pathlib import Path


def read_scalars(log_dir: Path, prefix: str = "") -> dict[str, list[tuple[int, float]]]:
  """{tag: [(step, value), ...]} for every scalar tag under `prefix` in the event files of `log_dir`."""
  from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

  events = EventAccumulator(str(log_dir), size_guidance={"scalars": 0})
  events.Reload()
  return {tag: [(e.step, e.value) for e in events.Scalars(tag)]
          for tag in events.Tags()["scalars"] if tag.startswith(prefix)}


def write_table(out: Path, text: str, rows) -> tuple[Path, Path]:
  """Write a protocol's table as `out`/table.md (`text`) and `out`/table.json (`rows`); returns both paths."""
  out.mkdir(parents=True, exist_ok=True)
  md, js = out / "table.md", out / "table.json"
  md.write_text(text + "\n")
  js.write_text(json.dumps(rows, indent=2) + "\n")
  return md, js
