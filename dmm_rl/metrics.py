"""The space a FailureMemory measures nearness in: learned keys of the states.

Without a metric a memory measures raw (or fixed-, or running-scaled) state distance. With one it keeps
the raw ``(s, a)`` it records and a key ``phi(s)`` of every stored state, and its kernel is
``exp(-(|phi(s) - phi(s_i)|^2 + |a - a_i|^2) / (2 sigma^2))``: near means near in the learned space.

:class:`MLPKeys` is such a map: an MLP whose weights are one flat buffer, so that it travels inside the
memory's ``state_dict``, its checkpoints and its saved files, and, once the memory is shared, every worker's
copy reads the same weights. It is a snapshot, not a model under training: a learner trains an ordinary
``nn.Module`` (:meth:`MLPKeys.encoder` makes one of the same shape) and hands it to
:meth:`FailureMemory.update_metric`, which copies its weights and keys every stored point again in one
write. The keys of a learned space move only when a learner says so, and then all together.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from dmm_rl import validation
from dmm_rl.shared import SharedAcrossProcesses

ACTIVATIONS = {"tanh": nn.Tanh, "relu": nn.ReLU}
__all__ = ["ACTIVATIONS", "MLPKeys", "metric_from_config"]


class MLPKeys(SharedAcrossProcesses, nn.Module):
    """``phi(s)``: an MLP from ``state_dim`` through ``hidden`` to ``key_dim``, the activation between
    layers, none after the last; with ``normalize`` the key is scaled to unit length (so that ``sigma`` is
    a distance on the unit sphere, in [0, 2], whatever the weights' scale).

    Args:
        state_dim: the size of a state vector.
        key_dim: the size of a key.
        hidden: the hidden layers' widths (``()``: one linear map).
        activation: ``"tanh"`` or ``"relu"``.
        normalize: keys of unit length.
        seed: the initial weights' seed (PyTorch's default ``nn.Linear`` init under it).
        init_scale: for a linear map (``hidden=()``, ``key_dim == state_dim``) only: start at
            ``diag(1 / init_scale)`` and no bias, the fixed-scale kernel itself (one value or ``state_dim``),
            instead of random weights; the map then learns away from the task's own metric.

    Examples:
        >>> import torch
        >>> keys = MLPKeys(state_dim=4, key_dim=3, hidden=(8,), normalize=False)
        >>> keys(torch.zeros(2, 4)).shape
        torch.Size([2, 3])
        >>> encoder = keys.encoder()  # a trainable nn.Sequential of the same shape and weights
        >>> torch.equal(encoder(torch.ones(1, 4)), keys(torch.ones(1, 4)))
        True
    """

    def __init__(
        self,
        state_dim: int,
        key_dim: int,
        hidden: Sequence[int] = (64,),
        activation: str = "tanh",
        normalize: bool = True,
        seed: int = 0,
        init_scale: float | Sequence[float] | None = None,
    ) -> None:
        super().__init__()
        owner = "MLPKeys"
        self.state_dim = validation.integer(state_dim, "state_dim", owner)
        self.key_dim = validation.integer(key_dim, "key_dim", owner)
        self.hidden = tuple(validation.integer(h, "hidden", owner) for h in hidden)
        self.activation = validation.one_of(activation, "activation", owner, tuple(ACTIVATIONS))
        if not isinstance(normalize, bool):
            raise ValueError(f"{owner}: normalize must be a bool, got {normalize!r}.")
        self.normalize = normalize
        self.seed = validation.integer(seed, "seed", owner, minimum=0)
        self.init_scale = _init_scale(init_scale, self, owner)
        self._lock_path = None
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            initial = self._build()
        if self.init_scale is not None:  # the fixed-scale kernel: keys = s / scale
            with torch.no_grad():
                initial[0].weight.copy_(torch.diag(1.0 / torch.tensor(self.init_scale)))
                initial[0].bias.zero_()
        self.register_buffer("weights", nn.utils.parameters_to_vector(initial.parameters()).detach().clone())

    @property
    def widths(self) -> tuple[int, ...]:
        return (self.state_dim, *self.hidden, self.key_dim)

    def _build(self) -> nn.Sequential:
        layers: list[nn.Module] = []
        widths = self.widths
        for i, (n_in, n_out) in enumerate(zip(widths[:-1], widths[1:])):
            layers.append(nn.Linear(n_in, n_out))
            if i < len(widths) - 2:
                layers.append(ACTIVATIONS[self.activation]())
        return nn.Sequential(*layers)

    def encoder(self) -> nn.Sequential:
        """A trainable ``nn.Sequential`` of this shape holding these weights (a copy: training it changes
        nothing here until :meth:`load_encoder`). Its output is the key before ``normalize``."""
        module = self._build().to(dtype=self.weights.dtype, device=self.weights.device)
        nn.utils.vector_to_parameters(self.weights.detach().clone(), module.parameters())
        return module

    def load_encoder(self, encoder: nn.Module) -> None:
        """Copies the weights of ``encoder`` (an :meth:`encoder`, trained) into this map. A module of
        another shape is refused by name: the keys' dims never change under a memory."""
        params = list(encoder.parameters())
        want = [p.shape for p in self._build().parameters()]
        got = [p.shape for p in params]
        if got != want:
            raise ValueError(
                f"MLPKeys.load_encoder: the encoder's parameter shapes {[tuple(s) for s in got]} are not "
                f"this map's {[tuple(s) for s in want]} (widths {self.widths})."
            )
        flat = nn.utils.parameters_to_vector(params).detach().to(self.weights)
        if not torch.isfinite(flat).all():
            raise ValueError("MLPKeys.load_encoder: the encoder's weights contain NaN or inf.")
        self.weights.copy_(flat)

    def forward(self, states: torch.Tensor) -> torch.Tensor:
        """``[B, state_dim]`` states -> ``[B, key_dim]`` keys (in the weights' dtype)."""
        x = states.to(self.weights.dtype)
        offset, widths = 0, self.widths
        for i, (n_in, n_out) in enumerate(zip(widths[:-1], widths[1:])):
            weight = self.weights[offset : offset + n_in * n_out].view(n_out, n_in)
            offset += n_in * n_out
            bias = self.weights[offset : offset + n_out]
            offset += n_out
            x = torch.addmm(bias, x, weight.t())
            if i < len(widths) - 2:
                x = torch.tanh(x) if self.activation == "tanh" else torch.relu(x)
        if self.normalize:
            x = nn.functional.normalize(x, dim=-1)
        return x

    def config(self) -> dict:
        """The constructor arguments (the weights travel apart, as the ``weights`` buffer)."""
        return {
            "kind": type(self).__name__,
            "state_dim": self.state_dim,
            "key_dim": self.key_dim,
            "hidden": list(self.hidden),
            "activation": self.activation,
            "normalize": self.normalize,
            "seed": self.seed,
            "init_scale": None if self.init_scale is None else list(self.init_scale),
        }

    def extra_repr(self) -> str:
        return f"widths={self.widths}, activation={self.activation!r}, normalize={self.normalize}"


def _init_scale(scale, metric: MLPKeys, owner: str) -> tuple[float, ...] | None:
    if scale is None:
        return None
    if metric.hidden or metric.key_dim != metric.state_dim:
        raise ValueError(f"{owner}: init_scale starts a linear map only (hidden=(), key_dim == state_dim).")
    values = [float(scale)] * metric.state_dim if validation.is_number(scale) else [float(v) for v in scale]
    if len(values) != metric.state_dim:
        raise ValueError(f"{owner}: init_scale must have {metric.state_dim} values, got {len(values)}.")
    for v in values:
        validation.number(v, "init_scale", owner, gt=0)
    return tuple(values)


METRICS = {"MLPKeys": MLPKeys}


def metric_from_config(config: dict) -> MLPKeys:
    """The metric that :meth:`MLPKeys.config` describes (its initial weights; a memory's file or
    ``state_dict`` brings the trained ones)."""
    config = dict(config)
    kind = config.pop("kind", None)
    if kind not in METRICS:
        raise ValueError(f"metric kind {kind!r} is not one of {tuple(METRICS)}.")
    return METRICS[kind](**config)
