"""The Kuka-Allegro grasp-and-lift task on mjlab (DextrAH-G / DextrAH-RGB)."""

from disagg.tasks.grasp.env import GraspEnv
from disagg.tasks.grasp.env_cfg import GraspTaskCfg, make_env_cfg

__all__ = ["GraspEnv", "GraspTaskCfg", "make_env_cfg"]
