"""Start states recorded from the scripted grasp: the demo-start curriculum's episodes begin with the open hand
above the object or lowered around it, closing on it, or with the object already in the closed hand, on the
table or lifted, so that the policy meets the descent and the close and the critic sees what a lift is worth.

A file holds S states, each the robot's joint positions and velocities, the object's pose and velocity (env
frame), the palm controller's state (its tracked palm pose and finger targets: the grip the hand was
closing with) and the object it holds, plus where the states came from (`source`). `benchmarks/
record_demo_starts.py` writes one; `--learner.curriculum.kind demo --env.demo-starts FILE` starts that share
of resets from it (a world starts only from states of the object it holds).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import torch

VERSION = 1
"""The file layout's version."""
SIZES = {"joint_pos": 23, "joint_vel": 23, "object_pose": 7, "object_vel": 6, "palm_pos": 3, "palm_quat": 4,
         "finger_targets": 16}
"""Per-state fields and their sizes: robot joints (arm then hand, the robot's order), the object's position
(env frame) and (w, x, y, z) quaternion, its linear and angular velocity (world axes), the palm controller's
tracked position (env frame) and orientation, and its 16 finger joint targets."""


@dataclass
class DemoStarts:
  states: dict[str, torch.Tensor]
  """{field: [S, size] float32}, `SIZES`'s fields."""
  object_index: torch.Tensor
  """[S] int64 the object (of the procedural set) each state holds."""
  stage: list[str]
  """[S] where each state was taken: 'descending' (the open hand above the object or lowering onto it),
  'closing' (the hand open around the object or closing on it), 'closed' (hand closed on the object, on the
  table) or 'lifted'."""
  source: dict
  """Where they came from: the command, date, commit, task, objects and ranges of the recording."""

  def __len__(self) -> int:
    return len(self.object_index)

  def save(self, path: Path) -> None:
    """Written atomically (a temporary file, then renamed)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"kind": "demo_starts", "version": VERSION, "states": self.states, "object_index": self.object_index,
                "stage": self.stage, "source": self.source}, tmp)
    os.replace(tmp, path)

  @classmethod
  def load(cls, path: Path, num_objects: int | None) -> "DemoStarts":
    """A file of start states for a task of `num_objects` objects (None: any); else a ValueError naming
    --env.demo-starts."""
    where = f"--env.demo-starts {path}"
    if not Path(path).is_file():
      raise ValueError(f"{where}: no such file (record one with benchmarks/record_demo_starts.py)")
    try:
      data = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:  # not a torch file: pickle, zip or EOF errors
      raise ValueError(f"{where}: not a start-state file ({type(err).__name__})") from err
    if not isinstance(data, dict) or data.get("kind") != "demo_starts":
      raise ValueError(f"{where}: not a start-state file (written by benchmarks/record_demo_starts.py)")
    if data.get("version") != VERSION:
      raise ValueError(f"{where}: layout version {data.get('version')}, this build reads {VERSION}")
    index = data["object_index"].long()
    for name, size in SIZES.items():
      x = data["states"].get(name)
      if x is None or tuple(x.shape) != (len(index), size):
        raise ValueError(f"{where}: field {name} is {None if x is None else tuple(x.shape)}, expected "
                         f"({len(index)}, {size})")
    if len(index) == 0 or (num_objects is not None and int(index.max()) >= num_objects):
      raise ValueError(f"{where}: holds objects {sorted(set(index.tolist()))}; the task has {num_objects} "
                       f"(record with --objects {num_objects} or fewer)")
    return cls({k: v.float() for k, v in data["states"].items()}, index, list(data["stage"]), data["source"])

  def of_stage(self, stage: str) -> "DemoStarts":
    """The states taken at `stage` alone (same source); a ValueError naming the stages held when none is."""
    rows = torch.tensor([s == stage for s in self.stage])
    if not bool(rows.any()):
      raise ValueError(f"stage {stage}: none held (the file holds {', '.join(sorted(set(self.stage)))})")
    return DemoStarts({k: v[rows] for k, v in self.states.items()}, self.object_index[rows],
                      [s for s in self.stage if s == stage], self.source)

  def rows_for(self, object_index: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """[n] one state row per world of `object_index` [n] (its own object's, drawn uniformly); a ValueError
    when a world's object has none."""
    rows = torch.empty(len(object_index), dtype=torch.long)
    for obj in object_index.unique().tolist():
      have = (self.object_index == obj).nonzero().squeeze(-1)
      if len(have) == 0:
        raise ValueError(f"--env.demo-starts: no recorded state holds object {obj} (objects recorded: "
                         f"{sorted(set(self.object_index.tolist()))})")
      mine = (object_index.cpu() == obj).nonzero().squeeze(-1)
      rows[mine] = have[torch.randint(len(have), (len(mine),), generator=generator)]
    return rows


def read_state(env, worlds: torch.Tensor) -> dict[str, torch.Tensor]:
  """{field: [n, size]} the current state of `worlds` [n] (indices), in `SIZES`'s layout (CPU float32)."""
  from disagg.tasks.grasp import mdp

  robot, obj = env.scene["robot"], env.scene["object"]
  origins = env.scene.env_origins[worlds]
  term = env.action_manager.get_term(mdp.ACTION_TERM)
  palm_pos, palm_quat, fingers = term.tracking_state()
  pose = obj.data.root_link_pose_w[worlds].clone()
  pose[:, :3] -= origins
  state = {"joint_pos": robot.data.joint_pos[worlds], "joint_vel": robot.data.joint_vel[worlds],
           "object_pose": pose, "object_vel": obj.data.root_link_vel_w[worlds],
           "palm_pos": palm_pos[worlds] - origins, "palm_quat": palm_quat[worlds], "finger_targets": fingers[worlds]}
  return {k: v.detach().float().cpu() for k, v in state.items()}


def write_state(env, worlds: torch.Tensor, state: dict[str, torch.Tensor]) -> None:
  """Put `worlds` [n] (indices) into `state` ({field: [n, size]}): joints, object, and the palm controller's
  tracked pose and finger targets (so the grip goes on from the recorded one, not from the joints' positions).
  The caller runs forward (mjlab's step and reset do, after resetting)."""
  from disagg.tasks.grasp import mdp

  device = env.device
  state = {k: v.to(device) for k, v in state.items()}
  robot, obj = env.scene["robot"], env.scene["object"]
  origins = env.scene.env_origins[worlds]
  robot.write_joint_state_to_sim(state["joint_pos"], state["joint_vel"], env_ids=worlds)
  pose = state["object_pose"].clone()
  pose[:, :3] += origins
  obj.write_root_state_to_sim(torch.cat([pose, state["object_vel"]], dim=-1), env_ids=worlds)
  env.action_manager.get_term(mdp.ACTION_TERM).continue_from(worlds, state["palm_pos"] + origins, state["palm_quat"],
                                                             state["finger_targets"])
