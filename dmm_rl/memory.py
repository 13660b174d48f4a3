"""FailureMemory: the persistent failure tensor that the DMM penalty reads.

A fixed-capacity ring of failure points ``(s_i, a_i)`` and their weights, held as registered buffers, so it
travels inside the ``state_dict`` of any TorchRL transform, env or replay buffer that holds it, and can be
shared by reference between a :class:`~dmm_rl.FailureRecorder` (which writes it) and a
:class:`~dmm_rl.DMMReward` (which reads it). The penalty itself is computed by its
:class:`~dmm_rl.kernels.PenaltyBackend` (the exact dense kernel, or a tiled index where it pays).

Across processes: after :meth:`FailureMemory.share_memory` the ring and its counters live in shared memory
with a cross-process lock, and every pickled copy (what a ``ParallelEnv`` or collector worker gets of its
env factory, whichever way TorchRL pickles it) writes and reads the same points.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import TypeVar

import torch
from torch import nn

from dmm_rl import atomic, validation
from dmm_rl.kernels import AGGREGATES, KERNELS, PENALTY_MODES, PenaltyBackend
from dmm_rl.kernels.backend import Points
from dmm_rl.metrics import MLPKeys, metric_from_config
from dmm_rl.shared import SharedAcrossProcesses, same_storage

T = TypeVar("T")

FORMAT = "dmm_rl.FailureMemory"
MIN_WEIGHT = 1e-6  # a weakened point's weight never reaches 0 (weights are in (0, 1])
FORMAT_VERSION = 2  # 2: a memory with a learned metric (its config and weights); 1: without, as before
READS_VERSIONS = (1, 2)
KEY_CHUNK = 65_536  # the states keyed at once when every point is keyed again
__all__ = ["AGGREGATES", "FORMAT_VERSION", "KERNELS", "PENALTY_MODES", "FailureMemory"]


class FailureMemory(SharedAcrossProcesses, nn.Module):
    """A ring of failure points and the penalty around them (eq. 1 of the paper).

    ``P(s, a) = agg_i w_i exp(-(|s / scale - s_i / scale|^2 + |a - a_i|^2) / (2 sigma^2))``. Actions are
    stored as encodings (one-hot for a discrete action, the raw vector of a continuous one); a full ring
    overwrites its oldest point. ``aggregate="sum"`` is the paper's unnormalised sum (it grows with the
    number of failures); ``"max"`` and ``"noisy_or"`` (``1 - prod_i (1 - k_i)``) stay in ``[0, 1]``.
    ``kernel="donut"`` is Grollman & Billard's difference of Gaussians (0 at a failure, 1 on a ring of
    ``donut_ratio``-dependent radius around it; dense path only, no weights). A point's weight ``w_i`` in
    ``(0, 1]`` scales its kernel (the discounted steps before a failure).

    With a ``metric`` (:class:`~dmm_rl.metrics.MLPKeys`) the distance is measured between learned keys
    ``phi(s)`` of the states instead of the scaled states: the memory keeps the raw points and a key of each
    (:meth:`update_metric` keys them all again when the metric is trained), and everything that reads it
    (the penalty, the shield, the cached partials) reads the keys.

    Args:
        state_dim, action_dim: sizes of a state vector and of an action encoding.
        sigma: the kernel's width (> 0), in scaled-state units.
        capacity: the most points held (> 0).
        state_scale: None (the paper's raw distance) or a positive scale (one value or ``state_dim``).
        aggregate: ``"sum"``, ``"max"`` or ``"noisy_or"``.
        dtype: ``torch.float32`` or ``torch.float64`` (exact reference work).
        penalty_mode: ``"auto"`` (the backend picks), ``"dense"`` or ``"indexed"``; a compute choice, not
            part of :meth:`config`.
        kernel: ``"gaussian"`` or ``"donut"``; donut_ratio: the donut's outer/inner width (> 1).
        metric: None (the states themselves, scaled by ``state_scale``) or a learned map of the states to
            keys, which the memory then holds (in its ``state_dict``, its files, its shared memory; moved to
            the memory's dtype); ``state_scale`` must be None then (the metric is the geometry).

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
        metric: MLPKeys | None = None,
    ) -> None:
        super().__init__()
        owner = "FailureMemory"
        self.state_dim = validation.integer(state_dim, "state_dim", owner)
        self.action_dim = validation.integer(action_dim, "action_dim", owner)
        self.capacity = validation.integer(capacity, "capacity", owner)
        sigma = validation.number(sigma, "sigma", owner, gt=0)
        self.aggregate = validation.one_of(aggregate, "aggregate", owner, AGGREGATES)
        validation.one_of(dtype, "dtype", owner, (torch.float32, torch.float64))
        self.kernel = validation.one_of(kernel, "kernel", owner, KERNELS)
        self.donut_ratio = validation.number(donut_ratio, "donut_ratio", owner, gt=1)
        if kernel == "donut" and penalty_mode == "indexed":
            raise ValueError("FailureMemory: the donut kernel has the dense path only (penalty_mode 'auto').")
        self.register_buffer("sigma", torch.tensor(sigma, dtype=dtype))
        self.register_buffer("state_scale", _as_scale(state_scale, state_dim, dtype))
        self.register_buffer("states", torch.zeros(capacity, state_dim, dtype=dtype))
        self.register_buffer("actions", torch.zeros(capacity, action_dim, dtype=dtype))
        self.register_buffer("weights", torch.ones(capacity, dtype=dtype))
        self.metric = _checked_metric(metric, state_dim, state_scale, dtype)
        if self.metric is not None:  # the key of each stored state (slot for slot with ``states``)
            self.register_buffer("keys", torch.zeros(capacity, self.metric.key_dim, dtype=dtype))
            # Odd while the metric and the keys are rewritten in place (update_metric, rekey), shared with
            # the points: a reader in another process retries a read that overlapped such a write.
            self.register_buffer("_rekeying", torch.zeros((), dtype=torch.long), persistent=False)
        # Points ever added; the ring's next slot is total_added % capacity.
        self.register_buffer("total_added", torch.zeros((), dtype=torch.long))
        # Derived, not saved, but shared with the points: whether some weight is < 1, and a version that
        # changes whenever the points are replaced (not only added to), so every process's backend knows.
        self.register_buffer("_weighted", torch.zeros((), dtype=torch.bool), persistent=False)
        self.register_buffer("_points_version", torch.zeros((), dtype=torch.long), persistent=False)
        self.home_pid = os.getpid()  # the process that made the memory (a pickled copy keeps it)
        self._lock_path: str | None = None  # the cross-process lock, once shared
        self.backend = PenaltyBackend(penalty_mode)

    @property
    def penalty_mode(self) -> str:
        return self.backend.mode

    @penalty_mode.setter
    def penalty_mode(self, mode: str) -> None:
        self.backend.mode = mode

    @property
    def penalty_path(self) -> str:
        """The path :meth:`penalty` takes now: ``"dense"`` or ``"indexed"``."""
        return self.backend.path(self.points())

    def __len__(self) -> int:
        return min(int(self.total_added), self.capacity)

    @property
    def weighted(self) -> bool:
        """Whether some point has a weight < 1 (its distances then get the weight coordinate)."""
        return bool(self._weighted)

    @property
    def version(self) -> int:
        """Changes whenever the points are replaced (clear, load_state_dict, a first weight < 1)."""
        return int(self._points_version)

    def points(self) -> Points:
        """The ring and its kernel as the penalty's kernels take them
        (:class:`~dmm_rl.kernels.backend.Points`: the buffers themselves, not copies, and the kernel's
        numbers now)."""
        return Points(
            states=self.states if self.metric is None else self.keys,
            actions=self.actions,
            weights=self.weights,
            total_added=int(self.total_added),
            capacity=self.capacity,
            version=self.version,
            weighted=self.weighted,
            sigma=float(self.sigma),
            state_scale=self.state_scale,  # empty with a metric (the keys are the geometry)
            aggregate=self.aggregate,
            kernel=self.kernel,
            donut_ratio=self.donut_ratio,
        )

    def share_memory(self) -> FailureMemory:
        """Moves the ring and its counters to shared memory with a cross-process lock
        (:mod:`dmm_rl.shared`), so that the copies of this memory in worker processes (``ParallelEnv``
        workers, the envs and policies of ``MultiSyncCollector`` / ``MultiAsyncCollector`` workers) write
        and read the same points: a failure a worker records is in the learner's memory as soon as it is
        recorded, none lost or twice. Call it before the workers start. Returns the memory."""
        return super().share_memory()

    def _picklable_state(self) -> dict:
        state = self.__dict__.copy()
        state["backend"] = self.backend.mode  # the derived index is never pickled
        return state

    def _unpickled(self) -> None:
        self.backend = PenaltyBackend(self.__dict__.pop("backend"))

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
        ``[B]`` in (0, 1] (default 1); all or nothing: every check passes before any slot is written."""
        states, actions = self._check_pairs(states, actions, "add")
        weights = self._check_weights(weights, states.shape[0])
        n = states.shape[0]
        if n == 0:
            return
        skipped = max(0, n - self.capacity)  # only the newest `capacity` points would survive the ring
        states, actions, weights = states[skipped:], actions[skipped:], weights[skipped:]
        with self._writing():  # one writer at a time; readers see the points before the new total
            start = (int(self.total_added) + skipped) % self.capacity  # where they would have landed
            slots = (torch.arange(states.shape[0], device=self.states.device) + start) % self.capacity
            if self.metric is not None:  # keyed under the lock: by the metric the points are stored under
                self.keys[slots] = self._keys_of(states, "add")
            self.states[slots] = states
            self.actions[slots] = actions
            self.weights[slots] = weights
            if not self.weighted and bool((weights < 1).any()):
                self._weighted.fill_(True)
                self.invalidate_index()
            self.total_added += n

    def weaken(self, states: torch.Tensor, actions: torch.Tensor, factor: float, above: float) -> int:
        """Multiplies by ``factor`` the weight of every point whose weighted kernel ``w_i k_i(s, a)`` at one
        of the pairs (``[B, state_dim]``, ``[B, action_dim]``) exceeds ``above``: the failures that a pair
        which did not fail contradicts (:class:`~dmm_rl.FailureShield`). Returns how many points it weakened.
        Exact and dense (a contradiction is rare); the index is rebuilt on the next query."""
        states, actions = self._check_pairs(states, actions, "weaken")
        factor = validation.number(factor, "factor", "FailureMemory.weaken", gt=0, le=1)
        if self.kernel != "gaussian":
            raise ValueError("FailureMemory.weaken: the donut kernel takes no weights.")
        size = len(self)
        if size == 0 or len(states) == 0 or factor == 1:
            return 0
        with self._writing():
            d2 = torch.cdist(self._vectors(states, "weaken"), self._stored_vectors(size)).square()
            d2 = d2 + torch.cdist(actions, self.actions[:size]).square()
            contribution = self.weights[:size] * torch.exp(-d2 / (2 * self.sigma**2))
            hit = (contribution > above).any(0)
            n = int(hit.sum())
            if n:
                self.weights[:size][hit] = (self.weights[:size][hit] * factor).clamp(min=MIN_WEIGHT)
                self._weighted.fill_(True)
                self.invalidate_index()
        return n

    def clear(self) -> None:
        """Forgets every failure point."""
        with self._writing():
            self.total_added.zero_()
            self.weights.fill_(1)
            self._weighted.fill_(False)
            self.invalidate_index()

    def update_metric(self, encoder: torch.nn.Module) -> int:
        """Copies a trained encoder's weights into the memory's metric (:meth:`MLPKeys.load_encoder`: same
        shapes, finite) and keys every stored point again, in one write (the index and every cached partial
        built on the old keys are dropped, in every process sharing the memory). Costs one forward pass of
        the metric over the points held (at most ``capacity``). Returns how many points it keyed."""
        if self.metric is None:
            raise ValueError(
                "FailureMemory.update_metric: this memory has no metric (made with metric=None)."
            )
        with self._writing(), self._rewriting_keys():
            self.metric.load_encoder(encoder)
            return self._rekey()

    def rekey(self) -> int:
        """Keys every stored point again with the metric as it is now: after writing the metric's weights by
        hand (:meth:`update_metric` does both). Returns how many points it keyed."""
        if self.metric is None:
            raise ValueError("FailureMemory.rekey: this memory has no metric (made with metric=None).")
        with self._writing(), self._rewriting_keys():
            return self._rekey()

    def _rekey(self) -> int:
        size = len(self)
        for start in range(0, size, KEY_CHUNK):
            stop = min(size, start + KEY_CHUNK)
            self.keys[start:stop] = self._keys_of(self.states[start:stop], "rekey")
        self.invalidate_index()
        return size

    @contextlib.contextmanager
    def _rewriting_keys(self) -> Iterator[None]:
        """Marks a rewrite of the metric and the keys (under the write lock): the counter is odd meanwhile."""
        self._rekeying += 1
        try:
            yield
        finally:
            self._rekeying += 1

    def read_consistently(self, read: Callable[[], T]) -> T:
        """``read()`` (a penalty computed from the metric and the keys), done again under the write lock if
        an :meth:`update_metric` or :meth:`rekey` overlapped it. Readers take no lock: adds only append (a
        reader sees the points before the new total), but a re-key rewrites the metric's weights and every
        key in place, and a read across it (another process's, on a shared memory) would mix the two spaces.
        A memory without a metric reads once."""
        if self.metric is None:
            return read()
        start = int(self._rekeying)
        if start % 2 == 0:
            result = read()
            if int(self._rekeying) == start:
                return result
        with self._writing():  # a re-key overlapped: read again once it is over (its writer holds the lock)
            return read()

    def invalidate_index(self) -> None:
        """Drops every backend's derived index and cached stamps, in this process and in those sharing the
        memory: call it after writing the buffers by hand (``add``, ``clear`` and ``load_state_dict`` need
        none)."""
        self._points_version += 1
        self.backend.invalidate()

    # -- reading ----------------------------------------------------------------------------------------
    def penalty(self, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """``P(s, a)``: of each pair (``[B, state_dim]``, ``[B, action_dim]`` -> ``[B]``), or of ``K`` actions
        per state (``[B, K, action_dim]`` -> ``[B, K]``). Dense: exact, in the memory's dtype, chunked to
        <= 64 MB of temporaries; indexed: within ``1e-6 + 1e-5 * P`` of the exact float64 value. An empty
        memory gives zeros. A transform asks a :class:`~dmm_rl.penalty.FailurePenalty` instead, which
        knows the action space (every action, the max over actions, cached partials)."""
        actions = torch.as_tensor(actions)
        if actions.ndim == 3:
            return self.read_consistently(
                lambda: self.backend.penalty(self.points(), *self.queries(states, actions, "penalty"))
            )
        states, actions = self._check_pairs(states, actions, "penalty")

        def read() -> torch.Tensor:
            queries = states if self.metric is None else self._keys_of(states, "penalty")
            return self.backend.penalty(self.points(), queries, actions[:, None, :])[:, 0]

        return self.read_consistently(read)

    def queries(
        self, states: torch.Tensor, actions: torch.Tensor | None, where: str = "queries"
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``[B, state_dim]`` states and ``[B, K, action_dim]`` actions (or None) as the kernel's queries:
        finite real tensors in the memory's device and dtype, the states as their keys where the memory has
        a metric, or a ``ValueError`` naming ``where`` and what is wrong."""
        states = self._check_rows(states, "states", self.state_dim, where)
        if self.metric is not None:
            states = self._keys_of(states, where)
        if actions is None:
            return states, None
        actions = torch.as_tensor(actions)
        if actions.ndim != 3 or actions.shape[0] != len(states):
            raise ValueError(
                f"FailureMemory.{where}: actions must have shape [{len(states)}, K, {self.action_dim}], "
                f"got {tuple(actions.shape)}."
            )
        flat = self._check_rows(actions.flatten(0, 1), "actions", self.action_dim, where)
        return states, flat.reshape(actions.shape)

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
            "metric": None if self.metric is None else self.metric.config(),
        }

    def save(self, path: str | os.PathLike) -> None:
        """Writes the memory to ``path`` atomically (temp file in the same folder, then ``os.replace``): its
        config, its points oldest first and how many were ever added."""
        size = len(self)
        order = (torch.arange(size) + (int(self.total_added) - size)) % self.capacity  # oldest first
        config = self.config()
        if self.metric is None:  # the file of a memory without a metric stays version 1, byte for byte
            config.pop("metric")
        payload = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION if self.metric is not None else 1,
            "config": config,
            "total_added": int(self.total_added),
            "states": self.states[order].cpu().clone(),
            "actions": self.actions[order].cpu().clone(),
            "weights": self.weights[order].cpu().clone(),
        }
        if self.metric is not None:  # the trained weights (the keys are made again from them on load)
            payload["metric_weights"] = self.metric.weights.cpu().clone()
        atomic.torch_save(payload, Path(path))

    @classmethod
    def load(cls, path: str | os.PathLike, **overrides) -> FailureMemory:
        """Reads a memory written by :meth:`save`; ``overrides`` replace saved constructor arguments other
        than the dims (e.g. ``capacity``, ``sigma``, or ``metric``: the points keyed in another space). With
        the saved capacity the ring is restored as it was (``total_added`` and the slots); with another one,
        the points are added oldest first to a new ring. A saved metric comes back with its weights."""
        path = Path(path)
        try:
            payload = torch.load(path, map_location="cpu", weights_only=True)
        except FileNotFoundError:
            raise
        except Exception as err:  # noqa: BLE001 - any unpickling error means a corrupt file
            first_line = next(iter(str(err).strip().splitlines()), "")  # torch's own text runs for pages
            raise ValueError(
                f"{path}: not a readable FailureMemory file ({type(err).__name__}: {first_line})."
            ) from err
        if not isinstance(payload, dict) or payload.get("format") != FORMAT:
            raise ValueError(f"{path}: not a FailureMemory file.")
        if payload.get("format_version") not in READS_VERSIONS:
            raise ValueError(
                f"{path}: FailureMemory format version {payload.get('format_version')!r}, "
                f"this dmm_rl reads versions {READS_VERSIONS}."
            )
        config = dict(payload["config"])
        for dim in ("state_dim", "action_dim"):
            if dim in overrides and overrides[dim] != config[dim]:
                raise ValueError(
                    f"{path}: holds {dim}={config[dim]}, but {dim}={overrides[dim]} was asked for."
                )
        saved_capacity = config["capacity"]
        config.update(overrides)
        if isinstance(config["dtype"], str):
            config["dtype"] = getattr(torch, config["dtype"])
        if "metric" not in overrides:  # the saved metric with its trained weights (None: a file without)
            config["metric"] = _saved_metric(path, payload["config"].get("metric"), payload)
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
        total = payload.get("total_added", len(states))
        if memory.capacity == saved_capacity and total > len(states):  # a wrapped ring: the same slots again
            memory.total_added.fill_(total - len(states))
        memory.add(states, actions, weights)
        return memory

    def _load_from_state_dict(
        self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
    ) -> None:
        # The shapes of the buffers carry the dims and capacity: say which one differs, not a size dump.
        shapes = [("states", self.states.shape), ("actions", self.actions.shape)]
        if self.metric is not None:
            shapes.append(("keys", self.keys.shape))
        for name, want in shapes:
            got = state_dict.get(prefix + name)
            if got is not None and got.shape != want:
                raise ValueError(
                    f"FailureMemory.load_state_dict: '{prefix}{name}' has shape {tuple(got.shape)}, this "
                    f"memory holds {tuple(want)} (capacity, dim)."
                )
        if self.metric is not None and prefix + "keys" not in state_dict and prefix + "states" in state_dict:
            raise ValueError(
                f"FailureMemory.load_state_dict: this memory has a metric, the state_dict holds no "
                f"'{prefix}keys' (a memory's without one)."
            )
        mine = {prefix + k: v for k, v in self.named_buffers(recurse=False, remove_duplicate=False)}
        if not mine.keys() & state_dict.keys():  # a partial load of a module around the memory: not its
            return super()._load_from_state_dict(  # points (strict loads report them missing)
                state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
            )
        if prefix + "weights" not in state_dict:  # a state_dict from before weights existed: all 1
            state_dict = {**state_dict, prefix + "weights": torch.ones_like(self.weights)}
        same = [same_storage(mine[k], v) for k, v in state_dict.items() if k in mine]
        if same and all(same):
            return  # its own shared buffers (an EnvCreator's worker loading the learner's): nothing to copy
        with self._writing():
            super()._load_from_state_dict(
                state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
            )
            self._weighted.fill_(bool((self.weights[: len(self)] < 1).any()))
            self.invalidate_index()

    # -- the geometry: what the kernel measures distance between -----------------------------------------
    def _keys_of(self, states: torch.Tensor, where: str) -> torch.Tensor:
        """The metric's keys of ``[B, state_dim]`` checked states: ``[B, key_dim]``, finite, or a clear
        error (a metric whose output dims changed, NaN keys)."""
        with torch.no_grad():
            keys = self.metric(states)
        want = (states.shape[0], self.keys.shape[1])
        if keys.shape != want:
            raise ValueError(
                f"FailureMemory.{where}: the metric gave keys of shape {tuple(keys.shape)}, the memory holds "
                f"keys of {want[1]} (a metric's output dims never change under a memory)."
            )
        if not torch.isfinite(keys).all():
            raise ValueError(f"FailureMemory.{where}: the metric gave NaN or inf keys.")
        return keys.to(self.dtype)

    def _vectors(self, states: torch.Tensor, where: str) -> torch.Tensor:
        """Checked states as the kernel measures them: their keys, or the scaled states."""
        if self.metric is not None:
            return self._keys_of(states, where)
        return states / self.state_scale if self.state_scale.numel() else states

    def _stored_vectors(self, size: int) -> torch.Tensor:
        if self.metric is not None:
            return self.keys[:size]
        return self._vectors(self.states[:size], "stored")

    # -- checks -----------------------------------------------------------------------------------------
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

    def _check_weights(self, weights: torch.Tensor | None, n: int) -> torch.Tensor:
        if weights is None:
            return torch.ones(n, dtype=self.dtype, device=self.states.device)
        weights = torch.as_tensor(weights).to(device=self.states.device, dtype=self.dtype)
        if weights.shape != (n,):
            raise ValueError(f"FailureMemory.add: weights must have shape [{n}], got {tuple(weights.shape)}.")
        if not torch.isfinite(weights).all() or (weights <= 0).any() or (weights > 1).any():
            raise ValueError("FailureMemory.add: weights must be finite and in (0, 1].")
        if self.kernel == "donut" and bool((weights < 1).any()):
            raise ValueError("FailureMemory.add: the donut kernel takes no weights (all must be 1).")
        return weights


def _checked_metric(metric, state_dim: int, state_scale, dtype: torch.dtype) -> MLPKeys | None:
    """The metric, moved to the memory's dtype, if it fits the memory."""
    if metric is None:
        return None
    if not isinstance(metric, MLPKeys):
        raise TypeError(f"FailureMemory: metric must be an MLPKeys or None, got {type(metric).__name__}.")
    if metric.state_dim != state_dim:
        raise ValueError(f"FailureMemory: the metric reads states of {metric.state_dim}, not {state_dim}.")
    if state_scale is not None:
        raise ValueError(
            "FailureMemory: a memory with a metric takes no state_scale (the metric is the geometry: give "
            "state_scale=None)."
        )
    return metric.to(dtype)


def _saved_metric(path: Path, config: dict | None, payload: dict) -> MLPKeys | None:
    """The metric of a saved memory with its saved weights (None for a file without one)."""
    if config is None:
        return None
    try:
        metric = metric_from_config(config)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{path}: its metric cannot be made ({err}).") from err
    weights = payload.get("metric_weights")
    if not isinstance(weights, torch.Tensor) or weights.shape != metric.weights.shape:
        got = tuple(weights.shape) if isinstance(weights, torch.Tensor) else type(weights).__name__
        raise ValueError(
            f"{path}: its metric's weights {got} do not fit its metric {tuple(metric.weights.shape)}."
        )
    if not torch.isfinite(weights).all():
        raise ValueError(f"{path}: its metric's weights contain NaN or inf.")
    metric = metric.to(weights.dtype)  # the saved bits, in the dtype they were saved in
    metric.weights.copy_(weights)
    return metric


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
