"""sb3-crr: Critic Regularized Regression for Stable-Baselines3."""

from sb3_crr.abm import ABM
from sb3_crr.bcq import BCQ
from sb3_crr.buffers import OfflineReplayBuffer
from sb3_crr.crr import CRR
from sb3_crr.d4pg import D4PG
from sb3_crr.datasets import OfflineDataset
from sb3_crr.envs import make_env
from sb3_crr.offline import load_model
from sb3_crr.policies import (
    CnnLstmPolicy,
    CnnPolicy,
    CRRPolicy,
    MlpLstmPolicy,
    MlpPolicy,
    MultiInputLstmPolicy,
    MultiInputPolicy,
    RecurrentCRRPolicy,
)
from sb3_crr.version import __version__

__all__ = [
    "ABM",
    "BCQ",
    "CRR",
    "D4PG",
    "CRRPolicy",
    "CnnLstmPolicy",
    "CnnPolicy",
    "MlpLstmPolicy",
    "MlpPolicy",
    "MultiInputLstmPolicy",
    "MultiInputPolicy",
    "OfflineDataset",
    "OfflineReplayBuffer",
    "RecurrentCRRPolicy",
    "__version__",
    "load_model",
    "make_env",
]
