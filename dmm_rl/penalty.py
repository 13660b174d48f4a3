"""FailurePenalty: the one object between the transforms and the kernels.

A transform (:class:`~dmm_rl.DMMReward`, :class:`~dmm_rl.FailureShield`,
:class:`~dmm_rl.exploration.FailureAwareEGreedy`) asks a :class:`FailurePenalty` for ``P(s, a)`` over its
env's action space, decided once from the action spec (:class:`ActionSpace`), never guessed from a batch:

* of the actions taken (any action space);
* of every action of a state, and so the least and the most penalised one (a finite, one-hot action set);
* the max over the actions (a finite set: over every action; a continuous space: in closed form, for the
  ``"max"`` aggregate, attained at the nearest failure's own action);
* kept as partial aggregates with a stamp (``keep``) and brought up to date later with only the failures
  recorded since (``finish``): what a replay buffer keeps per stored transition.

It holds no points: the :class:`~dmm_rl.FailureMemory` does, and the memory's backend computes the kernels
(:mod:`dmm_rl.kernels`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torchrl.data import Categorical, MultiOneHot, OneHot, TensorSpec

from dmm_rl.memory import FailureMemory

TAKEN, EVERY, NEAREST = "taken", "every", "nearest"  # what a query asks of each state's actions


@dataclass(frozen=True)
class ActionSpace:
    """An env's actions as the penalty sees them: ``discrete`` (``size`` one-hot actions) or continuous
    (vectors of ``size``). :meth:`of` reads it from a TorchRL action spec."""

    discrete: bool
    size: int

    @classmethod
    def of(cls, spec: TensorSpec) -> ActionSpace:
        """The action space of a TorchRL action spec: ``OneHot`` is discrete, a real-valued box continuous;
        a ``Categorical`` (index) action is refused, since the memory holds action encodings, and so is a
        multi-discrete one."""
        if isinstance(spec, MultiOneHot):
            raise ValueError(
                "FailurePenalty: a multi-discrete (MultiOneHot) action is not supported: its every action is "
                "not one set of one-hot rows."
            )
        if isinstance(spec, OneHot):
            return cls(True, int(spec.shape[-1]))
        if isinstance(spec, Categorical):
            raise ValueError(
                "FailurePenalty: a Categorical (index) action is not supported; the failure memory holds "
                "one-hot encodings (TorchRL's GymEnv default: categorical_action_encoding=False)."
            )
        if spec.domain != "continuous":
            raise ValueError(
                f"FailurePenalty: actions of {type(spec).__name__} are neither one-hot nor continuous."
            )
        return cls(False, int(spec.shape[-1]) if spec.shape else 1)


class FailurePenalty:
    """``P(s, a)`` of ``memory``'s failures over ``actions`` (see the module docstring).

    Args:
        memory: the memory to read (shared by reference with the recorder that writes it).
        actions: the action space (:meth:`ActionSpace.of` the env's action spec; its size must be the
            memory's ``action_dim``), or None where it is not known: then only the taken actions' penalty.

    Examples:
        >>> import torch
        >>> from torchrl.data import OneHot
        >>> from dmm_rl import FailureMemory
        >>> memory = FailureMemory(state_dim=1, action_dim=2, sigma=0.5, aggregate="max")
        >>> memory.add(torch.zeros(1, 1), torch.tensor([[1.0, 0.0]]))  # action 0 failed at s = 0
        >>> penalty = FailurePenalty(memory, ActionSpace.of(OneHot(2)))
        >>> penalty.every_action(torch.zeros(1, 1))
        tensor([[1.0000, 0.0183]])
    """

    def __init__(self, memory: FailureMemory, actions: ActionSpace | None) -> None:
        if not isinstance(memory, FailureMemory):
            raise TypeError(f"FailurePenalty: memory must be a FailureMemory, got {type(memory).__name__}.")
        if actions is not None and actions.size != memory.action_dim:
            raise ValueError(
                f"FailurePenalty: the actions have size {actions.size}, the memory holds action encodings "
                f"of {memory.action_dim}."
            )
        self.memory, self.actions = memory, actions

    # -- queries: states [B, state_dim] -> [B, K] -----------------------------------------------------
    def of(self, states: torch.Tensor, taken: torch.Tensor | None, kind: str) -> torch.Tensor:
        """``P`` of each state's actions: the ``taken`` ones (``[B, action_dim]`` -> ``[B, 1]``), every one
        (``[B, n]``), or the max over a continuous space (``NEAREST``, ``[B, 1]``)."""
        if kind == NEAREST:
            return self.max_over_actions(states)[:, None]
        m = self.memory
        return m.read_consistently(lambda: m.backend.penalty(m.points(), *self._queries(states, taken, kind)))

    def taken(self, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """``P(s, a)`` of each pair: ``[B, state_dim]``, ``[B, action_dim]`` -> ``[B]``."""
        return self.of(states, actions, TAKEN)[:, 0]

    def every_action(self, states: torch.Tensor) -> torch.Tensor:
        """``P(s, a)`` of every one-hot action of each state: ``[B, state_dim]`` -> ``[B, n]``."""
        return self.of(states, None, EVERY)

    def max_over_actions(self, states: torch.Tensor) -> torch.Tensor:
        """``max_a P(s, a)`` per state ``[B, state_dim] -> [B]``: over every action of a finite set, or, for
        continuous actions, exact for the ``"max"`` aggregate (the nearest failure's state kernel: the max is
        attained at that failure's own action; dense path); the unbounded ``"sum"`` and ``"noisy_or"`` have
        no such form and raise."""
        if self._space().discrete:
            return self.every_action(states).amax(-1)
        m = self.memory
        if m.aggregate != "max" or m.kernel != "gaussian":
            raise ValueError(
                "FailurePenalty: the max over a continuous action space has a closed form for the gaussian "
                f"kernel and aggregate='max' only (this memory's: {m.kernel!r}, {m.aggregate!r})."
            )

        def read() -> torch.Tensor:
            queries, _ = m.queries(states, None, "max_over_actions")
            return m.backend.state_penalty(m.points(), queries)

        return m.read_consistently(read)

    def kind(self, every: bool) -> str:
        """The query of every action, or of the max over actions (``every=False``), in this action space."""
        if self._space().discrete:
            return EVERY
        if every:
            raise ValueError("FailurePenalty: every action of a continuous action space is not a finite set.")
        return NEAREST

    # -- kept partials (a replay buffer's cache) ------------------------------------------------------
    def keep(
        self, states: torch.Tensor, taken: torch.Tensor | None, kind: str
    ) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Partial aggregates ``[B, K]`` of the query and their stamps ``[B, 2]``
        (:mod:`dmm_rl.kernels.stamps`), for :meth:`finish` to bring up to date later; None for a query that
        is never kept (``NEAREST``)."""
        if kind == NEAREST:
            return None
        m = self.memory
        return m.read_consistently(
            lambda: m.backend.partial_with_stamp(m.points(), *self._queries(states, taken, kind))
        )

    def finish(
        self,
        states: torch.Tensor,
        taken: torch.Tensor | None,
        kind: str,
        partial: torch.Tensor,
        stamp: torch.Tensor,
    ) -> torch.Tensor:
        """``P [B, K]`` from :meth:`keep`'s output: a row whose stamp names the points held now gets only the
        points added since (dense, exact); any other row is computed afresh."""
        m = self.memory

        def read() -> torch.Tensor:
            queries, actions = self._queries(states, taken, kind)
            if partial.shape != actions.shape[:2] or stamp.shape != (len(queries), 2):
                raise ValueError(
                    f"FailurePenalty.finish: partial {tuple(partial.shape)} and stamp {tuple(stamp.shape)} "
                    f"do not fit {len(queries)} states x {actions.shape[1]} actions."
                )
            return m.backend.from_partial(m.points(), queries, actions, partial, stamp)

        return m.read_consistently(read)

    def _space(self) -> ActionSpace:
        if self.actions is None:
            raise ValueError(
                "FailurePenalty: every action and the max over actions need the action space: give the env's "
                "action spec (DMMReward(..., action_spec=env.action_spec) in a replay buffer)."
            )
        return self.actions

    def _queries(
        self, states: torch.Tensor, taken: torch.Tensor | None, kind: str
    ) -> tuple[torch.Tensor, ...]:
        m = self.memory
        if kind == TAKEN:
            return m.queries(states, torch.as_tensor(taken)[:, None, :], "penalty")
        if kind != EVERY or not self._space().discrete:
            raise ValueError(f"FailurePenalty: no {kind!r} query for {self.actions}.")
        states = torch.as_tensor(states)
        eye = torch.eye(m.action_dim, dtype=m.dtype, device=m.states.device)
        return m.queries(states, eye.expand(len(states), -1, -1), "every_action")
