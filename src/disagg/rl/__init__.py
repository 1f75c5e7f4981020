"""The learner: models, storage, PPO, normalizers, and the loop that drives an env group."""

from disagg.rl.learner import Learner, LearnerCfg
from disagg.rl.models import ModelCfg, Policy
from disagg.rl.ppo import PPO, PPOCfg
from disagg.rl.storage import RolloutStorage

__all__ = ["PPO", "Learner", "LearnerCfg", "ModelCfg", "PPOCfg", "Policy", "RolloutStorage"]
