"""The configs the command line exposes (tyro builds every flag from these dataclasses)."""

from __future__ import annotations

import copy
import sys
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Annotated, ClassVar, Literal

import torch
import tyro

from disagg.capacity.plan import GpuCosts
from disagg.rl.distill import DistillerCfg
from disagg.rl.learner import LearnerCfg
from disagg.rl.models import ModelCfg
from disagg.rl.student import StudentCfg
from disagg.runtime.topology import TopologyCfg, check_device
from disagg.tasks.grasp import GraspTaskCfg
from disagg.tasks.grasp.binpack import BinCfg, MachineCfg, default_scene_task
from disagg.tasks.grasp.env_cfg import EVAL_HOLD_S, EXTRA_OBS, TRAIN_HOLD_S
from disagg.tasks.grasp.cameras import parse_resolution

Device = str
"""cpu, cuda (the first GPU, or cpu with a warning when none is visible) or cuda:<i> (the torch convention)."""
DEVICES = "cpu, cuda or cuda:<i>"


def check_device_flag(device: str) -> None:
  """Refuse a --device this machine cannot run ('cuda' always can: it falls back to cpu)."""
  if device != "cuda":
    check_device("--device", device, torch.cuda.device_count(), DEVICES)


def resolve_device(device: str) -> str:
  """--device as a torch device: 'cuda' -> 'cuda:0' when a GPU is visible, else 'cpu' with a warning; 'cpu'
  and 'cuda:<i>' as given when this machine has that GPU (else the error names what it has)."""
  check_device_flag(device)
  if device != "cuda":
    return device
  if torch.cuda.is_available():
    return "cuda:0"
  print("[disagg] no GPU visible: running on cpu", file=sys.stderr)
  return "cpu"


@dataclass
class TaskSelect:
  """Which task to run, with the most used task knobs lifted to the top level."""

  task: str = "Disagg-Grasp-KukaAllegro-Depth"
  """Task name: Disagg-Grasp-KukaAllegro-{State,Depth,StereoRGB}, Disagg-Toy-{Memory,PixelReach}, or an mjlab task."""
  num_envs: int = 16
  """Parallel environments (worlds)."""
  device: Device = "cuda"
  """Device: cpu, cuda (the first GPU; cpu, with a warning, when none is visible) or cuda:<i>. With several
  ranks it only says cpu or GPU: --sim-devices / --learner-devices place them."""
  seed: int = 0
  """Seed of the environment's random streams."""
  resolution: str | None = None
  """Camera image size: 80x60, 160x120 or 320x240; None: the task's (160x120)."""
  objects: Path | None = None
  """Folder of OBJ/STL meshes to grasp instead of the procedural set."""
  action: Literal["joint", "palm"] | None = None
  """Action space: 'joint' (23-D) or 'palm' (11-D palm pose + synergies); None: the task's."""
  # Not optional: under AvoidSubcommands an optional default of None would leave no --env.* flags.
  env: GraspTaskCfg = field(default_factory=GraspTaskCfg)
  """Every other task knob (e.g. --env.camera.noise.dropout-prob 0.1); its kind follows --task."""
  verbose: bool = False
  """Show everything the simulator prints while it builds (mjlab's manager tables, MuJoCo's and Warp's
  warnings known to be harmless); without it only the lines not known as noise. `--verbose` alone: True."""
  hold_s: ClassVar[float] = TRAIN_HOLD_S
  """The command's success hold where --env.rewards.hold-s is not given."""

  def resolved_task_cfg(self) -> GraspTaskCfg | None:
    """The grasp-task config with the top-level overrides applied (None for other tasks); checks them."""
    from disagg.envs.factory import check_task
    from disagg.tasks import GRASP_TASKS, task_cfg

    check_task(self.task)
    if self.num_envs < 1:
      raise ValueError(f"--num-envs {self.num_envs}: must be >= 1")
    if self.task not in GRASP_TASKS:
      given = [f for f in ("resolution", "objects", "action") if getattr(self, f) is not None]
      given += ["env"] if self.env != GraspTaskCfg(kind=self.env.kind) else []
      if given:
        raise ValueError(f"--{given[0]} applies to the grasp tasks only, not to --task {self.task}")
      return None
    kind = task_cfg(self.task).kind
    cfg = replace(copy.deepcopy(self.env), kind=kind)
    if self.resolution is not None:
      cfg.camera.resolution = self.resolution
    parse_resolution(cfg.camera.resolution)
    if self.objects is not None:
      cfg.objects.objects_dir = self.objects
    if self.action is not None:
      cfg.action = self.action
    if cfg.rewards.hold_s is None:
      cfg.rewards.hold_s = self.hold_s
    return cfg


@dataclass
class ViewCfg(TaskSelect):
  """What `play` and `eval` share: where their pictures go and how they are made."""

  out: Path = Path("out/play")
  """Folder for frames.png (a grid of several worlds) and video.mp4 (one world)."""
  grid_worlds: int = 8
  """Worlds shown in the frame grid (at most num_envs)."""
  video_fps: int = 30
  """Frame rate of the video (one frame every 60/video_fps policy steps)."""
  num_envs: int = field(default=8)
  """Parallel environments (worlds)."""
  hold_s: ClassVar[float] = EVAL_HOLD_S


@dataclass
class PlayCfg(ViewCfg):
  """`disagg play`: step a task with zero, random or scripted actions and save what its cameras see."""

  steps: int = 120
  """Environment steps to run."""
  checkpoint: Path | None = None
  """A `disagg train` checkpoint: run its policy deterministically instead of --actions."""
  actions: Literal["zero", "random", "oracle"] = "random"
  """Actions to send: all zeros, uniform in [-1, 1], or the scripted grasp (palm actions; about 7 s of
  steps, e.g. --steps 480)."""


@dataclass
class EvalCfg(ViewCfg):
  """`disagg eval`: episodes of a policy (or scripted actions) at an ADR level, with the success figures."""

  checkpoint: Path | None = None
  """A `disagg train` checkpoint: its policy (deterministic), its ADR level for --adr current."""
  actions: Literal["policy", "zero", "random", "oracle"] = "policy"
  """The checkpoint's policy, or zeros, uniform noise in [-1, 1], the scripted grasp (palm actions)."""
  episodes: int = 64
  """Episodes to evaluate (at least; every env runs the same number, ceil(episodes / num_envs))."""
  adr: str = "terminal"
  """Randomization ranges: 'terminal', 'current' (the checkpoint's ADR level) or an ADR progress in [0, 1]."""
  out: Path = Path("out/eval")
  """Folder for results.json, frames.png and video.mp4."""


def _binpack_task() -> GraspTaskCfg:
  return default_scene_task(GraspTaskCfg())


@dataclass
class BinpackCfg(TaskSelect):
  """`disagg binpack`: DextrAH's bin-packing protocol: N objects on the table, the policy (or the scripted
  grasp) lifts one, a state machine carries it to the bin, opens the hand and returns home; again."""

  checkpoint: Path | None = None
  """A `disagg train` (teacher) or `disagg distill` (student) checkpoint; its policy runs deterministically."""
  actions: Literal["policy", "oracle"] = "policy"
  """The checkpoint's policy, or the scripted grasp (palm actions, privileged object state)."""
  objects: int = 30
  """Objects on the table in each world (distinct, from the set)."""
  objects_dir: Path | None = None
  """Folder of OBJ/STL meshes to draw the objects from instead of the procedural set."""
  attempts: int = 60
  """Grasp attempts (at least; every world runs the same number, ceil(attempts / num_envs), fewer when its
  table runs out of objects)."""
  num_envs: int = field(default=4)
  """Parallel worlds, each with its own table of objects."""
  out: Path = Path("out/binpack")
  """Folder for results.json, frames.png (world 0 at its first phase changes) and video.mp4 (world 0)."""
  video_fps: int = 30
  """Frame rate of the video (one frame every 60/video_fps policy steps)."""
  bin: BinCfg = field(default_factory=BinCfg)
  """The bin, and the table area the objects are laid out on."""
  machine: MachineCfg = field(default_factory=MachineCfg)
  """The state machine's thresholds and timings."""
  env: GraspTaskCfg = field(default_factory=_binpack_task)
  """Every other task knob (the object set's sizes default to 0.04-0.075 m here)."""

  def resolved_task_cfg(self) -> GraspTaskCfg | None:
    return TaskSelect.resolved_task_cfg(replace(self, objects=self.objects_dir))


@dataclass
class RunCfg(TaskSelect):
  """What `train` and `distill` share: iterations, log folder, resume, envs per rank, ranks."""

  iterations: int = 100
  """Iterations (each: horizon steps of every env, then the update)."""
  log_dir: Path = Path("runs/train")
  """Folder for TensorBoard events and checkpoints (last.pt, and model_<iteration>.pt per --keep-every)."""
  keep_every: int = 5
  """Keep a copy, model_<iteration>.pt, of every K-th periodic checkpoint before the last iteration (last.pt is
  rewritten at each, and holds the final state); 0 keeps last.pt alone."""
  resume: Path | None = None
  """Checkpoint to continue from; the run then goes on to --iterations in total."""
  num_envs: int = field(default=64)
  """Parallel environments (worlds) of each simulating rank: per sim, or per colocated rank."""
  topology: Annotated[TopologyCfg, tyro.conf.OmitArgPrefixes] = field(default_factory=TopologyCfg)
  """Simulator and learner ranks, devices, timeouts (flags --sims, --learners, --step-timeout, ...)."""


def _toy_model(task: str, model: ModelCfg, default: ModelCfg | None = None, critic: bool = True) -> ModelCfg:
  """`model` with the task's own network defaults (the toys' small ones) in every field left at its global
  default `default` (a field set to the default's value counts as left); `critic` False leaves the critic
  fields out (a student has none)."""
  from disagg.tasks.toy import TOY_MODEL, TOY_TASKS

  if task not in TOY_TASKS:
    return model
  default = default or ModelCfg()
  given = {k: v for k, v in asdict(model).items() if v != getattr(default, k)}
  toy = {k: v for k, v in TOY_MODEL.items() if critic or not k.startswith("critic_")}
  return replace(default, **(toy | given))


@dataclass
class TrainCfg(RunCfg):
  """`disagg train`: PPO on a task, with TensorBoard logs, checkpoints and exact resume."""

  learner: LearnerCfg = field(default_factory=LearnerCfg)
  """PPO, network sizes, observation groups, checkpoint interval."""
  spread_episodes: bool = True
  """Start the envs' first episodes at random points of their length (rsl_rl's `init_at_random_ep_len`, as
  mjlab's and Isaac Lab's train scripts): else they all time out at the same step, each rollout holds one
  slice of the episode, and the policy forgets the episode's start between the resets."""

  def resolved_learner_cfg(self) -> LearnerCfg:
    """--learner with the task's own network defaults (the toys' small ones) in every --learner.model field
    left at its global default."""
    return replace(self.learner, model=_toy_model(self.task, self.learner.model))


@dataclass
class DistillCfg(RunCfg):
  """`disagg distill`: on-policy DAgger of a `disagg train` teacher into a stereo RGB student, with
  TensorBoard logs, checkpoints and exact resume."""

  task: str = "Disagg-Grasp-KukaAllegro-StereoRGB"
  """Task the student acts in; its envs also render what the teacher reads (Disagg-Grasp-KukaAllegro-StereoRGB,
  Disagg-Toy-PixelReachDistill)."""
  teacher: Path | None = None
  """The teacher: a `disagg train` checkpoint (of the Depth or the State grasp task for StereoRGB)."""
  log_dir: Path = Path("runs/distill")
  """Folder for TensorBoard events and student checkpoints (last.pt, and model_<iteration>.pt per --keep-every)."""
  hold_s: ClassVar[float] = EVAL_HOLD_S
  spread_episodes: ClassVar[bool] = False
  """Every distillation episode starts at its reset (DextrAH's)."""
  distill: DistillerCfg = field(default_factory=DistillerCfg)
  """The schedule, the losses and the student network (--distill.student.encoder resnet18, ...)."""

  def teacher_path(self) -> Path:
    if self.teacher is None:
      raise ValueError("--teacher: required (a `disagg train` checkpoint)")
    return self.teacher

  def resolved_task_cfg(self) -> GraspTaskCfg | None:
    """The grasp-task config, with the teacher's resolution, action space and task knobs where the command
    line leaves them out, also emitting the teacher's observation groups and the object position."""
    from disagg.envs.from_checkpoint import say_taken, take_from_checkpoint
    from disagg.rl.teacher import read_checkpoint

    state = read_checkpoint(self.teacher_path())
    say_taken("distill", take_from_checkpoint(self, state, self.teacher_path(), "--teacher", take_task=False),
              self.teacher_path())
    cfg = super().resolved_task_cfg()
    if cfg is None:
      return None
    groups = state["groups"]["actor"]
    wanted = (*cfg.extra_obs, *(g for g in ("depth", "object") if g in groups), self.distill.student.aux_group)
    cfg.extra_obs = tuple(dict.fromkeys(g for g in wanted if g in EXTRA_OBS))
    return cfg

  def resolved_distill_cfg(self) -> DistillerCfg:
    """--distill with the task's own student network defaults, as train's: on the toys (16x16 images) the
    small CNN and sizes in place of the default dextrah encoder (an encoder set to dextrah counts as left)."""
    from disagg.tasks.toy import TOY_TASKS

    student = self.distill.student
    if self.task in TOY_TASKS and student.encoder == StudentCfg.encoder:
      student = replace(student, encoder="cnn")
    student = replace(student, model=_toy_model(self.task, student.model, StudentCfg().model, critic=False))
    return replace(self.distill, student=student)


@dataclass
class PlanCfg:
  """`disagg plan`: measure what one env costs on each side here, then print how many envs data parallelism
  and every sims + learners split hold on a node, the limiting GPU and the expected env-steps/s."""

  task: str | None = None
  """Task to measure (default: Disagg-Grasp-KukaAllegro-Depth, or the --from file's)."""
  resolution: str | None = None
  """Camera image size of a grasp task: 80x60, 160x120 or 320x240 (default: the task's, or the --from file's)."""
  scene: Literal["grasp", "binpack"] | None = None
  """What each sim world holds: 'grasp' (the task's scene, one object) or 'binpack' (`disagg binpack`'s scene:
  --objects objects and a bin); the learner's side is the task's either way (default: grasp, or the --from
  file's)."""
  objects: int | None = None
  """Objects per world of --scene binpack (default: 30, as `disagg binpack`, or the --from file's)."""
  gpus: int = 4
  """GPUs per node."""
  gpu_memory: float = 48.0
  """Memory of each GPU, GB (1e9 bytes)."""
  nodes: int = 1
  """Identical nodes."""
  device: Device = "cuda"
  """Device to measure on: cpu, cuda (the first GPU; cpu, with a warning, when none is visible) or cuda:<i>."""
  from_file: Annotated[Path | None, tyro.conf.arg(name="from")] = None
  """Replay the figures of a `--save`d measurement (taken on another machine, say) instead of measuring."""
  save: Path | None = None
  """Write the measured figures here (JSON) for a later --from."""
  learner: LearnerCfg = field(default_factory=LearnerCfg)
  """The learner to plan for: its network, horizon and mini-batches (--learner.ppo.minibatch-samples K
  makes the mini-batch peak a fixed cost; --learner.ppo.num-minibatches M a cost per env)."""
  overheads: GpuCosts = field(default_factory=GpuCosts)
  """What a GPU holds beyond the measured figures: CUDA context, NCCL buffers, allocator reserve, headroom."""
  sim_envs: tuple[int, ...] = (4, 16, 64)
  """The world counts (two or more, increasing) whose simulator memory gives the per-world slope."""
  sim_repeats: int = 3
  """Rounds of the simulator measurement (each count a fresh process per round); the median slope is kept."""
  minibatch_envs: tuple[int, int] = (32, 64)
  """The two mini-batch env counts whose learner peak gives the per-env slope (best each >= 2 encoder chunks)."""
  sim_steps: int = 5
  """Timed simulator steps per world count (after 2 untimed)."""
  cpu_sims: int = 0
  """Also plan sim processes on each node's CPU cores stepping classic MuJoCo (--env.backend mujoco; the
  State task), every GPU free to learn (0: none)."""
  cpu_sim_steps_per_s: float = 0.0
  """Env-steps/s of one of those CPU sim processes, needed with --cpu-sims (measured:
  benchmarks/env_throughput.py --backends mujoco)."""


@dataclass
class ListCfg:
  """`disagg list`: the tasks, each with its sensor kind, the actor's and the critic's observations, the
  action size and the cameras."""

  mjlab: bool = False
  """Also name mjlab's own registered tasks (importing them takes 10-40 s on a CPU); `--mjlab` alone: True."""


@dataclass
class PlotCfg:
  """`disagg plot`: learning curves of `disagg train` runs against env steps, one panel per tag, one colour
  per group (its runs' mean, and a min..max band), as a PNG."""

  run_dirs: tyro.conf.Positional[tuple[Path, ...]] = ()
  """`disagg train --log-dir` folders to plot."""
  out: Path = Path("plot.png")
  """The PNG to write."""
  group: tuple[str, ...] = ()
  """NAME=GLOB entries: the runs whose path matches GLOB form group NAME (e.g. dp=runs/*/dp/*
  disagg=runs/*/disagg/*); a run no group takes is a group of its own; one two take is refused."""
  tags: tuple[str, ...] | None = None
  """Scalar tags to plot, one panel each (default: success/instant episode/return adr/level, skipping with a
  note those no run logged; a tag given here that no run logged is refused)."""
  title: str = ""
  """Figure title (default: what the line and the band show)."""


@dataclass
class ExportCfg:
  """`disagg export`: a checkpoint's actor as one ONNX or TorchScript file for deployment (observation groups
  in their env dtypes, normalization inside, the LSTM state as explicit inputs and outputs), with export.json
  describing its inputs and outputs."""

  checkpoint: Path = Path("runs/train/last.pt")
  """The checkpoint to export (a `disagg train` policy; only its actor is written)."""
  format: Literal["onnx", "torchscript", "policy"] = "onnx"
  """onnx (for onnxruntime and other ONNX runtimes), torchscript (torch.jit.load, no Python model code), or
  policy: policy.pt, the checkpoint without optimizer state, RNG states and rollout carry (for play, eval,
  distill --teacher and sharing; not for --resume)."""
  out: Path = Path("out/export")
  """Folder for actor.onnx and export.json, actor.pt and export.json, or policy.pt (made if new; files of
  those names are replaced)."""
  opset: int = 18
  """ONNX opset (18: the exporter's own; 17 goes through onnx's version converter)."""
  check_steps: int = 6
  """Steps of random observations on which the written file is compared with PyTorch (0: no check)."""
