"""Task names -> task configs and envs; the grasp tasks are also registered with mjlab's registry."""

from __future__ import annotations

import copy
from dataclasses import replace

import torch

from disagg.sim.backends import building_with
from disagg.tasks.grasp import GraspEnv, GraspTaskCfg, make_env_cfg
from disagg.tasks.quiet import building

GRASP_TASKS: dict[str, str] = {
  "Disagg-Grasp-KukaAllegro-State": "state",
  "Disagg-Grasp-KukaAllegro-Depth": "depth",
  "Disagg-Grasp-KukaAllegro-StereoRGB": "stereo_rgb",
}
"""Task name -> sensor kind."""


def task_names() -> list[str]:
  return list(GRASP_TASKS)


def task_cfg(name: str) -> GraspTaskCfg:
  """The default config of a named task."""
  if name not in GRASP_TASKS:
    raise ValueError(f"--task {name}: unknown; must be one of {', '.join(GRASP_TASKS)}")
  return GraspTaskCfg(kind=GRASP_TASKS[name])


def make_env(name: str, num_envs: int, device: str = "cpu", cfg: GraspTaskCfg | None = None,
             play: bool = False, seed: int | None = None, env_offset: int = 0) -> GraspEnv:
  """Build a named task's env; `cfg` overrides its default config (its `kind` must match the name).

  `env_offset` is the index of its first env among all the run's envs: world i holds object
  (env_offset + i) mod K, so several simulators together cover the object set."""
  default = task_cfg(name)
  cfg = copy.deepcopy(cfg) if cfg is not None else default
  if cfg.kind != default.kind:
    raise ValueError(f"task {name} has sensors '{default.kind}', the config given has '{cfg.kind}'")
  cfg.check_backend()
  if cfg.backend != "warp" and torch.device(device).type != "cpu":
    raise ValueError(f"--env.backend {cfg.backend} on device {device!r}: classic MuJoCo steps on the CPU; use "
                     "--device cpu for the sims (a learner on a GPU gets their data over the wire: --sims S)")
  with building(), building_with(cfg.backend, threads=cfg.backend_threads):
    env_cfg = make_env_cfg(cfg, num_envs, play=play, env_offset=env_offset, device=device)
    env_cfg.seed = seed
    num_objects = len(env_cfg.scene.entities["object"].variants)
    adr = cfg if cfg.randomization.enabled and not play else None
    return GraspEnv(env_cfg, device=device, goal=cfg.table.goal, success_threshold=cfg.rewards.success_threshold,
                    num_objects=num_objects, env_offset=env_offset, task=adr,
                    cpu_graph=cfg.cpu_graph and cfg.backend == "warp",
                    gravity_start=cfg.gravity_start, demo_starts=cfg.demo_starts,
                    demo_start_fraction=cfg.demo_start_fraction, rewards=cfg.rewards,
                    carry_assist=(cfg.carry_assist_gain, cfg.carry_assist_height, cfg.table.top))


def _rsl_rl_cfg(name: str):
  """Lets mjlab's own `train` script run the state task with rsl_rl (our learner is `disagg train`)."""
  from mjlab.rl import RslRlOnPolicyRunnerCfg

  cfg = RslRlOnPolicyRunnerCfg(experiment_name=name.lower())
  actor = ("proprio", "object") if GRASP_TASKS[name] == "state" else ("proprio",)
  return replace(cfg, obs_groups={"actor": actor, "critic": ("proprio", "privileged")})


def register_with_mjlab() -> None:
  """Make the grasp tasks visible to mjlab tooling (`list_envs`, `train`, `play`)."""
  from mjlab.tasks.registry import list_tasks, register_mjlab_task

  registered = set(list_tasks())
  for name in GRASP_TASKS:
    if name not in registered:
      cfg = task_cfg(name)
      register_mjlab_task(task_id=name, env_cfg=make_env_cfg(cfg, 1, device="cuda"),
                          play_env_cfg=make_env_cfg(cfg, 1, play=True, device="cuda"), rl_cfg=_rsl_rl_cfg(name))
