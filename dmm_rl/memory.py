"""FailureMemory: the persistent failure tensor that the DMM penalty reads.

A fixed-capacity ring of failure points (s_i, a_i) held as registered buffers, so it travels inside the
``state_dict`` of any TorchRL transform, env or replay buffer that holds it, and can be shared by reference
between a :class:`~dmm_rl.FailureRecorder` (which writes it) and a :class:`~dmm_rl.DMMReward` (which
reads it).
"""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Sequence
from pathlib import Path

import torch
from torch import nn

FORMAT_VERSION = 1
AGGREGATES = ("sum", "max", "noisy_or")
# Bytes a penalty() call may use for its [queries x memory-chunk] temporaries.
_CHUNK_BYTES = 64 * 2**20


class FailureMemory(nn.Module):
    """A ring buffer of failure points and the Gaussian penalty around them (eq. 1 of the paper).

    ``P(s, a) = sum_i exp(-(|s - s_i|^2 + |a - a_i|^2) / (2 sigma^2))``, where states are first divided by
    ``state_scale`` (so ``sigma`` is in normalised units) when one is given.

    Actions are stored as encodings: the one-hot vector of a discrete action (what TorchRL's ``OneHot`` spec
    gives), or the raw vector of a continuous one. When ``capacity`` points are held, each new point
    overwrites the oldest one (a ring), so the memory never grows past ``capacity``.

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
        self.register_buffer("sigma", torch.tensor(float(sigma), dtype=dtype))
        self.register_buffer("state_scale", _as_scale(state_scale, state_dim, dtype))
        self.register_buffer("states", torch.zeros(capacity, state_dim, dtype=dtype))
        self.register_buffer("actions", torch.zeros(capacity, action_dim, dtype=dtype))
        # Points ever added; the ring's next slot is total_added % capacity.
        self.register_buffer("total_added", torch.zeros((), dtype=torch.long))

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
            f"capacity={self.capacity}, size={len(self)}, state_scale={scale}, aggregate={self.aggregate!r}"
        )

    # -- writing ----------------------------------------------------------------------------------------
    def add(self, states: torch.Tensor, actions: torch.Tensor) -> None:
        """Adds a batch of failure points ``[B, state_dim]``, ``[B, action_dim]``; all or nothing."""
        states, actions = self._check_pairs(states, actions, "add")
        n = states.shape[0]
        if n == 0:
            return
        if n > self.capacity:  # only the newest `capacity` points would survive the ring anyway
            states, actions = states[-self.capacity :], actions[-self.capacity :]
        start = int(self.total_added) % self.capacity
        slots = (torch.arange(states.shape[0], device=self.states.device) + start) % self.capacity
        self.states[slots] = states
        self.actions[slots] = actions
        self.total_added += n

    def clear(self) -> None:
        """Forgets every failure point."""
        self.total_added.zero_()

    # -- reading ----------------------------------------------------------------------------------------
    def penalty(self, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """The penalty ``P(s, a)`` of each query pair: ``[B, state_dim]``, ``[B, action_dim]`` -> ``[B]``.

        Exact (no truncation), computed in the memory's dtype and chunked over the memory so that the
        temporaries stay under 64 MB whatever its size. An empty memory gives zeros.
        """
        states, actions = self._check_pairs(states, actions, "penalty")
        queries = self._join(states, actions)
        size = len(self)
        if size == 0 or queries.shape[0] == 0:
            return queries.new_zeros(queries.shape[0])
        points = self._join(self.states[:size], self.actions[:size])
        inv_two_var = 1.0 / (2.0 * self.sigma**2)
        # Query blocks of <= 4096 rows times memory chunks of `cols` points: two [rows, cols] temporaries.
        rows = min(queries.shape[0], 4096)
        cols = max(1, _CHUNK_BYTES // (2 * queries.element_size() * rows))
        out = []
        for q in queries.split(rows):
            acc = q.new_full((q.shape[0],), -math.inf) if self.aggregate == "max" else q.new_zeros(q.shape[0])
            for p in points.split(cols):
                d2 = torch.cdist(q, p, compute_mode="donot_use_mm_for_euclid_dist").square_()
                k = d2.mul_(-inv_two_var).exp_()
                if self.aggregate == "sum":
                    acc += k.sum(1)
                elif self.aggregate == "max":
                    acc = torch.maximum(acc, k.amax(1))
                else:  # noisy_or accumulates log prod(1 - k_i)
                    acc += torch.log1p(-k).sum(1)
            out.append(-torch.expm1(acc) if self.aggregate == "noisy_or" else acc)
        return torch.cat(out)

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
        }
        atomic_torch_save(payload, path)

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
        memory.add(states, actions)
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
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
        )

    # -- helpers ----------------------------------------------------------------------------------------
    def _check_pairs(
        self, states: torch.Tensor, actions: torch.Tensor, where: str
    ) -> tuple[torch.Tensor, ...]:
        checked = []
        for name, value, dim in (("states", states, self.state_dim), ("actions", actions, self.action_dim)):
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
            checked.append(value)
        if checked[0].shape[0] != checked[1].shape[0]:
            raise ValueError(
                f"FailureMemory.{where}: {checked[0].shape[0]} states but {checked[1].shape[0]} actions."
            )
        return tuple(checked)

    def _join(self, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """One vector per pair, [scaled state, action], so that one distance covers both terms of eq. 1."""
        if self.state_scale.numel():
            states = states / self.state_scale
        return torch.cat([states, actions], dim=-1)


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


def atomic_torch_save(obj, path: Path) -> None:
    """``torch.save`` to a temp file beside ``path``, fsync, then ``os.replace``: never half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
