"""The partial penalties a :class:`~dmm_rl.DMMReward` in a replay buffer keeps per stored transition.

At ``extend`` each transition gets, under ``"dmm_cache"``, the partial aggregates of its queries and their
stamps (:meth:`FailurePenalty.keep`); at sample time only the failures recorded since are added
(:meth:`FailurePenalty.finish`), the same result within the indexed tolerance. Where the memory takes its
dense path, the partials are zeros with an empty stamp and sampling computes the penalty afresh. This layout
(``n`` query blocks of ``K`` actions per transition, one stamp) is known here only.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from dmm_rl.penalty import FailurePenalty

CACHE_KEY = "dmm_cache"


def store(
    transitions: TensorDictBase,
    penalty: FailurePenalty,
    states: torch.Tensor,
    taken: torch.Tensor | None,
    kind: str,
    n: int,
) -> TensorDictBase:
    """Keeps the partials of ``n`` query blocks per transition (states ``[n B, state_dim]``) under
    :data:`CACHE_KEY`; nothing for a query that is never kept."""
    kept = penalty.keep(states, taken, kind)
    if kept is None:
        return transitions
    batch = transitions.batch_size
    partial, stamp = kept
    partial = partial.reshape(n, batch.numel(), -1).transpose(0, 1).reshape(*batch, n, -1)
    cache = {"partial": partial, "stamp": stamp[: batch.numel()].reshape(*batch, 2)}
    return transitions.set(CACHE_KEY, transitions.empty().update(cache))


def read(
    cached: TensorDictBase,
    penalty: FailurePenalty,
    states: torch.Tensor,
    taken: torch.Tensor | None,
    kind: str,
    n: int,
) -> torch.Tensor:
    """``P [n B, K]`` of the queries from the kept partials, brought up to date."""
    rows = cached.batch_size.numel()
    partial = cached.get("partial").reshape(rows, n, -1).transpose(0, 1).flatten(0, 1)
    stamp = cached.get("stamp").reshape(rows, 2).repeat(n, 1)
    return penalty.finish(states, taken, kind, partial, stamp)
