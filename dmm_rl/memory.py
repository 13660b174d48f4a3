"""FailureMemory: the persistent failure tensor that the DMM penalty reads.

A fixed-capacity ring of failure points (s_i, a_i) held as registered buffers, so it travels inside the
``state_dict`` of any TorchRL transform, env or replay buffer that holds it, and can be shared by reference
between a :class:`~dmm_rl.FailureRecorder` (which writes it) and a :class:`~dmm_rl.DMMReward` (which
reads it).

The penalty has two paths with one result (within ``1e-6 + 1e-5 * P`` of the exact float64 value): the dense
exact form, and a tiled index with a per-query truncation bound (:mod:`dmm_rl.penalty`) that the memory
builds lazily, keeps outside the ``state_dict``, and picks by itself where it pays. On the indexed path a
penalty can also be kept as a partial aggregate and later brought up to date with only the points added
since (:meth:`FailureMemory.penalty_partial` / :meth:`FailureMemory.penalty_from`: what a ``DMMReward`` in a
replay buffer does for its stored transitions).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch import nn

from dmm_rl import atomic
from dmm_rl import penalty as kernels

FORMAT_VERSION = 1
AGGREGATES = kernels.AGGREGATES
PENALTY_MODES = ("auto", "dense", "indexed")
# Bytes a penalty() call may use for its [queries x memory-chunk] temporaries.
_CHUNK_BYTES = 64 * 2**20
# "auto" indexes a memory of at least this many points, by aggregate and by the dimension d of the indexed
# vectors (the state alone when the actions are discrete; the first key >= d applies): the crossovers
# measured on one CPU thread, states ~ N(0, 1), sigma 0.3, B = 256 (recipes/bench_penalty.py; indexed /
# dense = 1 at about 3e3 points for "max", 2e3-8e3 for "noisy_or", 1.2e4-2.5e4 for "sum", which needs ~6
# sigma of support to stay within 1e-5 of P).
_INDEX_MIN_SIZE = {
    "max": {2: 3_000, 4: 3_000, 6: 4_000, 8: 5_000, 10: 8_000},
    "noisy_or": {2: 2_500, 4: 5_000, 6: 6_000, 8: 8_000, 10: 15_000},
    "sum": {2: 25_000, 4: 15_000, 6: 18_000, 8: 20_000, 10: 40_000},
}
_INDEX_MAX_DIM = 10
# penalty_from computes a cached row afresh when more points were added since its stamp than
# min(MAX_NEW_POINTS, 4 sqrt(N)), at least 64: about where the dense sum over the new points costs what an
# indexed query of the N points does (measured on one thread: ~1000 at N = 1e5, ~300 at 1e4).
MAX_NEW_POINTS = 1024


class FailureMemory(nn.Module):
    """A ring buffer of failure points and the Gaussian penalty around them (eq. 1 of the paper).

    ``P(s, a) = sum_i exp(-(|s - s_i|^2 + |a - a_i|^2) / (2 sigma^2))``, where states are first divided by
    ``state_scale`` (so ``sigma`` is in normalised units) when one is given.

    Actions are stored as encodings: the one-hot vector of a discrete action (what TorchRL's ``OneHot`` spec
    gives), or the raw vector of a continuous one. When ``capacity`` points are held, each new point
    overwrites the oldest one (a ring), so the memory never grows past ``capacity``.

    ``kernel="donut"`` replaces the Gaussian by Grollman & Billard's donut (ICRA 2011, "Donut as I do:
    learning from failed demonstrations"): a difference of two Gaussians centred on the failure, the wider
    ``r = donut_ratio`` times sigma, ``(exp(-d^2 / (2 (r sigma)^2)) - exp(-d^2 / (2 sigma^2))) / peak``. It
    is 0 at the failure itself and 1 on a ring of radius ``sigma * sqrt(2 r^2 ln(r^2) / (r^2 - 1))`` around it
    (their exploration distribution: try near a failure, not at it). We could not read their paper's exact
    parameterisation; this is the zero-hole form of their difference of Gaussians, scaled to a peak of 1 so
    that every aggregate stays in [0, 1]. It is computed on the dense path only, and takes no weights.

    A point may carry a weight ``w_i`` in (0, 1] (default 1), which scales its kernel: ``w_i * k_i``, e.g.
    the discounted steps before a failure (:class:`~dmm_rl.FailureRecorder`'s ``steps_before``). The weight
    is exact on both paths: it enters the distance as one more coordinate, ``sqrt(-2 sigma^2 ln w_i)`` for
    the point and 0 for every query, so ``exp(-(d^2 + c_i^2) / (2 sigma^2)) = w_i * k_i``.

    Args:
        state_dim: size of a state vector.
        action_dim: size of an action encoding.
        sigma: the Gaussian's standard deviation (> 0), in scaled-state units.
        capacity: the most failure points held (> 0).
        state_scale: ``None`` for the paper's raw Euclidean distance, or a positive per-dimension scale
            (a float or ``state_dim`` values) that divides the state before the distance.
        aggregate: how the kernel values of all failures combine into ``P``: ``"sum"`` is the paper's
            unnormalised sum (it grows with the number of failures); ``"max"`` (the nearest failure's kernel)
            and ``"noisy_or"`` (``1 - prod_i (1 - k_i)``) are bounded in ``[0, 1]``, so ``lam * P`` never
            exceeds ``lam``.
        dtype: storage and compute dtype (float32 default; float64 for exact reference work).
        penalty_mode: ``"auto"`` (dense for small memories, high dimensions or non-CPU devices, indexed
            where it pays), or ``"dense"`` / ``"indexed"`` to force a path (tests, benchmarks). A compute
            choice, not part of :meth:`config`; also settable as the attribute ``penalty_mode``.

    Examples:
        >>> import torch
        >>> from dmm_rl import FailureMemory
        >>> memory = FailureMemory(state_dim=4, action_dim=2, sigma=0.5, capacity=1000)
        >>> memory.add(torch.zeros(1, 4), torch.tensor([[1.0, 0.0]]))
        >>> memory.penalty(torch.zeros(2, 4), torch.tensor([[1.0, 0.0], [0.0, 1.0]]))
        tensor([1.0000, 0.0183])
        >>> len(memory)
        1
    """

    def __init__(
        self,
        state_dim: int,
        action_dim: int,
        sigma: float = 0.5,
        capacity: int = 100_000,
        state_scale: float | Sequence[float] | torch.Tensor | None = None,
        aggregate: str = "sum",
        dtype: torch.dtype = torch.float32,
        penalty_mode: str = "auto",
        kernel: str = "gaussian",
        donut_ratio: float = 2.0,
    ) -> None:
        super().__init__()
        for name, value in (("state_dim", state_dim), ("action_dim", action_dim), ("capacity", capacity)):
            if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
                raise ValueError(f"FailureMemory: {name} must be a positive int, got {value!r}.")
        _check_sigma(sigma)
        if aggregate not in AGGREGATES:
            raise ValueError(f"FailureMemory: aggregate must be one of {AGGREGATES}, got {aggregate!r}.")
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"FailureMemory: dtype must be torch.float32 or torch.float64, got {dtype}.")
        self.state_dim = state_dim
        self.action_dim = action_dim
        self.capacity = capacity
        self.aggregate = aggregate
        if kernel not in kernels.KERNELS:
            raise ValueError(f"FailureMemory: kernel must be one of {kernels.KERNELS}, got {kernel!r}.")
        ratio_ok = isinstance(donut_ratio, (int, float)) and not isinstance(donut_ratio, bool)
        if not ratio_ok or not math.isfinite(donut_ratio) or donut_ratio <= 1:
            raise ValueError(f"FailureMemory: donut_ratio must be a finite number > 1, got {donut_ratio!r}.")
        if kernel == "donut" and penalty_mode == "indexed":
            raise ValueError("FailureMemory: the donut kernel has the dense path only (penalty_mode 'auto').")
        self.kernel = kernel
        self.donut_ratio = float(donut_ratio)
        self.penalty_mode = penalty_mode
        self.register_buffer("sigma", torch.tensor(float(sigma), dtype=dtype))
        self.register_buffer("state_scale", _as_scale(state_scale, state_dim, dtype))
        self.register_buffer("states", torch.zeros(capacity, state_dim, dtype=dtype))
        self.register_buffer("actions", torch.zeros(capacity, action_dim, dtype=dtype))
        self.register_buffer("weights", torch.ones(capacity, dtype=dtype))
        # Points ever added; the ring's next slot is total_added % capacity.
        self.register_buffer("total_added", torch.zeros((), dtype=torch.long))
        # The derived index (not persisted): rebuilt lazily, dropped on clear / load_state_dict.
        self._generation = 0
        self._cache: _IndexCache | None = None
        self._prints: torch.Tensor | None = None  # derived too: see _fingerprints
        self._weighted = False  # some point has a weight < 1: distances get the weight coordinate

    @property
    def penalty_mode(self) -> str:
        return self._penalty_mode

    @penalty_mode.setter
    def penalty_mode(self, mode: str) -> None:
        if mode not in PENALTY_MODES:
            raise ValueError(f"FailureMemory: penalty_mode must be one of {PENALTY_MODES}, got {mode!r}.")
        self._penalty_mode = mode

    # -- size -------------------------------------------------------------------------------------------
    def __len__(self) -> int:
        return min(int(self.total_added), self.capacity)

    @property
    def dtype(self) -> torch.dtype:
        return self.states.dtype

    def extra_repr(self) -> str:
        scale = "None" if self.state_scale.numel() == 0 else self.state_scale.tolist()
        return (
            f"state_dim={self.state_dim}, action_dim={self.action_dim}, sigma={float(self.sigma):g}, "
            f"capacity={self.capacity}, size={len(self)}, state_scale={scale}, aggregate={self.aggregate!r}, "
            f"kernel={self.kernel!r}"
        )

    # -- writing ----------------------------------------------------------------------------------------
    def add(self, states: torch.Tensor, actions: torch.Tensor, weights: torch.Tensor | None = None) -> None:
        """Adds a batch of failure points ``[B, state_dim]``, ``[B, action_dim]``, with optional weights
        ``[B]`` in (0, 1] (default 1); all or nothing."""
        states, actions = self._check_pairs(states, actions, "add")
        n = states.shape[0]
        weights = self._check_weights(weights, n)
        if n == 0:
            return
        if n > self.capacity:  # only the newest `capacity` points would survive the ring anyway
            states, actions = states[-self.capacity :], actions[-self.capacity :]
            weights = weights[-self.capacity :]
        start = int(self.total_added) % self.capacity
        slots = (torch.arange(states.shape[0], device=self.states.device) + start) % self.capacity
        self.states[slots] = states
        self.actions[slots] = actions
        self.weights[slots] = weights
        if self.kernel == "donut" and bool((weights < 1).any()):
            raise ValueError("FailureMemory.add: the donut kernel takes no weights (all must be 1).")
        if bool((weights < 1).any()) and not self._weighted:
            self._weighted = True
            self.invalidate_index()
        self.total_added += n

    def clear(self) -> None:
        """Forgets every failure point."""
        self.total_added.zero_()
        self.weights.fill_(1)
        self._weighted = False
        self.invalidate_index()

    def invalidate_index(self) -> None:
        """Drops the derived index and every cached partial of :meth:`penalty_partial` (done by ``clear``;
        call it after writing the buffers by hand). ``add`` needs none: the index covers the new points with
        a dense tail, and a cached partial is brought up to date with the points added since."""
        self._generation += 1
        self._cache = self._prints = None

    # -- reading ----------------------------------------------------------------------------------------
    def penalty(self, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """The penalty ``P(s, a)`` of each query pair: ``[B, state_dim]``, ``[B, action_dim]`` -> ``[B]``.

        Dense: exact, in the memory's dtype, chunked over the memory so that the temporaries stay under
        64 MB whatever its size. Indexed (see ``penalty_mode``): within ``1e-6 + 1e-5 * P`` of the exact
        float64 value. An empty memory gives zeros.
        """
        states, actions = self._check_pairs(states, actions, "penalty")
        return self._finish(self._partial(states, actions[:, None, :]))[:, 0]

    def penalty_all_actions(self, states: torch.Tensor) -> torch.Tensor:
        """``P(s, a)`` for every discrete action of each state: ``[B, state_dim]`` -> ``[B, action_dim]``,
        column ``a`` for the one-hot action ``a`` (TorchRL's ``OneHot`` encoding).

        With a factorised index the tile values of a state are computed once and weighted per action.
        """
        states = self._check_rows(states, "states", self.state_dim, "penalty_all_actions")
        return self._finish(self._partial(states, self._every_action(len(states))))

    # -- cached partials: a penalty brought up to date with the points added since ------------------------
    def penalty_partial(
        self, states: torch.Tensor, actions: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The partial aggregates of ``K`` actions per state now, and the stamp that says which points they
        cover, for :meth:`penalty_from` to finish later with only the points added since.

        ``actions``: ``[B, K, action_dim]``, or None for every discrete action (``K = action_dim``). Returns
        ``partial [B, K]`` and ``stamp [B, 2]``: ``total_added`` and a fingerprint of the points held (a
        function of their values alone, so a stamp stays valid across ``state_dict`` and file round trips of
        the same points, and a cleared or replaced memory does not match it). A memory on the dense path, or
        one whose ring has wrapped, computes nothing here (its stamp says so): there the full penalty is what
        :meth:`penalty_from` gives.
        """
        states, actions = self._check_queries(states, actions, "penalty_partial")
        total = int(self.total_added)
        prints = self._fingerprints() if self.penalty_path == "indexed" else None
        stamp = torch.tensor([total, -1], device=states.device).expand(len(states), 2).clone()
        if prints is None:
            return states.new_zeros(actions.shape[:2]), stamp
        stamp[:, 1] = prints[total]
        return self._partial(states, actions), stamp

    def penalty_from(
        self,
        states: torch.Tensor,
        actions: torch.Tensor | None,
        partial: torch.Tensor,
        stamp: torch.Tensor,
    ) -> torch.Tensor:
        """``P`` of ``[B, K]`` queries from their :meth:`penalty_partial`: within the indexed tolerance of
        :meth:`penalty` (on the dense path: :meth:`penalty` itself).

        A row whose stamp matches the points held, while the ring has not wrapped, and not too far behind
        (``MAX_NEW_POINTS``, ``4 sqrt(N)`` for a memory of ``N``) adds the points added since its stamp
        (dense, exact); any other row is computed afresh.
        """
        states, actions = self._check_queries(states, actions, "penalty_from")
        if partial.shape != actions.shape[:2] or stamp.shape != (len(states), 2):
            raise ValueError(
                f"FailureMemory.penalty_from: partial {tuple(partial.shape)} and stamp "
                f"{tuple(stamp.shape)} do not fit {len(states)} states x {actions.shape[1]} actions."
            )
        total = int(self.total_added)
        prints = self._fingerprints() if self.penalty_path == "indexed" else None
        if prints is None:
            return self._finish(self._partial(states, actions))
        since, mark = stamp.to(states.device).unbind(1)
        most_new = min(MAX_NEW_POINTS, max(64, int(4 * math.sqrt(len(self)))))
        fresh = (since >= max(0, total - most_new)) & (since <= total)
        fresh[fresh.clone()] = prints.to(states.device)[since[fresh]] == mark[fresh]
        partial = partial.to(device=states.device, dtype=self.dtype).clone()
        stale = ~fresh
        if stale.any():
            partial[stale] = self._partial(states[stale], actions[stale])
        behind = fresh & (since < total)
        if behind.any():
            ids = torch.arange(int(since[behind].min()), total, device=self.states.device)  # slot = id
            points = self._with_weight(self._join(self.states[ids], self.actions[ids]), ids)
            n_act = actions.shape[1]
            queries = self._with_weight(
                self._join(states[behind].repeat_interleave(n_act, 0), actions[behind].flatten(0, 1))
            )
            new = kernels.dense_partial(
                queries,
                points,
                self._inv_two_var(),
                self.aggregate,
                _CHUNK_BYTES,
                point_ids=ids,
                first_id=since[behind].repeat_interleave(n_act),
            )
            partial[behind] = kernels.combine(partial[behind], new.reshape(-1, n_act), self.aggregate)
        return self._finish(partial)

    def _fingerprints(self) -> torch.Tensor | None:
        """``F[t]`` for ``t <= total_added``: a 62-bit fingerprint of the points ``[0, t)`` (two sums modulo
        ``2**31 - 1`` of a fixed random projection of each point's bits), extended as points are added;
        None once the ring has wrapped (then no prefix of the history is held)."""
        total = int(self.total_added)
        if total > self.capacity:
            return None
        prints = self._prints if self._prints is not None else torch.zeros(1, dtype=torch.long)
        if len(prints) <= total:
            start = len(prints) - 1
            rows = [self.states[start:total], self.actions[start:total], self.weights[start:total, None]]
            bits = torch.cat(rows, 1).cpu().contiguous().view(torch.int32).long() & 0xFFFFFFFF
            per_point = (bits[:, :, None] % _PRIME * _projection(bits.shape[1]) % _PRIME).sum(1) % _PRIME
            last = torch.stack([prints[-1] >> 31, prints[-1] & _PRIME])
            sums = (last + per_point.cumsum(0)) % _PRIME
            prints = torch.cat([prints, sums[:, 0] << 31 | sums[:, 1]])
            self._prints = prints
        return prints

    # -- the two paths ----------------------------------------------------------------------------------
    def _partial(self, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Partial aggregates of ``K`` actions per state (``actions``: ``[B, K, action_dim]``) -> ``[B, K]``,
        by the path :attr:`penalty_path` picks."""
        batch, n_act = actions.shape[:2]
        if len(self) == 0 or batch == 0:
            return states.new_zeros(batch, n_act)
        if self.penalty_path == "indexed":
            return self._indexed(states, actions)
        joined = self._join(states.repeat_interleave(n_act, 0), actions.reshape(batch * n_act, -1))
        return self._dense(joined).reshape(batch, n_act)

    def _finish(self, partial: torch.Tensor) -> torch.Tensor:
        return kernels.floor(kernels.finish(partial, self.aggregate), len(self), self.dtype)

    def _every_action(self, batch: int) -> torch.Tensor:
        eye = torch.eye(self.action_dim, dtype=self.dtype, device=self.states.device)
        return eye.expand(batch, -1, -1)

    @property
    def penalty_path(self) -> str:
        """The path :meth:`penalty` takes now: ``"dense"`` or ``"indexed"``."""
        if self.kernel == "donut":
            return "dense"
        if self.penalty_mode != "auto":
            return self.penalty_mode
        size = len(self)
        if self.states.device.type != "cpu" or size < min(_INDEX_MIN_SIZE[self.aggregate].values()):
            return "dense"
        cache = self._prepared()
        return "indexed" if cache.index is not None else "dense"

    def _dense(self, queries: torch.Tensor) -> torch.Tensor:
        size = len(self)
        points = self._with_weight(self._join(self.states[:size], self.actions[:size]), slice(0, size))
        queries = self._with_weight(queries)
        ratio = self.donut_ratio if self.kernel == "donut" else None
        return kernels.dense_partial(
            queries, points, self._inv_two_var(), self.aggregate, _CHUNK_BYTES, donut_ratio=ratio
        )

    def _inv_two_var(self) -> float:
        return 1.0 / (2.0 * float(self.sigma) ** 2)

    def _indexed(self, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Indexed partials of ``A`` actions per state (``actions``: ``[B, A, action_dim]``): ``[B, A]``."""
        cache = self._prepared(build=True)
        index, total = cache.index, int(self.total_added)
        device = states.device
        batch, n_act = actions.shape[:2]
        flat = (states.repeat_interleave(n_act, 0), actions.reshape(batch * n_act, -1))
        n_tail = total - cache.built_total
        slots = torch.arange(cache.built_total, total, device=self.states.device) % self.capacity
        extent = max(index.max_abs, float(self._join(*flat).abs().max()))
        if n_tail > 0:
            extent = max(extent, float(self._join(self.states[slots], self.actions[slots]).abs().max()))
        if extent > kernels.MAX_ABS:  # such coordinates overflow the float32 bounds and meet the FAR markers
            return self._dense(self._join(*flat)).reshape(batch, n_act)
        states, actions = states.cpu().double(), actions.cpu().double()
        inv_two_var = self._inv_two_var()
        scaled = states / self.state_scale.cpu().double() if self.state_scale.numel() else states
        joined = torch.cat([scaled.repeat_interleave(n_act, 0), actions.reshape(batch * n_act, -1)], 1)
        joined, scaled = self._with_weight(joined), self._with_weight(scaled)
        # the tail: points written since the build, exact and dense; their old points leave the index
        if total > cache.synced_total:
            new = torch.arange(cache.synced_total, total) % self.capacity
            index.remove_slots(new)
            cache.synced_total = total
        base = joined.new_zeros(batch * n_act)
        if n_tail > 0:
            tail_states = self.states[slots].cpu().double()
            if self.state_scale.numel():
                tail_states = tail_states / self.state_scale.cpu().double()
            tail = self._with_weight(torch.cat([tail_states, self.actions[slots].cpu().double()], 1), slots)
            base = kernels.dense_partial(joined, tail, inv_two_var, self.aggregate, _CHUNK_BYTES)
        if cache.groups is None:  # one group of joined vectors
            q, log_w = joined, joined.new_zeros(batch * n_act, 1, 1)
        else:
            per_state = self.aggregate != "noisy_or" or n_act == 1  # noisy_or weights inside log1p
            if per_state:
                q, acts = scaled, actions
            else:
                q, acts = scaled.repeat_interleave(n_act, 0), actions.reshape(batch * n_act, 1, -1)
            log_w = -inv_two_var * (acts[:, :, None, :] - cache.groups).square().sum(-1)
        base = base.reshape(q.shape[0], -1)
        partial = index.query(q, log_w, base, self.aggregate, inv_two_var, self.dtype)
        return partial.reshape(batch, n_act).to(device=device, dtype=self.dtype)

    def _prepared(self, build: bool = False) -> _IndexCache:
        """The current index cache, rebuilt when stale (new memory, too long a tail, other buffers).

        While the ring has not wrapped, the index holds the points ``[0, indexed_until(total))`` and the
        newer ones wait in the dense tail: a function of ``total_added`` alone, so that every process holding
        the same points gives the same bits (a resumed run those of the uninterrupted one). Once it has
        wrapped, it is rebuilt over what the ring holds whenever the tail grows past its limit."""
        total, size = int(self.total_added), len(self)
        scale = tuple(self.state_scale.tolist())
        key = (self._generation, self.states.data_ptr(), self.dtype, scale, self._weighted)
        cache = self._cache
        if total <= self.capacity:
            moved = cache is not None and cache.built_total != self._indexed_until(total)
        else:
            moved = cache is not None and not 0 <= total - cache.built_total <= cache.tail_limit
        if cache is None or cache.key != key or moved or (build and cache.index is None):
            cache = self._cache = self._build(key, total, size, force=build)
        return cache

    def _tail_limit(self, size: int) -> int:
        """The most new points the dense tail holds before a rebuild: a power of two, ``size / 16`` within
        ``[256, 4096]``, and at most ``size`` and half the capacity (distinct slots)."""
        limit = max(1, min(4096, max(256, size // 16), size, self.capacity // 2))
        return 1 << (limit.bit_length() - 1)

    def _indexed_until(self, total: int) -> int:
        """The points ``[0, n)`` an index holds at ``total`` points added (ring not wrapped): ``n >= 1`` for
        ``total >= 1``."""
        return total - total % self._tail_limit(total)

    def _build(self, key: tuple, total: int, size: int, force: bool) -> _IndexCache:
        built = self._indexed_until(total) if total <= self.capacity else total
        tail_limit = self._tail_limit(size)
        if total <= self.capacity:
            size = built  # the index holds slots [0, size)
        actions = self.actions[:size].cpu()
        found = kernels.discrete_groups(actions)
        factorised = found is not None
        dim = self.state_dim + (0 if factorised else self.action_dim) + int(self._weighted)
        thresholds = _INDEX_MIN_SIZE[self.aggregate].items()
        min_size = min((n for d, n in thresholds if d >= dim), default=None)
        wanted = force or (
            self.states.device.type == "cpu"
            and dim <= _INDEX_MAX_DIM
            and min_size is not None
            and len(self) >= min_size
        )
        if not wanted:
            return _IndexCache(key, built, total, tail_limit, None, None)
        states = self.states[:size].cpu().double()
        if self.state_scale.numel():
            states = states / self.state_scale.cpu().double()
        if found is not None:
            groups, group_of = found
            coords, n_groups = states, len(groups)
        else:
            coords = torch.cat([states, actions.double()], 1)
            groups, group_of, n_groups = None, torch.zeros(size, dtype=torch.long), 1
        coords = self._with_weight(coords, slice(0, size))
        index = kernels.TileIndex(
            coords.numpy(),
            np.arange(size),
            group_of.numpy(),
            n_groups,
            *kernels.tile_size(size, self.aggregate),
            capacity=self.capacity,
        )
        groups = None if groups is None else groups.double()
        return _IndexCache(key, built, total, tail_limit, index, groups)

    # -- persistence ------------------------------------------------------------------------------------
    def config(self) -> dict:
        """The constructor arguments that make a memory of the same kind."""
        scale = None if self.state_scale.numel() == 0 else self.state_scale.tolist()
        return {
            "state_dim": self.state_dim,
            "action_dim": self.action_dim,
            "sigma": float(self.sigma),
            "capacity": self.capacity,
            "state_scale": scale,
            "aggregate": self.aggregate,
            "kernel": self.kernel,
            "donut_ratio": self.donut_ratio,
            "dtype": str(self.dtype).removeprefix("torch."),
        }

    def save(self, path: str | os.PathLike) -> None:
        """Writes the memory to ``path`` atomically (temp file in the same folder, then ``os.replace``)."""
        path = Path(path)
        size = len(self)
        order = (torch.arange(size) + (int(self.total_added) - size)) % self.capacity  # oldest first
        payload = {
            "format": "dmm_rl.FailureMemory",
            "format_version": FORMAT_VERSION,
            "config": self.config(),
            "total_added": int(self.total_added),
            "states": self.states[order].cpu().clone(),
            "actions": self.actions[order].cpu().clone(),
            "weights": self.weights[order].cpu().clone(),
        }
        atomic.torch_save(payload, path)

    @classmethod
    def from_file(cls, path: str | os.PathLike, **kwargs) -> FailureMemory:
        """A memory holding the failures of a log: CSV, NPZ or a saved memory; every row is validated and a
        bad file is rejected whole (see :func:`dmm_rl.failure_log.load_failures` for the formats and
        ``kwargs``)."""
        from dmm_rl.failure_log import load_failures  # failure_log imports this module

        return load_failures(path, **kwargs)

    @classmethod
    def load(cls, path: str | os.PathLike, **overrides) -> FailureMemory:
        """Reads a memory written by :meth:`save`; ``overrides`` replace saved constructor arguments
        (e.g. ``capacity``, ``sigma``) other than the dims."""
        path = Path(path)
        try:
            payload = torch.load(path, map_location="cpu", weights_only=True)
        except FileNotFoundError:
            raise
        except Exception as err:  # noqa: BLE001 - any unpickling error means a corrupt file
            raise ValueError(f"{path}: not a readable FailureMemory file ({err}).") from err
        if not isinstance(payload, dict) or payload.get("format") != "dmm_rl.FailureMemory":
            raise ValueError(f"{path}: not a FailureMemory file.")
        if payload.get("format_version") != FORMAT_VERSION:
            raise ValueError(
                f"{path}: FailureMemory format version {payload.get('format_version')!r}, "
                f"this dmm_rl reads version {FORMAT_VERSION}."
            )
        config = dict(payload["config"])
        for dim in ("state_dim", "action_dim"):
            if dim in overrides and overrides[dim] != config[dim]:
                raise ValueError(
                    f"{path}: holds {dim}={config[dim]}, but {dim}={overrides[dim]} was asked for."
                )
        config.update(overrides)
        config["dtype"] = (
            getattr(torch, config["dtype"]) if isinstance(config["dtype"], str) else config["dtype"]
        )
        memory = cls(**config)
        states, actions = payload["states"], payload["actions"]
        if states.shape != (len(states), memory.state_dim) or actions.shape != (
            len(states),
            memory.action_dim,
        ):
            raise ValueError(
                f"{path}: stored arrays {tuple(states.shape)}, {tuple(actions.shape)} do not match "
                f"its dims ({memory.state_dim}, {memory.action_dim})."
            )
        weights = payload.get("weights")  # files written before weights existed hold none: all 1
        if weights is not None and weights.shape != (len(states),):
            raise ValueError(
                f"{path}: stored weights {tuple(weights.shape)} do not match {len(states)} points."
            )
        memory.add(states, actions, weights)
        return memory

    def _load_from_state_dict(
        self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
    ) -> None:
        # The shapes of the buffers carry the dims and capacity: say which one differs, not a size dump.
        for name, want in (("states", self.states.shape), ("actions", self.actions.shape)):
            got = state_dict.get(prefix + name)
            if got is not None and got.shape != want:
                raise ValueError(
                    f"FailureMemory.load_state_dict: '{prefix}{name}' has shape {tuple(got.shape)}, this "
                    f"memory "
                    f"holds {tuple(want)} (capacity, dim)."
                )
        if prefix + "weights" not in state_dict:  # a state_dict from before weights existed: all 1
            state_dict = {**state_dict, prefix + "weights": torch.ones_like(self.weights)}
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
        )
        self._weighted = bool((self.weights[: len(self)] < 1).any())
        self.invalidate_index()

    # -- helpers ----------------------------------------------------------------------------------------
    def _check_pairs(
        self, states: torch.Tensor, actions: torch.Tensor, where: str
    ) -> tuple[torch.Tensor, ...]:
        states = self._check_rows(states, "states", self.state_dim, where)
        actions = self._check_rows(actions, "actions", self.action_dim, where)
        if states.shape[0] != actions.shape[0]:
            raise ValueError(
                f"FailureMemory.{where}: {states.shape[0]} states but {actions.shape[0]} actions."
            )
        return states, actions

    def _check_rows(self, value: torch.Tensor, name: str, dim: int, where: str) -> torch.Tensor:
        """``value`` as ``[B, dim]`` finite real rows in the memory's device and dtype, or a clear error."""
        value = torch.as_tensor(value)
        if value.ndim != 2 or value.shape[1] != dim:
            raise ValueError(
                f"FailureMemory.{where}: {name} must have shape [B, {dim}], got {tuple(value.shape)}."
            )
        if value.is_complex():
            raise ValueError(f"FailureMemory.{where}: {name} must be real numbers, got {value.dtype}.")
        value = value.to(device=self.states.device, dtype=self.dtype)
        if not torch.isfinite(value).all():
            raise ValueError(f"FailureMemory.{where}: {name} contains NaN or inf.")
        return value

    def _check_queries(
        self, states: torch.Tensor, actions: torch.Tensor | None, where: str
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``[B, state_dim]`` states and ``[B, K, action_dim]`` actions (None: every discrete action)."""
        states = self._check_rows(states, "states", self.state_dim, where)
        if actions is None:
            return states, self._every_action(len(states))
        actions = torch.as_tensor(actions)
        if actions.ndim != 3 or actions.shape[0] != len(states):
            raise ValueError(
                f"FailureMemory.{where}: actions must have shape [{len(states)}, K, {self.action_dim}], "
                f"got {tuple(actions.shape)}."
            )
        flat = self._check_rows(actions.flatten(0, 1), "actions", self.action_dim, where)
        return states, flat.reshape(actions.shape)

    def _check_weights(self, weights: torch.Tensor | None, n: int) -> torch.Tensor:
        if weights is None:
            return torch.ones(n, dtype=self.dtype, device=self.states.device)
        weights = torch.as_tensor(weights).to(device=self.states.device, dtype=self.dtype)
        if weights.shape != (n,):
            raise ValueError(f"FailureMemory.add: weights must have shape [{n}], got {tuple(weights.shape)}.")
        if not torch.isfinite(weights).all() or (weights <= 0).any() or (weights > 1).any():
            raise ValueError("FailureMemory.add: weights must be finite and in (0, 1].")
        return weights

    def _with_weight(self, vectors: torch.Tensor, slots: torch.Tensor | slice | None = None) -> torch.Tensor:
        """``vectors`` with the weight coordinate appended when some point is weighted: the points' (of
        ``slots``) ``sqrt(-2 sigma^2 ln w)``, or 0 for queries (``slots`` None)."""
        if not self._weighted:
            return vectors
        if slots is None:
            column = vectors.new_zeros(vectors.shape[0], 1)
        else:
            w = self.weights[slots].to(device=vectors.device, dtype=torch.float64)
            column = (-2.0 * float(self.sigma) ** 2 * torch.log(w)).sqrt().to(vectors.dtype)[:, None]
        return torch.cat([vectors, column], 1)

    def _join(self, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """One vector per pair, [scaled state, action], so that one distance covers both terms of eq. 1."""
        if self.state_scale.numel():
            states = states / self.state_scale
        return torch.cat([states, actions], dim=-1)


_PRIME = 2**31 - 1


def _projection(width: int) -> torch.Tensor:
    """The fingerprint's fixed multipliers, ``[width, 2]`` in ``[1, 2**31 - 1)``, alike in every process."""
    return torch.randint(1, _PRIME, (width, 2), generator=torch.Generator().manual_seed(20261213))


class _IndexCache:
    """The derived index of a memory and what it was built from (``key``, ``built_total``); ``synced_total``
    is how far overwritten slots have been dropped from it. ``index`` is None when dense was chosen."""

    def __init__(
        self,
        key: tuple,
        built_total: int,
        synced_total: int,
        tail_limit: int,
        index: kernels.TileIndex | None,
        groups: torch.Tensor | None,
    ) -> None:
        self.key, self.built_total, self.synced_total = key, built_total, synced_total
        self.tail_limit, self.index, self.groups = tail_limit, index, groups


def _check_sigma(sigma: float) -> None:
    if (
        isinstance(sigma, bool)
        or not isinstance(sigma, (int, float))
        or not math.isfinite(sigma)
        or sigma <= 0
    ):
        raise ValueError(f"FailureMemory: sigma must be a finite number > 0, got {sigma!r}.")


def _as_scale(scale, state_dim: int, dtype: torch.dtype) -> torch.Tensor:
    """An empty tensor for no scale, else a positive finite vector of ``state_dim``."""
    if scale is None:
        return torch.zeros(0, dtype=dtype)
    scale = torch.as_tensor(scale, dtype=dtype).flatten()
    if scale.numel() == 1:
        scale = scale.expand(state_dim).clone()
    if scale.numel() != state_dim:
        raise ValueError(f"FailureMemory: state_scale must have {state_dim} values, got {scale.numel()}.")
    if not torch.isfinite(scale).all() or (scale <= 0).any():
        raise ValueError(f"FailureMemory: state_scale must be finite and > 0, got {scale.tolist()}.")
    return scale
