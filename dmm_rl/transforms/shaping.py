"""The forms a :class:`~dmm_rl.DMMReward` can give its reward term, one small strategy each.

A strategy says what it asks the penalty (:meth:`Shaping.queries`: ``n`` blocks of states;
:meth:`Shaping.ask`: of each state, the taken action, every action or the max over actions) and how the
answers become the term added to the reward (:meth:`Shaping.term`).
"""

from __future__ import annotations

import torch

from dmm_rl.greedy import first_max
from dmm_rl.penalty import TAKEN, FailurePenalty


class Shaping:
    """The paper's eq. 2: ``term = -lam * P(s_t, a_t)``."""

    name = "penalty"
    needs_next_state = False
    reads_flag = False  # the term comes from the transition's failure mark, not from the memory

    def queries(self, states: torch.Tensor, next_states: torch.Tensor | None) -> tuple[torch.Tensor, int]:
        """The states to ask the penalty about, ``[n B, state_dim]`` in ``n`` blocks, for flat ``states
        [B, state_dim]`` (and ``next_states``)."""
        return states, 1

    def ask(self, penalty: FailurePenalty) -> str:
        """What to ask of each state's actions: the taken one (:data:`~dmm_rl.penalty.TAKEN`), every one,
        or the max over a continuous space (:meth:`FailurePenalty.kind`)."""
        return TAKEN

    def term(self, p: torch.Tensor, actions: torch.Tensor, lam: torch.Tensor) -> torch.Tensor:
        """The reward term ``[B]`` from the penalty's answers ``p [n B, K]``."""
        return -lam * p[:, 0]


class ContrastiveShaping(Shaping):
    """``term = -lam * (P(s_t, a_t) - min_a P(s_t, a))`` for one-hot actions: only the choice among the
    actions of a state is steered, not the value of being in it."""

    name = "contrastive"

    def ask(self, penalty):
        return penalty.kind(every=True)

    def term(self, p, actions, lam):
        n = p.shape[-1]
        if actions.shape[-1] != n or not ((actions == 0) | (actions == 1)).all() or not actions.any(-1).all():
            raise ValueError(f"DMMReward: 'contrastive' needs one-hot actions of {n}; got other rows.")
        chosen = first_max(actions)  # the first 1 of a row: what a OneHot env executes
        return -lam * (p.gather(1, chosen[:, None])[:, 0] - p.amin(-1))


class PotentialShaping(Shaping):
    """Potential-based shaping (Ng, Harada & Russell 1999): ``term = gamma * Phi(s_t+1) - Phi(s_t)`` with
    ``Phi(s) = -lam * max_a P(s, a)``: over the one-hot actions, or over a continuous action space (exact
    for the ``"max"`` aggregate, see :meth:`FailurePenalty.max_over_actions`; the others refuse). It
    telescopes over an episode, so the optimal policy is unchanged and, as ``Phi <= 0``, ending early can
    only cost."""

    name = "potential"
    needs_next_state = True

    def __init__(self, gamma: float) -> None:
        self.gamma = gamma

    def queries(self, states, next_states):
        if next_states is None:
            raise ValueError("DMMReward: the 'potential' shaping needs the next states.")
        return torch.cat([states, next_states]), 2

    def ask(self, penalty):
        return penalty.kind(every=False)

    def term(self, p, actions, lam):
        phi, next_phi = (-lam * p.amax(-1)).chunk(2)
        return self.gamma * next_phi - phi


class CostShaping(Shaping):
    """``term = -lam * c_t``, with ``c_t`` the transition's own failure mark (``("next", "failure")``, which a
    :class:`~dmm_rl.FailureRecorder` writes): the kernel shrunk to the failing transition, Recovery RL's
    "reward penalty" baseline (Thananjeyan et al. 2021). It asks the memory nothing."""

    name = "cost"
    reads_flag = True

    def queries(self, states, next_states):
        raise TypeError("DMMReward: the 'cost' shaping reads the failure mark, not the memory.")

    def term(self, p, actions, lam):
        return -lam * p.to(lam.dtype)


SHAPINGS = ("penalty", "contrastive", "potential", "cost")


def make_shaping(name: str, gamma: float) -> Shaping:
    """The strategy named ``name`` (one of :data:`SHAPINGS`)."""
    if name == "potential":
        return PotentialShaping(gamma)
    if name == "cost":
        return CostShaping()
    return ContrastiveShaping() if name == "contrastive" else Shaping()
