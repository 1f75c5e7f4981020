"""`disagg <command>`: every flag comes from the dataclasses in `disagg.config` (tyro)."""

from __future__ import annotations

import os
import sys

import tyro

from disagg.config import BinpackCfg, DistillCfg, EvalCfg, ExportCfg, PlanCfg, PlayCfg, PlotCfg, TrainCfg

TYRO_FLAGS = (tyro.conf.AvoidSubcommands, tyro.conf.FlagConversionOff)
"""mjlab's tyro flags without its Python syntax for collections: sequence flags take space-separated values
(`--learner.model.actor-mlp 512 256 128`), as tyro's own, and the help shows them that way."""

QUIET_ENV = "MJLAB_WARP_QUIET"
"""Set to 0 to see Warp report every kernel module it loads or compiles."""


def _quiet_warp() -> None:
  """Warp logs every kernel module it loads; keep the terminal for the progress bar unless asked."""
  import warp

  if os.environ.get(QUIET_ENV, "1").lower() in ("1", "true", "yes"):
    warp.config.quiet = True
    warp.config.log_level = max(warp.config.log_level, warp.LOG_WARNING)


def play(cfg: PlayCfg, argv: list[str]) -> int:
  from disagg.eval.play import run_play

  run_play(cfg)
  return 0


def evaluate(cfg: EvalCfg, argv: list[str]) -> int:
  from disagg.eval.evaluate import run_eval

  run_eval(cfg)
  return 0


def binpack(cfg: BinpackCfg, argv: list[str]) -> int:
  from disagg.eval.binpack import run_binpack

  run_binpack(cfg)
  return 0


def _learn(cfg, argv: list[str], command: str, check, run) -> int:
  """One process, or (under torchrun / our launcher) one rank, or the launcher of every local rank."""
  from disagg.rl.run_loop import TrainingFault

  if "RANK" in os.environ and "WORLD_SIZE" in os.environ:
    from disagg.runtime.run import run_rank

    return run_rank(cfg)
  check(cfg)
  if cfg.topology.world_size > 1:
    from disagg.runtime.launch import launch_local

    return launch_local(argv, cfg, command)
  try:
    run(cfg)
  except TrainingFault as err:
    print(f"disagg {command}: {err}", file=sys.stderr)
    return 3
  return 0


def train(cfg: TrainCfg, argv: list[str]) -> int:
  from disagg.rl.train import check_train_cfg, run_train

  return _learn(cfg, argv, "train", check_train_cfg, run_train)


def distill(cfg: DistillCfg, argv: list[str]) -> int:
  from disagg.rl.distill_run import check_distill_cfg, run_distill

  return _learn(cfg, argv, "distill", check_distill_cfg, run_distill)


def plan(cfg: PlanCfg, argv: list[str]) -> int:
  from disagg.capacity.command import run_plan

  print(run_plan(cfg))
  return 0


def plot(cfg: PlotCfg, argv: list[str]) -> int:
  from disagg.eval.plot import run_plot

  print(f"[disagg] wrote {run_plot(cfg)}")
  return 0


def export(cfg: ExportCfg, argv: list[str]) -> int:
  from disagg.rl.export import export as run_export

  info = run_export(cfg.checkpoint, cfg.format, cfg.out, cfg.opset, cfg.check_steps)

  def shapes(specs: list[dict]) -> str:
    return ", ".join(f"{s['name']} [{', '.join(map(str, s['shape']))}] {s['dtype']}" for s in specs)

  print(f"[disagg] wrote {cfg.out / info['file']} and export.json\n  inputs:  {shapes(info['inputs'])}\n"
        f"  outputs: {shapes(info['outputs'])}")
  if "check" in info:
    diffs = ", ".join(f"{k} {v:.1e}" for k, v in info["check"]["max_abs_diff"].items())
    print(f"  max |exported - PyTorch| over {info['check']['steps']} steps of {info['check']['envs']} envs: {diffs}")
    if "recorded" in info["check"]:
      rec = info["check"]["recorded"]
      diffs = ", ".join(f"{k} {v:.1e}" for k, v in rec["max_abs_diff"].items())
      print(f"  and over the checkpoint's recorded rollout ({rec['steps']} steps of {rec['envs']} envs): {diffs}")
  return 0


COMMANDS = {"train": (TrainCfg, train), "distill": (DistillCfg, distill), "play": (PlayCfg, play),
            "eval": (EvalCfg, evaluate), "binpack": (BinpackCfg, binpack), "plan": (PlanCfg, plan),
            "plot": (PlotCfg, plot), "export": (ExportCfg, export)}


def main(argv: list[str] | None = None) -> int:
  argv = list(sys.argv[1:] if argv is None else argv)
  if not argv or argv[0] not in COMMANDS:
    names = ", ".join(COMMANDS)
    shown = argv[0] if argv else "(none)"
    if argv and argv[0] in ("-h", "--help"):
      print(f"usage: disagg {{{names}}} [--help]")
      return 0
    print(f"disagg: command {shown}: must be one of {names}", file=sys.stderr)
    return 2
  cfg_type, run = COMMANDS[argv[0]]
  import mjlab  # noqa: F401 (configures Warp before any kernel loads)

  _quiet_warp()
  cfg = tyro.cli(cfg_type, args=argv[1:], prog=f"disagg {argv[0]}", config=TYRO_FLAGS)
  try:
    return run(cfg, argv[1:])
  except ValueError as err:
    print(f"disagg {argv[0]}: {err}", file=sys.stderr)
    return 2
  except KeyboardInterrupt as err:  # Ctrl-C, or SIGTERM during training (faults.Interrupted: 128 + signal)
    return getattr(err, "exit_code", 130)


if __name__ == "__main__":
  sys.exit(main())
