"""Stamps of cached partial penalties: which points a partial covers, checked without trusting the cache.

A stamp is ``(total_added, F[total_added])``, where ``F[t]`` is a 62-bit fingerprint of the points
``[0, t)``: two sums modulo ``2**31 - 1`` of a fixed random projection of each point's bits. It is a function
of the points' values alone, so it survives ``state_dict`` and file round trips of the same points, and a
cleared or replaced memory does not match it. Once the ring has wrapped no prefix of the history is held,
and there are no fingerprints.
"""

from __future__ import annotations

import math

import torch

PRIME = 2**31 - 1
# A cached row is brought up to date when at most min(MAX_NEW_POINTS, 4 sqrt(N)) points (at least 64) were
# added since its stamp: about where the dense sum over the new points costs what an indexed query of the N
# points does (measured on one thread: ~1000 at N = 1e5, ~300 at 1e4); else it is computed afresh.
MAX_NEW_POINTS = 1024


def projection(width: int) -> torch.Tensor:
    """The fingerprint's fixed multipliers, ``[width, 2]`` in ``[1, 2**31 - 1)``, alike in every process."""
    return torch.randint(1, PRIME, (width, 2), generator=torch.Generator().manual_seed(20261213))


class PrefixFingerprints:
    """``F[t]`` for every ``t <= total``, extended as points are added (derived, never saved)."""

    def __init__(self) -> None:
        self._prints: torch.Tensor | None = None

    def reset(self) -> None:
        self._prints = None

    def upto(
        self, states: torch.Tensor, actions: torch.Tensor, weights: torch.Tensor, total: int, capacity: int
    ) -> torch.Tensor | None:
        """``F[0 .. total]`` of the ring's points (slot = id while unwrapped), or None once it has wrapped."""
        if total > capacity:
            return None
        prints = self._prints if self._prints is not None else torch.zeros(1, dtype=torch.long)
        if len(prints) <= total:
            start = len(prints) - 1
            rows = [states[start:total], actions[start:total], weights[start:total, None]]
            bits = torch.cat(rows, 1).cpu().contiguous().view(torch.int32).long() & 0xFFFFFFFF
            per_point = (bits[:, :, None] % PRIME * projection(bits.shape[1]) % PRIME).sum(1) % PRIME
            last = torch.stack([prints[-1] >> 31, prints[-1] & PRIME])
            sums = (last + per_point.cumsum(0)) % PRIME
            prints = torch.cat([prints, sums[:, 0] << 31 | sums[:, 1]])
            self._prints = prints
        return prints


def fresh_rows(stamp: torch.Tensor, prints: torch.Tensor, total: int, size: int) -> torch.Tensor:
    """The rows whose stamp names a prefix of the points held now, at most the update bound behind."""
    since, mark = stamp.unbind(1)
    most_new = min(MAX_NEW_POINTS, max(64, int(4 * math.sqrt(size))))
    fresh = (since >= max(0, total - most_new)) & (since <= total)
    fresh[fresh.clone()] = prints.to(stamp.device)[since[fresh]] == mark[fresh]
    return fresh
