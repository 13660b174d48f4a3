"""dmm_rl: failure-aware reinforcement learning on TorchRL (DQN with the Donut Mixture Model penalty).

Importing the package registers the gymnasium ids ``dmm_rl/Shower-v0`` and ``dmm_rl/PegInsertion-v0`` (their
entry points are strings into :mod:`dmm_rl.envs`, which the repository keeps in its top-level ``envs/``
folder) and nothing heavier: the library's names below load torch and torchrl on first use, so that
``import dmm_rl.stats`` (numpy) or the command line's help stay quick.
"""

from __future__ import annotations

import importlib

from dmm_rl import envs as _envs  # noqa: F401  (registers the gymnasium ids)

_NAMES = {
    "DMMReward": "dmm_rl.transforms",
    "FailureMemory": "dmm_rl.memory",
    "FailureRecorder": "dmm_rl.transforms",
    "cost_above": "dmm_rl.transforms",
    "flagged": "dmm_rl.transforms",
    "reward_below": "dmm_rl.transforms",
    "terminated_not_truncated": "dmm_rl.transforms",
}
__all__ = sorted(_NAMES)


def __getattr__(name: str):
    """The library's public names, imported on first use."""
    if name not in _NAMES:
        raise AttributeError(f"module 'dmm_rl' has no attribute {name!r}")
    value = getattr(importlib.import_module(_NAMES[name]), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_NAMES})
