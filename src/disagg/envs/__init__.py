"""Env-side contract (EnvSpec, StepBatch) and env groups the learner talks to."""

from disagg.envs.local import LocalEnvs, flatten_obs
from disagg.envs.spec import EnvGroupError, EnvSpec, ObsSpec, StepBatch

__all__ = ["EnvGroupError", "EnvSpec", "LocalEnvs", "ObsSpec", "StepBatch", "flatten_obs"]
