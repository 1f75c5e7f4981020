"""The learner: models, storage, PPO, normalizers, the loop that drives an env group, and distillation."""

from disagg.rl.distill import Distiller, DistillerCfg
from disagg.rl.learner import Learner, LearnerCfg
from disagg.rl.models import ModelCfg, Policy
from disagg.rl.ppo import PPO, PPOCfg
from disagg.rl.storage import RolloutStorage
from disagg.rl.student import Student, StudentCfg, load_student

__all__ = ["PPO", "Distiller", "DistillerCfg", "Learner", "LearnerCfg", "ModelCfg", "PPOCfg", "Policy", "RolloutStorage",
           "Student", "StudentCfg", "load_student"]
