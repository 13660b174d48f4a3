"""The tiled index: the penalty truncated per query within a stated error bound (partials as in
:mod:`dmm_rl.kernels.dense`).

**The error bound**, the one this library states for every indexed penalty: the result is within
``ATOL + RTOL * P`` (``1e-6 + 1e-5 * P``) of the exact float64 value; truncation may use
``TRUNCATION_SHARE`` of it, float32 rounding the rest.

The index (:class:`TileIndex`) splits the points at medians into tiles of ``T`` points (and blocks of ``S``
tiles) and bounds each by its box: no point of tile ``t`` is closer to ``q`` than ``dmin(q, t)``.
Truncation: a term is below ``eps`` beyond ``r = sigma * sqrt(2 ln(1/eps))``, so dropping ``N_far`` terms
beyond ``r`` loses at most ``N_far * eps`` of the sum. Instead of one global ``eps``, each query first sums
its best tile exactly (``P_low <= P``), then drops the blocks with the smallest bounds
``n_b * exp(-dmin^2 / (2 sigma^2))`` while their total stays under half the budget
``tau = TRUNCATION_SHARE * (ATOL + RTOL * P_low)``, and within the kept blocks each tile whose bound is under
``tau / (2 n_candidates)``: for ``"sum"`` the neglected mass is at most ``tau`` (an ``N_far * eps`` with
``eps`` chosen per query and per box). ``"noisy_or"`` loses at most ``prod_kept(1 - k) * sum_dropped(k)``,
so its budget is ``tau / prod_low``; ``"max"`` skips the tiles whose nearest box point cannot beat the best
value found (or ``tau``), so it is the nearest neighbour's kernel. The other half of the tolerance covers
float32 rounding.

Discrete actions factorise: with ``G`` distinct stored action vectors ``v_j``, ``|a - v_j|^2`` is a constant
per query and group, so ``P(s, a) = agg_j w_j(a) * S_j(s)`` with ``w_j(a) = exp(-|a - v_j|^2 / (2 sigma^2))``
(for one-hot actions ``|a - a_i|^2`` is 0 or 2, ``w = exp(-1 / sigma^2)`` for the other actions): the index
holds the scaled states only, one set of tiles per action, and a query's weight enters each tile's bound,
so the other actions' tiles are mostly skipped. The same tile values serve every action of a state.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from dmm_rl.kernels.dense import combine, exp_floor, finish

ATOL, RTOL = 1e-6, 1e-5  # the indexed result is within ATOL + RTOL * P of the exact float64 one
TRUNCATION_SHARE = 0.5  # the share of that tolerance that truncation may use
FAR = 1e18  # coordinate given to padding and overwritten points: their kernel is 0
MAX_ABS = 1e12  # queries or points beyond this (scaled units) take the dense path: no overflow, no FAR
MAX_GROUPS = 64  # more distinct stored actions than this: index the joined (state, action) vectors
_EVAL_BYTES = 8 * 2**20  # float64 exponents per evaluation chunk
_F32_WIDTH = 8.0  # tiles up to this many sigma wide (half-diagonal) are evaluated in float32
_MM32_WIDTH = 2.0  # ... and up to this many as float32 products


def tile_size(n: int, aggregate: str) -> tuple[int, int]:
    """``(T, S)``: points per tile and tiles per block. Blocks of about ``2 sqrt(n)`` points (``4 sqrt(n)``
    for noisy_or, whose first exact tile then sets a wider budget) balance the ``[B, n / (S T)]`` block
    table against the points evaluated; ``S = 8`` (measured with bench_penalty.py, states ~ N(0, 1))."""
    scale = 4.0 if aggregate == "noisy_or" else 2.0
    big = 2 ** round(math.log2(max(1.0, scale * math.sqrt(n))))
    big = int(min(4096, max(128, big)))
    return big // 8, 8


def discrete_groups(actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
    """``(vectors [G, A], group [n])`` when the actions take at most ``MAX_GROUPS`` distinct values (one-hot
    first, then any: a random projection, verified), else None."""
    n = actions.shape[0]
    if ((actions == 0) | (actions == 1)).all() and (actions.sum(1) == 1).all():
        group = actions.argmax(1)
    else:
        g = torch.Generator().manual_seed(0)  # the same projection every call: the same groups
        code = actions.double() @ torch.randn(actions.shape[1], dtype=torch.float64, generator=g)
        codes, group = torch.unique(code, return_inverse=True)
        if len(codes) > MAX_GROUPS:
            return None
    present, group = torch.unique(group, return_inverse=True)
    first = torch.zeros(len(present), dtype=torch.long).scatter_reduce_(
        0, group, torch.arange(n), reduce="amin", include_self=False
    )
    vectors = actions[first]
    if len(present) > MAX_GROUPS or not torch.equal(vectors[group], actions):
        return None
    return vectors, group


def _median_tiles(x: np.ndarray, t: int, rows: np.ndarray) -> np.ndarray:
    """``rows`` (indices into ``x``) reordered so that consecutive blocks of ``t`` are tiles: median splits
    along the widest axis; each left part holds a multiple of ``t`` points, so only the last tile is short."""
    perm = rows.copy()
    stack = [(0, len(perm))]
    while stack:
        lo, hi = stack.pop()
        n = hi - lo
        if n <= t:
            continue
        sample = x[perm[lo : hi : max(1, n // 2048)]]  # the widest axis of a sample is wide enough
        axis = int(np.argmax(sample.max(0) - sample.min(0)))
        left = t * math.ceil(n / (2 * t))  # < n whenever n > t
        part = np.argpartition(x[perm[lo:hi], axis], left - 1)
        perm[lo:hi] = perm[lo:hi][part]
        stack += [(lo, lo + left), (lo + left, hi)]
    return perm


class TileIndex:
    """Tiles of points per group, each with its bounding box, for the truncated penalty (see module doc).

    Two levels: ``S`` consecutive tiles of ``T`` points form a block (median splits at both levels), a
    ``[B, n_blocks]`` table of block bounds picks the candidate blocks, and only their ``S`` tiles get bounds
    of their own; so the bound table stays small while the evaluated tiles are small too.

    Args:
        coords: ``[n, d]`` float64 points (scaled states, or joined ``[state, action]`` vectors).
        slots: ``[n]`` the memory slot of each point (to drop it when its slot is overwritten).
        groups: ``[n]`` the group (distinct action) of each point, ``0 .. n_groups - 1``.
        n_groups: number of groups.
        tile: points per tile ``T``.
        per_block: tiles per block ``S``.
        capacity: the memory's capacity (size of the slot -> position map).
    """

    def __init__(
        self,
        coords: np.ndarray,
        slots: np.ndarray,
        groups: np.ndarray,
        n_groups: int,
        tile: int,
        per_block: int,
        capacity: int,
    ) -> None:
        d, big = coords.shape[1], tile * per_block
        self.max_abs = float(np.abs(coords).max(initial=0.0))
        self.dim, self.tile, self.per_block, self.n_groups = d, tile, per_block, n_groups
        rows_list, block_group = [], []
        for g in range(n_groups):
            members = np.flatnonzero(groups == g)
            if len(members) == 0:
                continue
            perm = _median_tiles(coords, big, members)
            for lo in range(0, len(perm), big):
                block = _median_tiles(coords, tile, perm[lo : lo + big])
                padded = np.full(big, -1, dtype=np.int64)
                padded[: len(block)] = block
                rows_list.append(padded.reshape(per_block, tile))
                block_group.append(g)
        rows = np.concatenate(rows_list)  # [n_tiles, T] row of coords, -1 for padding
        valid = rows >= 0
        alive = valid.any(1)
        # padding repeats a point of its tile (or any point) for the boxes, and sits at FAR for the kernel
        fill = np.where(alive, rows.max(1), int(rows.max()))
        n_tiles = rows.shape[0]
        x = np.full((n_tiles, d, tile), FAR, dtype=np.float32)  # centred on the tile, FAR for padding
        lo, hi = np.zeros((n_tiles, d)), np.zeros((n_tiles, d))
        step = max(1, 2**16 // tile)  # tiles per chunk: the float64 temporaries stay ~2 MB
        for a in range(0, n_tiles, step) if self.max_abs <= MAX_ABS else ():  # else queries go dense
            sl = slice(a, a + step)
            pts = coords[np.where(valid[sl], rows[sl], fill[sl, None])]  # [tiles, T, d]
            lo[sl], hi[sl] = pts.min(1), pts.max(1)
            pts -= ((lo[sl] + hi[sl]) / 2)[:, None, :]
            pts[~valid[sl]] = FAR
            x[sl] = pts.transpose(0, 2, 1)
        self.x = torch.from_numpy(x)
        center, half = (lo + hi) / 2, (hi - lo) / 2
        self.center = torch.from_numpy(center)  # float64 [n_tiles, d]
        self.radius = torch.from_numpy(np.sqrt((half * half).sum(1)))  # half-diagonal, float64
        with np.errstate(divide="ignore"):
            self.log_count = torch.from_numpy(np.log(valid.sum(1))).float()  # -inf: empty tile
        self.alive = torch.from_numpy(np.where(alive, 0.0, -np.inf)).float()
        self.center32, self.half32 = _bound_box(lo, hi)
        n_blocks = len(block_group)
        blo = np.where(alive[:, None], lo, np.inf).reshape(n_blocks, per_block, d).min(1)
        bhi = np.where(alive[:, None], hi, -np.inf).reshape(n_blocks, per_block, d).max(1)
        self.block_center32, self.block_half32 = _bound_box(blo, bhi)
        self.block_log_count = torch.from_numpy(np.log(valid.reshape(n_blocks, -1).sum(1))).float()
        self.block_group = torch.from_numpy(np.asarray(block_group))
        self.group = self.block_group.repeat_interleave(per_block)
        flat_slot = np.where(valid, slots[np.maximum(rows, 0)], -1).reshape(-1)
        pos = np.full(capacity, -1, dtype=np.int32)
        pos[flat_slot[flat_slot >= 0]] = np.flatnonzero(flat_slot >= 0)
        self.pos_of_slot = torch.from_numpy(pos)
        self.n_tiles, self.n_blocks = n_tiles, n_blocks

    @property
    def nbytes(self) -> int:
        """Bytes held by the index's tensors (its extra memory, besides per-call temporaries)."""
        tensors = [self.x, self.center, self.radius, self.log_count, self.alive, self.center32, self.half32]
        tensors += [self.block_center32, self.block_half32, self.block_log_count, self.block_group]
        tensors += [self.group, self.pos_of_slot]
        return sum(t.numel() * t.element_size() for t in tensors)

    def remove_slots(self, slots: torch.Tensor) -> None:
        """Drops the points held at ``slots`` (overwritten in the ring): they move to ``FAR``. Bounds and
        counts stay as built, which keeps them valid upper bounds."""
        pos = self.pos_of_slot[slots].long()
        pos = pos[pos >= 0]
        if pos.numel():
            tiles, cols = pos // self.tile, pos % self.tile
            self.x[tiles, :, cols] = FAR
            self.pos_of_slot[slots] = -1

    # -- query ------------------------------------------------------------------------------------------
    def query(
        self,
        q: torch.Tensor,
        log_w: torch.Tensor,
        base: torch.Tensor,
        aggregate: str,
        inv_two_var: float,
        dtype: torch.dtype,
    ) -> torch.Tensor:
        """Partial aggregates ``[B, A]`` of the indexed points, combined with ``base`` (the partials of the
        points outside the index, e.g. the new tail), within the truncation budget.

        Args:
            q: ``[B, d]`` float64 query coordinates.
            log_w: ``[B, A, n_groups]`` float64 log-weight of each group for each of the ``A`` actions asked
                (0 for one group of joined vectors); ``A`` must be 1 for ``"noisy_or"``.
            base: ``[B, A]`` float64 partials to combine with (they also tighten the budget).
            dtype: the dtype of ``exp`` (the memory's).
        """
        if aggregate == "noisy_or" and log_w.shape[1] != 1:
            raise ValueError("TileIndex.query: noisy_or takes one action per query.")
        n_q, n_act, per = q.shape[0], log_w.shape[1], self.per_block
        q32, lw32 = q.float(), log_w.float()
        counted = aggregate != "max"  # sum and noisy_or bound a tile by n_t * k(dmin); max by k(dmin)
        block_d2 = _dmin2(q32[:, None, :], self.block_center32[None], self.block_half32[None])  # [B, blocks]
        block_key = lw32[:, :, self.block_group] - inv_two_var * block_d2[:, None, :]
        if counted:
            block_key += self.block_log_count
        # round 1: the best tile of the best block of each (query, action), exact
        b1, a1 = torch.arange(n_q).repeat_interleave(n_act), torch.arange(n_act).repeat(n_q)
        blk1 = block_key.argmax(-1).reshape(-1)
        keys1 = self._tile_keys(q32, lw32, b1, blk1, counted, inv_two_var)[torch.arange(len(b1)), :, a1]
        t1 = blk1 * per + keys1.argmax(-1)
        first = torch.zeros(n_q, self.n_tiles, dtype=torch.bool)
        first[b1, t1] = True
        code = torch.unique(b1 * self.n_tiles + t1)  # the pairs once each (actions may share a tile)
        b1, t1 = code // self.n_tiles, code % self.n_tiles
        low = combine(base, self._aggregate(q, log_w, b1, t1, aggregate, inv_two_var, dtype), aggregate)
        # round 2: the blocks, then the tiles, that the budget cannot drop (half of it at each level)
        tau = TRUNCATION_SHARE * (ATOL + RTOL * finish(low, aggregate))
        if aggregate == "max":
            floor_key = torch.log(torch.maximum(low, tau)).float()  # [B, A]
            keep_blocks = (block_key > floor_key[..., None]).any(1)
        else:
            budget = 0.5 * (tau if aggregate == "sum" else tau / torch.exp(low))  # [B, A]
            keep_blocks = _keep_beyond(block_key.reshape(n_q * n_act, -1), budget.reshape(-1))
            keep_blocks = keep_blocks.reshape(block_key.shape).any(1)
        bb, blk = keep_blocks.nonzero(as_tuple=True)
        keys = self._tile_keys(q32, lw32, bb, blk, counted, inv_two_var)  # [M, S, A]
        tiles = blk[:, None] * per + torch.arange(per)  # [M, S]
        keys.masked_fill_(first[bb[:, None], tiles][..., None], -math.inf)
        if aggregate == "max":
            keep = (keys > floor_key[bb][:, None, :]).any(-1)
        else:
            # each of the n candidate tiles of a query may drop up to budget / n (no sort needed here)
            n_cand = torch.bincount(bb, minlength=n_q).clamp_min(1) * per
            share = torch.log(budget / n_cand[:, None]).float()  # [B, A]
            keep = (keys > share[bb][:, None, :]).any(-1)
        keep &= ~first[bb[:, None], tiles]
        b2, t2 = bb[:, None].expand_as(tiles)[keep], tiles[keep]
        return combine(low, self._aggregate(q, log_w, b2, t2, aggregate, inv_two_var, dtype), aggregate)

    def _tile_keys(
        self,
        q32: torch.Tensor,
        lw32: torch.Tensor,
        b: torch.Tensor,
        blk: torch.Tensor,
        counted: bool,
        g: float,
    ) -> torch.Tensor:
        """``[M, S, A]`` log bounds of the ``S`` tiles of block ``blk[m]`` for query ``b[m]``."""
        tiles = blk[:, None] * self.per_block + torch.arange(self.per_block)  # [M, S]
        log_k = -g * _dmin2(q32[b][:, None, :], self.center32[tiles], self.half32[tiles])  # [M, S]
        log_k += self.log_count[tiles] if counted else self.alive[tiles]
        return log_k[..., None] + lw32[b, :, self.block_group[blk]][:, None, :]

    def _aggregate(
        self,
        q: torch.Tensor,
        log_w: torch.Tensor,
        b: torch.Tensor,
        t: torch.Tensor,
        aggregate: str,
        inv_two_var: float,
        dtype: torch.dtype,
    ) -> torch.Tensor:
        """Partials ``[B, A]`` of the (query ``b[m]``, tile ``t[m]``) pairs."""
        n_actions = log_w.shape[1]
        out = torch.zeros(q.shape[0], n_actions, dtype=torch.float64)
        if b.numel() == 0:
            return out
        pair_w = log_w[b, :, self.group[t]]  # [M, A]
        if aggregate == "noisy_or":  # the weight goes inside log1p(-w k)
            v = self._evaluate(q, b, t, pair_w[:, 0], aggregate, inv_two_var, dtype)[:, None]
            return out.index_add_(0, b, v)
        v = self._evaluate(q, b, t, None, aggregate, inv_two_var, dtype)[:, None] * torch.exp(pair_w)
        if aggregate == "sum":
            return out.index_add_(0, b, v)
        return out.scatter_reduce_(0, b[:, None].expand_as(v), v, reduce="amax")

    def _evaluate(
        self,
        q: torch.Tensor,
        b: torch.Tensor,
        t: torch.Tensor,
        log_w: torch.Tensor | None,
        aggregate: str,
        inv_two_var: float,
        dtype: torch.dtype,
    ) -> torch.Tensor:
        """Exact per-pair aggregate over the tile's points, ``[M]`` float64.

        Pairs are grouped by tile into rows of ``Qb`` queries (one ``[Qb, T]`` block each). Coordinates are
        centred on the tile, which keeps float32 differences accurate while the tile is not much wider than
        sigma (half-diagonal <= ``_F32_WIDTH`` sigma: exponent error below ~3e-6); wider tiles, and float64
        memories, are evaluated in float64 (``[Qb, d + 2] x [d + 2, T]`` products of centred coordinates).
        """
        m = b.numel()
        counts = torch.bincount(t, minlength=self.n_tiles)
        qb = _row_width(counts, self.dim)
        order = torch.argsort(t, stable=True)
        ts = t[order]
        first = counts.cumsum(0) - counts
        rank = torch.arange(m) - first[ts]
        rows_per = (counts + qb - 1) // qb
        row = (rows_per.cumsum(0) - rows_per)[ts] + rank // qb
        n_rows = int(rows_per.sum())
        table = torch.full((n_rows, qb), m, dtype=torch.long)  # pair ids; m is a dummy pair
        table[row, rank % qb] = order
        row_tile = torch.repeat_interleave(torch.arange(self.n_tiles), rows_per)
        b_ext = torch.cat([b, b.new_zeros(1)])
        w_ext = None if log_w is None else torch.cat([log_w, log_w.new_zeros(1)])
        vals = torch.empty(m + 1, dtype=torch.float64)
        # the form per tile: float32 product (narrow tiles, several queries a row), float32 differences
        # (tiles up to _F32_WIDTH sigma), float64 product (wider tiles, float64 memories)
        form = torch.full((n_rows,), 2)
        if dtype == torch.float32:
            width = self.radius[row_tile] / math.sqrt(0.5 / inv_two_var)
            form[width <= _F32_WIDTH] = 1
            if qb >= 4:
                form[width <= _MM32_WIDTH] = 0
        step = max(1, _EVAL_BYTES // (8 * qb * self.tile))
        for kind in range(3):
            for chunk in (form == kind).nonzero()[:, 0].split(step):
                tiles, pid = row_tile[chunk], table[chunk]  # [R], [R, Qb]
                qc = q[b_ext[pid]] - self.center[tiles][:, None, :]  # [R, Qb, d] float64
                lw = None if w_ext is None else w_ext[pid][..., None]
                if kind == 0:
                    a = _exponent_mm32(self.x[tiles], qc, -inv_two_var)
                elif kind == 1:
                    a = _exponent_f32(self.x[tiles], qc.float(), -inv_two_var)
                else:
                    a = _exponent_f64(self.x[tiles].double(), qc, -inv_two_var)
                if lw is not None:
                    a += lw.to(a.dtype)
                k = a.clamp_(exp_floor(dtype), 0.0).to(dtype).exp_()  # [R, Qb, T]; <= 1 despite rounding
                if aggregate == "sum":
                    v = k.sum(-1)
                elif aggregate == "max":
                    v = k.amax(-1)
                else:
                    v = torch.log1p(k.neg_()).sum(-1)
                vals[pid.reshape(-1)] = v.reshape(-1).double()
        return vals[:m]


def _exponent_f32(x: torch.Tensor, qc: torch.Tensor, g: float) -> torch.Tensor:
    """``g * |q' - x'|^2`` from differences: ``x`` ``[R, d, T]``, ``qc`` ``[R, Qb, d]`` -> ``[R, Qb, T]``."""
    acc = None
    for j in range(x.shape[1]):
        diff = x[:, None, j, :] - qc[:, :, j, None]
        acc = diff.square_() if acc is None else acc.addcmul_(diff, diff)
    return acc.mul_(g)


def _exponent_mm32(x: torch.Tensor, qc: torch.Tensor, g: float) -> torch.Tensor:
    """``g * |q' - x'|^2`` as a float32 product ``[g, -2g q'] . [|x'|^2, x']`` plus ``g |q'|^2`` (float64,
    then rounded once): only the small terms go through float32 sums, so the exponent's error stays below
    ~3e-6 for tiles up to ``_MM32_WIDTH`` sigma (half-diagonal) and points within ~6 sigma."""
    x_aug = torch.cat([(x * x).sum(1, keepdim=True), x], 1)  # [R, d + 1, T]
    q_aug = torch.cat([qc.new_full((*qc.shape[:2], 1), g), qc * (-2.0 * g)], -1).float()  # [R, Qb, d + 1]
    const = (g * (qc * qc).sum(-1, keepdim=True)).float()  # [R, Qb, 1]
    return torch.baddbmm(const, q_aug, x_aug)


def _exponent_f64(x: torch.Tensor, qc: torch.Tensor, g: float) -> torch.Tensor:
    """``g * |q' - x'|^2`` as one float64 product ``[g, g|q'|^2, -2g q'] . [|x'|^2, 1, x']``."""
    ones = x.new_ones(x.shape[0], 1, x.shape[2])
    x_aug = torch.cat([(x * x).sum(1, keepdim=True), ones, x], 1)  # [R, d + 2, T]
    const = g * (qc * qc).sum(-1, keepdim=True)
    q_aug = torch.cat([qc.new_full(const.shape, g), const, qc * (-2.0 * g)], -1)  # [R, Qb, d + 2]
    return torch.bmm(q_aug, x_aug)


def _dmin2(q: torch.Tensor, center: torch.Tensor, half: torch.Tensor) -> torch.Tensor:
    """Squared distance from points ``q`` to the nearest point of boxes ``center +- half`` (broadcast over
    the leading dims, reduced over the last)."""
    gap = (q - center).abs_().sub_(half).clamp_min_(0.0)
    return gap.mul_(gap).sum(-1)


def _bound_box(lo: np.ndarray, hi: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """float32 centre and half-width of boxes, the half-width padded so that float32 rounding never makes a
    box smaller (a bound that is too tight could drop a tile that matters)."""
    center, half = (lo + hi) / 2, (hi - lo) / 2
    half = half * (1 + 1e-6) + 1e-6 * np.abs(center) + 1e-30
    return torch.from_numpy(center).float(), torch.from_numpy(half).float()


def _keep_beyond(log_u: torch.Tensor, budget: torch.Tensor) -> torch.Tensor:
    """Rows of log bounds ``[R, K]``: False for the smallest bounds whose sum stays <= ``budget[r]`` (they
    can be dropped together), True for the rest."""
    ordered, order = torch.sort(log_u, dim=-1)
    dropped = (torch.exp(ordered.double()).cumsum(-1) <= budget[:, None]).sum(-1, keepdim=True)
    keep_ordered = torch.arange(log_u.shape[-1]) >= dropped
    return torch.zeros_like(keep_ordered).scatter_(-1, order, keep_ordered)


def _row_width(counts: torch.Tensor, dim: int) -> int:
    """Queries per row: rows cost ``T * (Qb + gather)``; pick the width that makes the total least."""
    counts = counts[counts > 0]
    best, best_cost = 1, math.inf
    for qb in (1, 2, 4, 8, 16, 32, 64):
        rows = int(((counts + qb - 1) // qb).sum())
        cost = rows * (qb + 0.75 * (dim + 2))
        if cost < best_cost:
            best, best_cost = qb, cost
    return best
