"""Failure predicates: a transition tensordict (time-t keys plus ``"next"``) -> a bool mask of its batch
shape.

A predicate is what a failure *is* for a task; the recorder writes what it marks, and a run counts it.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

Predicate = Callable[[TensorDictBase], torch.Tensor]


def terminated_not_truncated(transition: TensorDictBase) -> torch.Tensor:
    """A failure is an episode that ended by termination, not by a time limit (the default predicate)."""
    nxt = transition.get("next")
    terminated = nxt.get("terminated")
    truncated = nxt.get("truncated", None)
    return terminated & ~truncated if truncated is not None else terminated


def reward_below(threshold: float, reward_key: NestedKey = ("next", "reward")) -> Predicate:
    """A predicate that marks the transitions whose reward is below ``threshold`` as failures."""

    def predicate(transition: TensorDictBase) -> torch.Tensor:
        return transition.get(reward_key) < threshold

    predicate.__name__ = f"reward_below({threshold:g})"
    return predicate


def flagged(key: NestedKey = ("next", "failure")) -> Predicate:
    """A predicate that reads the failure mark a :class:`~dmm_rl.FailureRecorder` wrote (in another process,
    on another machine): for the learner's buffer to add the failures that travelled in the data."""

    def predicate(transition: TensorDictBase) -> torch.Tensor:
        return transition.get(key)

    predicate.__name__ = f"flagged({key!r})"
    return predicate


def failure_mask(predicate: Predicate, transition: TensorDictBase) -> torch.Tensor:
    """``predicate(transition)`` as a bool mask of the transition's batch shape, or a clear error."""
    failed = predicate(transition)
    failed = failed.reshape(transition.batch_size) if failed.numel() == transition.numel() else failed
    if failed.shape != transition.batch_size or failed.dtype != torch.bool:
        raise ValueError(
            f"FailureRecorder: predicate {getattr(predicate, '__name__', predicate)} must return a bool mask "
            f"of the batch shape {tuple(transition.batch_size)}, got {failed.dtype} of shape "
            f"{tuple(failed.shape)}."
        )
    return failed
