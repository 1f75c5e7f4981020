"""Reading a run's TensorBoard scalars back (benchmarks, experiment protocols and plots use this)."""

from __future__ import annotations

from pathlib import Path


def read_scalars(log_dir: Path, prefix: str = "") -> dict[str, list[tuple[int, float]]]:
  """{tag: [(step, value), ...]} for every scalar tag under `prefix` in the event files of `log_dir`."""
  from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

  events = EventAccumulator(str(log_dir), size_guidance={"scalars": 0})
  events.Reload()
  return {tag: [(e.step, e.value) for e in events.Scalars(tag)]
          for tag in events.Tags()["scalars"] if tag.startswith(prefix)}
