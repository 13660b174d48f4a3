"""The partial penalties a :class:`~dmm_rl.DMMReward` in a replay buffer keeps per stored transition.

At ``extend`` each transition gets, under ``"dmm_cache"``, the memory's partial aggregates of its queries
and their stamps (:meth:`FailureMemory.penalty_partial`); at sample time only the failures recorded since
are added (:meth:`FailureMemory.penalty_from`), the same result within the indexed tolerance. Where the
memory takes its dense path, nothing is kept and sampling computes the penalty afresh. This layout (``n``
query blocks of ``K`` actions per transition, one stamp) is known here only.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from dmm_rl.memory import FailureMemory

CACHE_KEY = "dmm_cache"


class ReplayPenaltyCache:
    """Writes and reads the ``CACHE_KEY`` entry of stored transitions for one memory."""

    def __init__(self, memory: FailureMemory) -> None:
        self.memory = memory

    def store(
        self, transitions: TensorDictBase, states: torch.Tensor, actions: torch.Tensor | None, n: int
    ) -> TensorDictBase:
        """Keeps the partials of ``n`` query blocks per transition (states ``[n B, state_dim]``)."""
        batch = transitions.batch_size
        partial, stamp = self.memory.penalty_partial(states, actions)
        partial = partial.reshape(n, batch.numel(), -1).transpose(0, 1).reshape(*batch, n, -1)
        cache = {"partial": partial, "stamp": stamp[: batch.numel()].reshape(*batch, 2)}
        return transitions.set(CACHE_KEY, transitions.empty().update(cache))

    def penalty(
        self, cached: TensorDictBase, states: torch.Tensor, actions: torch.Tensor | None, n: int
    ) -> torch.Tensor:
        """``P [n B, K]`` of the queries from the kept partials, brought up to date."""
        rows = cached.batch_size.numel()
        partial = cached.get("partial").reshape(rows, n, -1).transpose(0, 1).flatten(0, 1)
        stamp = cached.get("stamp").reshape(rows, 2).repeat(n, 1)
        return self.memory.penalty_from(states, actions, partial, stamp)
