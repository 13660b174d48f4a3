"""The (s, a) pairs a batch failed at and a memory holds, as sorted lists: multisets that two tests of the
worker placements compare (the recorded failures are all the learner's memory holds, none lost)."""

from __future__ import annotations

import torch

from dmm_rl import FailureMemory, terminated_not_truncated


def rows(states: torch.Tensor, actions: torch.Tensor) -> list[tuple]:
    """The (s, a) pairs as a sorted list (in float64: float32 states and integer actions exactly)."""
    return sorted(map(tuple, torch.cat([states.double(), actions.double()], -1).tolist()))


def failing(data) -> list[tuple]:
    """The pairs of ``data``'s steps that terminated and were not truncated."""
    data = data.reshape(-1)
    failed = terminated_not_truncated(data).reshape(-1)
    return rows(data["observation"][failed], data["action"][failed])


def held(memory: FailureMemory) -> list[tuple]:
    """The pairs ``memory`` holds."""
    return rows(memory.states[: len(memory)], memory.actions[: len(memory)])
