"""Tasks: the Kuka-Allegro grasp-and-lift family. Importing registers them with mjlab."""

from disagg.tasks.registry import GRASP_TASKS, make_env, register_with_mjlab, task_cfg, task_names

register_with_mjlab()

__all__ = ["GRASP_TASKS", "make_env", "task_cfg", "task_names"]
