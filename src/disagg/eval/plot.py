"""`disagg plot`: learning curves of `disagg train` runs against env steps, mean and spread per group.

The x axis is the logged `perf/env_steps` (every learner's env steps at that iteration); a run logged
before that scalar existed falls back to iteration x (its summary.json's env_steps / iterations), and a run
with neither is refused. A group's runs are interpolated onto a common grid over the env steps they all
reached; the line is their mean, the band their min..max.
"""

from __future__ import annotations

import fnmatch
import json
import sys
from pathlib import Path

import numpy as np

from disagg.config import PlotCfg
from disagg.eval.logs import read_scalars

ENV_STEPS = "perf/env_steps"
DEFAULT_TAGS = ("success/instant", "episode/return", "adr/level", "curriculum/gravity", "curriculum/demo_fraction",
                "curriculum/goal_scale", "curriculum/carry_assist")
"""The panels `disagg plot` draws when --tags is not given (those no run logged are left out)."""
QUIET_TAGS = ("curriculum/gravity", "curriculum/demo_fraction", "curriculum/goal_scale", "curriculum/carry_assist")
"""Default panels only some runs log (a task curriculum's): left out without a note."""
GRID_POINTS = 200
"""Points of the common env-step grid a group's runs are interpolated onto."""


def _env_steps(run: Path, scalars: dict[str, list[tuple[int, float]]]) -> dict[int, float]:
  """{iteration: env steps} of a run, from its `perf/env_steps` scalar or its summary.json."""
  if ENV_STEPS in scalars:
    return {step: value for step, value in scalars[ENV_STEPS]}
  summary = run / "summary.json"
  if summary.is_file():
    figures = json.loads(summary.read_text())
    if figures.get("iterations"):
      per_iteration = figures["env_steps"] / figures["iterations"]
      return {step: step * per_iteration for tag in scalars.values() for step, _ in tag}
  raise ValueError(f"{run}: no {ENV_STEPS} scalar and no summary.json, so its env steps are unknown")


def load_run(run: Path, tags: tuple[str, ...]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
  """{tag: (env steps [n], values [n])} of the tags a run logged."""
  if not run.is_dir() or not any(run.glob("events.out.tfevents.*")):
    raise ValueError(f"{run}: no TensorBoard event files (not a `disagg train` log folder)")
  scalars = read_scalars(run)
  steps = _env_steps(run, scalars)
  curves = {}
  for tag in tags:
    points = [(steps[s], v) for s, v in scalars.get(tag, []) if s in steps]
    if points:
      x, y = zip(*sorted(points))
      curves[tag] = (np.asarray(x, dtype=float), np.asarray(y, dtype=float))
  return curves


def group_runs(runs: list[Path], groups: tuple[str, ...]) -> dict[str, list[Path]]:
  """{group name: its runs}: each NAME=GLOB takes the runs whose path matches GLOB; a run no group takes
  is a group of its own, named by its path. Without --group every run is its own group."""
  named: dict[str, str] = {}
  for spec in groups:
    name, sep, pattern = spec.partition("=")
    if not sep or not name or not pattern:
      raise ValueError(f"--group {spec}: must be NAME=GLOB (e.g. dp=runs/*/dp/*)")
    if name in named:
      raise ValueError(f"--group {spec}: the group {name} is given twice")
    named[name] = pattern
  members: dict[str, list[Path]] = {name: [] for name in named}
  for run in runs:
    hits = [name for name, pattern in named.items() if fnmatch.fnmatch(str(run), pattern)]
    if len(hits) > 1:
      raise ValueError(f"{run}: matches the groups {', '.join(hits)}; a run belongs to one group")
    members.setdefault(hits[0] if hits else str(run), []).append(run)
  for name, pattern in named.items():
    if not members[name]:
      raise ValueError(f"--group {name}={pattern}: matches none of the run folders given")
  return members


def band(curves: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
  """(x, mean, min, max) of curves interpolated onto the env steps every one of them reached."""
  if len(curves) == 1:
    x, y = curves[0]
    return x, y, y, y
  lo, hi = max(x[0] for x, _ in curves), min(x[-1] for x, _ in curves)
  grid = np.linspace(lo, hi, GRID_POINTS) if hi > lo else np.array([lo])
  values = np.stack([np.interp(grid, x, y) for x, y in curves])
  return grid, values.mean(0), values.min(0), values.max(0)


def run_plot(cfg: PlotCfg) -> Path:
  """Check every run, group and tag, then write the PNG (nothing is written when any is refused)."""
  if not cfg.run_dirs:
    raise ValueError("no run folders given: pass one or more `disagg train --log-dir` folders")
  out = Path(cfg.out)
  if out.suffix.lower() != ".png":
    raise ValueError(f"--out {out}: must be a .png file")
  tags = DEFAULT_TAGS if cfg.tags is None else tuple(cfg.tags)
  if not tags:
    raise ValueError("--tags (none): give one or more scalar tags (e.g. --tags success/instant adr/level)")
  runs = [Path(r) for r in cfg.run_dirs]
  members = group_runs(runs, tuple(cfg.group))
  loaded = {run: load_run(run, tags) for run in runs}
  missing = [tag for tag in tags if not any(tag in curves for curves in loaded.values())]
  if cfg.tags is not None and missing:
    raise ValueError(f"--tags {missing[0]}: none of the runs logged it")
  noted = [tag for tag in missing if tag not in QUIET_TAGS]
  if noted:
    print(f"[disagg] plot: no run logged {', '.join(noted)}: left out (a short run may end no episode)",
          file=sys.stderr)
  tags = [tag for tag in tags if tag not in missing]
  if not tags:
    raise ValueError(f"none of the runs logged any of the default tags ({' '.join(DEFAULT_TAGS)}): name some with --tags")

  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  fig, axes = plt.subplots(1, len(tags), figsize=(5 * len(tags), 3.8), squeeze=False)
  colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
  for ax, tag in zip(axes[0], tags):
    for i, (name, group) in enumerate(members.items()):
      curves = [loaded[run][tag] for run in group if tag in loaded[run]]
      if not curves:
        continue
      x, mean, low, high = band(curves)
      color = colors[i % len(colors)]
      ax.plot(x, mean, color=color, label=f"{name} ({len(curves)} run{'s' if len(curves) > 1 else ''})")
      if len(curves) > 1:
        ax.fill_between(x, low, high, color=color, alpha=0.25, linewidth=0)
    ax.set_title(tag)
    ax.set_xlabel("env steps")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
  fig.suptitle(cfg.title or "mean over each group's runs (band: min..max)", fontsize=9)
  fig.tight_layout()
  out.parent.mkdir(parents=True, exist_ok=True)
  fig.savefig(out, dpi=110)
  plt.close(fig)
  return out
