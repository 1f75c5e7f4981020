"""Tasks: the Kuka-Allegro grasp-and-lift family. mjlab loads this package as its `mjlab.tasks` entry point;
`mjlab_plugin` registers the tasks with mjlab's registry when that registry is imported."""

from disagg.tasks import mjlab_plugin  # noqa: F401  (registers with mjlab's task registry, lazily)
from disagg.tasks.registry import GRASP_TASKS, make_env, task_cfg, task_names

__all__ = ["GRASP_TASKS", "make_env", "task_cfg", "task_names"]
