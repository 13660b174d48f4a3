"""The exact dense kernel: every point's Gaussian (or donut) term, chunked, and the partial aggregates.

A *partial aggregate* combines across disjoint pieces of the memory (an index, a tail of new points, the
points added since a cached value): ``"sum"`` keeps the sum of the kernel values, ``"max"`` their max,
``"noisy_or"`` the log of ``prod(1 - k_i)``; :func:`finish` turns it into ``P``. Every exponent is clamped at
the smallest normal float before ``exp`` (denormal exps ran ~40x slower here), and :func:`floor` maps what
the clamp leaves (at most ``n * 3e-38`` in float32) back to an exact 0.
"""

from __future__ import annotations

import math

import torch

AGGREGATES = ("sum", "max", "noisy_or")
KERNELS = ("gaussian", "donut")


def exp_floor(dtype: torch.dtype) -> float:
    """The clamp for exponents: ``exp`` of it is a normal float of ``dtype`` (no denormal arithmetic)."""
    return math.log(torch.finfo(dtype).tiny) + 1.0


def finish(partial: torch.Tensor, aggregate: str) -> torch.Tensor:
    """``P`` from a partial aggregate."""
    return -torch.expm1(partial) if aggregate == "noisy_or" else partial


def combine(a: torch.Tensor, b: torch.Tensor, aggregate: str) -> torch.Tensor:
    """Two partial aggregates of disjoint point sets -> the partial of their union."""
    return torch.maximum(a, b) if aggregate == "max" else a + b


def floor(p: torch.Tensor, n_terms: int, dtype: torch.dtype) -> torch.Tensor:
    """Sets to 0 what is no more than the clamped terms could add up to (``2 n`` times the clamp value)."""
    return p.masked_fill_(p <= 2.0 * n_terms * math.exp(exp_floor(dtype)), 0.0)


def donut_peak(ratio: float) -> float:
    """The ring maximum of ``exp(-x / ratio^2) - exp(-x)`` (``x = d^2 / (2 sigma^2)``), at
    ``x = ratio^2 ln(ratio^2) / (ratio^2 - 1)``: dividing by it puts the donut's ring at 1."""
    r2 = ratio**2
    x = r2 * math.log(r2) / (r2 - 1)
    return math.exp(-x / r2) - math.exp(-x)


def dense_partial(
    queries: torch.Tensor,
    points: torch.Tensor,
    inv_two_var: float,
    aggregate: str,
    chunk_bytes: int,
    donut_ratio: float | None = None,
    point_ids: torch.Tensor | None = None,
    first_id: torch.Tensor | None = None,
) -> torch.Tensor:
    """Exact partial aggregate of all ``points`` per query, ``[B, D] x [N, D] -> [B]``, in their dtype.

    ``torch.cdist`` without the matmul trick (exact differences), chunked so that the two
    ``[rows, cols]`` temporaries stay under ``chunk_bytes``. With ``donut_ratio`` the kernel is the donut
    ``(exp(-d^2 / (2 (ratio sigma)^2)) - exp(-d^2 / (2 sigma^2))) / donut_peak(ratio)``: 0 at the point, 1 on
    its ring, in [0, 1]. With ``point_ids [N]`` and ``first_id [B]``, a query counts only the points whose
    id is at least its own ``first_id`` (the points added since a cached partial).
    """
    peak = donut_peak(donut_ratio) if donut_ratio is not None else 1.0
    lo = exp_floor(queries.dtype)
    rows = min(queries.shape[0], 4096)
    cols = max(1, chunk_bytes // (2 * queries.element_size() * rows))
    masked = point_ids is not None and first_id is not None
    out = []
    for i, q in enumerate(queries.split(rows)):
        acc = q.new_zeros(q.shape[0])
        for j, p in enumerate(points.split(cols)):
            d2 = torch.cdist(q, p, compute_mode="donot_use_mm_for_euclid_dist").square_()
            if donut_ratio is None:
                k = d2.mul_(-inv_two_var).clamp_min_(lo).exp_()
            else:
                inner = (d2 * -inv_two_var).clamp_min_(lo).exp_()
                k = d2.mul_(-inv_two_var / donut_ratio**2).clamp_min_(lo).exp_().sub_(inner).div_(peak)
                k = k.clamp_(0.0, 1.0)
            if masked:
                ids = point_ids[j * cols : (j + 1) * cols]
                k.masked_fill_(ids[None, :] < first_id[i * rows : (i + 1) * rows, None], 0.0)
            if aggregate == "sum":
                acc += k.sum(1)
            elif aggregate == "max":
                acc = torch.maximum(acc, k.amax(1))
            else:
                acc += torch.log1p(k.neg_()).sum(1)
        out.append(acc)
    return torch.cat(out)
