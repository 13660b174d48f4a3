"""KeyLearner: the memory learns what "near" means from what the agent's states led to.

The memory keeps its raw failure points and one-shot writes; what is learned is the space its kernel
measures in (:mod:`dmm_rl.metrics`). The agent's collected states are labelled by their outcome
(:class:`~dmm_rl.agents.outcomes.OutcomeLabels`: danger within the radius of a failure, safe farther), an
encoder of the memory's metric's shape is trained on balanced minibatches of them, and every
``publish_every`` frames it is handed to the memory, which keys every point again
(:meth:`~dmm_rl.FailureMemory.update_metric`). Two designs (:class:`~dmm_rl.runs.config.KeysConfig`):

* ``"classifier"``: a linear head on the unit key predicts danger (binary cross-entropy): the keys are the
  danger classifier's features, Neural Episodic Control's idea of keys with Intrinsic Fear's network;
* ``"contrastive"``: ADVICE's outcome-contrastive keys, with the supervised contrastive loss (Khosla et
  al., 2020): each key's positives are the keys of the same outcome in the minibatch;
* ``"nca"``: a linear map started at the task's fixed-scale kernel and trained by Neighbourhood Components
  Analysis under the memory's own kernel: the kernel's soft nearest neighbours of a state share its outcome.

Until the labels hold half a minibatch of each outcome the memory keys by its metric's initial weights
(seeded, random; ``"nca"``'s: the fixed-scale kernel itself).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import nn

from dmm_rl.agents.outcomes import OutcomeLabels
from dmm_rl.memory import FailureMemory
from dmm_rl.metrics import MLPKeys
from dmm_rl.runs.config import KeysConfig

FLAG_KEY = "failure"  # the recorder's mark, under "next"


def make_metric(keys: KeysConfig, state_dim: int, seed: int) -> MLPKeys:
    """The memory's metric for ``keys``: unit keys of ``key_dim`` through ``hidden`` (tanh), or for
    ``"nca"`` a linear map started at the fixed-scale kernel (``init_scale``; 1: the raw state)."""
    if keys.design == "nca":
        scale = keys.init_scale or 1.0
        return MLPKeys(state_dim, state_dim, (), normalize=False, seed=seed, init_scale=scale)
    return MLPKeys(state_dim, keys.key_dim, keys.hidden, activation="tanh", normalize=True, seed=seed)


def neighbourhood_components(
    keys: torch.Tensor, labels: torch.Tensor, sigma: float, actions: torch.Tensor | None = None
) -> torch.Tensor:
    """Goldberger et al.'s NCA loss under the Gaussian kernel of width ``sigma``: each key's soft nearest
    neighbours (``softmax_j -|k_i - k_j|^2 / (2 sigma^2)``, itself left out; with ``actions``, the memory's
    kernel's action term added to the distance) and minus the log of the mass they put on keys of its own
    label, averaged."""
    d2 = torch.cdist(keys, keys).square()
    if actions is not None:
        d2 = d2 + torch.cdist(actions, actions).square()
    logits = -d2 / (2 * sigma**2)
    self_mask = torch.eye(len(keys), dtype=torch.bool, device=keys.device)
    log_p = torch.log_softmax(logits.masked_fill(self_mask, float("-inf")), dim=1)
    same = (labels[:, None] == labels[None, :]) & ~self_mask
    return -torch.logsumexp(log_p.masked_fill(~same, float("-inf")), dim=1).mean()


def supervised_contrastive(keys: torch.Tensor, labels: torch.Tensor, temperature: float) -> torch.Tensor:
    """Khosla et al.'s supervised contrastive loss of unit ``keys [B, D]`` with ``labels [B]`` (any values
    compared for equality, e.g. an outcome and an action): for each anchor, the mean over its positives
    (the other keys of its label) of ``-log softmax`` of its similarities to every other key."""
    logits = keys @ keys.t() / temperature
    self_mask = torch.eye(len(keys), dtype=torch.bool, device=keys.device)
    logits = logits.masked_fill(self_mask, float("-inf"))
    log_prob = logits - torch.logsumexp(logits, dim=1, keepdim=True)
    positives = (labels[:, None] == labels[None, :]) & ~self_mask
    count = positives.sum(1).clamp(min=1)
    return -(log_prob.masked_fill(~positives, 0.0).sum(1) / count).mean()


class KeyLearner:
    """Trains ``memory``'s keys (see the module docstring) from the batches an agent collects.

    Args:
        config: the design and its settings.
        memory: a memory made with :func:`make_metric`'s metric.
    """

    def __init__(self, config: KeysConfig, memory: FailureMemory) -> None:
        if memory.metric is None:
            raise ValueError("KeyLearner: the memory has no metric to learn (made with metric=None).")
        self.config = c = config
        self.memory = memory
        action_key = "action" if c.pairs else None
        self.labels = OutcomeLabels(c.radius, c.buffer_size, c.batch_size, FLAG_KEY, action_key=action_key)
        self.encoder = memory.metric.encoder().float()
        head_in = memory.metric.key_dim + (memory.action_dim if c.pairs else 0)
        self.head = nn.Linear(head_in, 1) if c.design == "classifier" else None
        params = list(self.encoder.parameters()) + (list(self.head.parameters()) if self.head else [])
        self.optim = torch.optim.Adam(params, lr=c.lr)
        self.since_publish = 0
        self.owed = 0.0  # fractional minibatches carried between blocks (steps_per_frame * frames)

    def keys(self, states: torch.Tensor) -> torch.Tensor:
        """The trained encoder's keys (what the memory keys by once published)."""
        keys = self.encoder(states)
        return nn.functional.normalize(keys, dim=-1) if self.memory.metric.normalize else keys

    def loss(self, rows: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        """The design's loss on labelled rows: states, or state-action pairs (``pairs``)."""
        n = self.memory.state_dim
        keys, actions = self.keys(rows[:, :n]), (rows[:, n:] if self.config.pairs else None)
        if self.head is not None:
            inputs = keys if actions is None else torch.cat([keys, actions], -1)
            return nn.functional.binary_cross_entropy_with_logits(self.head(inputs).squeeze(-1), labels)
        if self.config.design == "nca":
            return neighbourhood_components(keys, labels, float(self.memory.sigma), actions)
        if actions is not None:  # positives: the same outcome of the same action
            labels = labels * (actions.shape[1] + 1) + actions.argmax(-1)
        return supervised_contrastive(keys, labels, self.config.temperature)

    def observe(self, data: TensorDictBase) -> None:
        """Labels the states of a collected batch."""
        self.labels.observe(data)

    def learn(self, frames: int) -> dict[str, float]:
        """The minibatches owed for ``frames`` collected frames, and the memory keyed by the encoder once
        ``publish_every`` frames passed since it last was; returns what to log."""
        c = self.config
        self.owed += c.steps_per_frame * frames
        steps, self.owed = int(self.owed), self.owed - int(self.owed)
        logs: dict[str, float] = {"keys/danger_states": len(self.labels.danger)}
        if not self.labels.ready or steps == 0:
            return logs
        total = 0.0
        for _ in range(steps):
            loss = self.loss(*self.labels.sample())
            self.optim.zero_grad(set_to_none=True)
            loss.backward()
            self.optim.step()
            total += float(loss.detach())
        logs["keys/loss"] = total / steps
        self.since_publish += frames
        if self.since_publish >= c.publish_every:
            self.since_publish = 0
            logs["keys/rekeyed"] = self.memory.update_metric(self.encoder)
        return logs

    def state_dict(self) -> dict:
        """The encoder, the head, the optimizer, the labels and the counters (the memory's metric travels
        with the memory)."""
        return {
            "encoder": self.encoder.state_dict(),
            "head": None if self.head is None else self.head.state_dict(),
            "optim": self.optim.state_dict(),
            "labels": self.labels.state_dict(),
            "since_publish": self.since_publish,
            "owed": self.owed,
        }

    def load_state_dict(self, state: dict) -> None:
        self.encoder.load_state_dict(state["encoder"])
        if self.head is not None:
            self.head.load_state_dict(state["head"])
        self.optim.load_state_dict(state["optim"])
        self.labels.load_state_dict(state["labels"])
        self.since_publish, self.owed = state["since_publish"], state["owed"]
