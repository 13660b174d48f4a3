"""dmm_rl: failure-aware reinforcement learning on TorchRL (DQN with the Donut Mixture Model penalty)."""

import envs as _envs  # noqa: F401  (registers the gymnasium ids dmm_rl/Shower-v0 and dmm_rl/PegInsertion-v0)
from dmm_rl.memory import FailureMemory
from dmm_rl.transforms import DMMReward, FailureRecorder, flagged, reward_below, terminated_not_truncated

__all__ = [
    "DMMReward",
    "FailureMemory",
    "FailureRecorder",
    "flagged",
    "reward_below",
    "terminated_not_truncated",
]
