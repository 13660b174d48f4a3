"""Failure-aware exploration: epsilon-greedy whose exploratory actions avoid what failed in similar states.

Grollman & Billard (ICRA 2011, "Donut as I do: learning from failed demonstrations") use failures to shape
the distribution that new attempts are drawn from, not the reward. :class:`FailureAwareEGreedy` does that
for a DQN: it keeps TorchRL's ``EGreedyModule`` (the same epsilon schedule, the same "explore or not" draw)
and replaces only the uniform draw of the exploratory action by a draw from

    pi(a | s) proportional to exp(-beta * P(s, a)),

with ``P`` the failure memory's penalty of each discrete action. An empty memory (or ``beta = 0``) gives
the uniform draw back; a large ``beta`` never explores an action whose (s, a) is a recorded failure while
another is clear. With the memory's ``kernel="donut"`` and ``beta < 0`` the draw is pulled towards the ring
around past failures, as in Grollman & Billard's donut.

:class:`EGreedy` is TorchRL's ``EGreedyModule`` with its schedule advanced by a whole batch in one write;
every epsilon-greedy module of dmm_rl's agents builds on it.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import OneHot
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules import EGreedyModule

from dmm_rl import validation
from dmm_rl.memory import FailureMemory
from dmm_rl.penalty import ActionSpace, FailurePenalty


class EGreedy(EGreedyModule):
    """TorchRL's ``EGreedyModule``, whose ``step(frames)`` advances epsilon by ``frames`` in one write.

    ``EGreedyModule.step`` runs one tensor update per frame (5-8 ms for a 256-frame batch, in the learner and
    again in an asynchronous collection worker); this one repeats the same arithmetic (each frame's
    ``max(eps_end, eps - (eps_init - eps_end) / annealing_num_steps)`` in the buffers' dtypes) on NumPy
    scalars, so epsilon is bit for bit ``EGreedyModule``'s, and stops once epsilon no longer changes.

    Examples:
        >>> from torchrl.data import OneHot
        >>> explore = EGreedy(OneHot(2), eps_init=1.0, eps_end=0.1, annealing_num_steps=1000)
        >>> explore.step(500)
        >>> round(float(explore.eps), 4)
        0.55
    """

    def step(self, frames: int = 1) -> None:
        """Advances the epsilon schedule by ``frames`` env steps."""
        end, eps = _scalar(self.eps_end), _scalar(self.eps)
        decrement = _scalar((self.eps_init - self.eps_end) / self.annealing_num_steps)
        for _ in range(frames):
            new = eps.dtype.type(max(end, eps - decrement))
            if new == eps:  # a fixed point: every later frame gives it again
                break
            eps = new
        self.eps.fill_(float(eps))


def _scalar(tensor: torch.Tensor):
    """A one-element tensor as a NumPy scalar of its dtype."""
    return tensor.detach().cpu().numpy()[()]


class FailureAwareEGreedy(EGreedy):
    """``EGreedyModule`` with exploratory actions drawn with probability ``exp(-beta * P(s, a))``.

    Args:
        spec: the env's one-hot action spec.
        memory: the failure memory to read (shared with the :class:`~dmm_rl.FailureRecorder` that writes it).
        beta: inverse temperature of the draw (finite; 0 is uniform, like ``EGreedyModule``).
        eps_init, eps_end, annealing_num_steps: the epsilon schedule, as in ``EGreedyModule``.
        random_frames: frames at the start during which every action is exploratory (the failure-aware
            counterpart of a collector's ``init_random_frames``, which draws uniformly); counted down by
            :meth:`step` together with the epsilon schedule.
        observation_key, action_key: where ``s`` and the action live.

    Examples:
        >>> import torch
        >>> from torchrl.data import OneHot
        >>> from tensordict import TensorDict
        >>> from dmm_rl import FailureMemory
        >>> memory = FailureMemory(1, 2, sigma=0.5)
        >>> memory.add(torch.zeros(1, 1), torch.tensor([[1.0, 0.0]]))  # action 0 failed at s = 0
        >>> explore = FailureAwareEGreedy(OneHot(2), memory, beta=50.0, eps_init=1.0)
        >>> td = TensorDict({"observation": torch.zeros(100, 1), "action": torch.zeros(100, 2)}, [100])
        >>> int(explore(td)["action"][:, 1].sum())  # every exploratory action avoids the failed one
        100
    """

    def __init__(
        self,
        spec: OneHot,
        memory: FailureMemory,
        beta: float = 5.0,
        eps_init: float = 1.0,
        eps_end: float = 0.1,
        annealing_num_steps: int = 1000,
        *,
        random_frames: int = 0,
        observation_key: NestedKey = "observation",
        action_key: NestedKey = "action",
    ) -> None:
        if not isinstance(memory, FailureMemory):
            raise TypeError(
                f"FailureAwareEGreedy: memory must be a FailureMemory, got {type(memory).__name__}."
            )
        if not isinstance(spec, OneHot) or spec.shape[-1] != memory.action_dim:
            raise ValueError(
                f"FailureAwareEGreedy: needs a OneHot action spec of {memory.action_dim} actions (the "
                f"memory's action_dim), got {spec}."
            )
        beta = validation.number(beta, "beta", "FailureAwareEGreedy")
        random_frames = validation.integer(random_frames, "random_frames", "FailureAwareEGreedy", minimum=0)
        super().__init__(spec, eps_init, eps_end, annealing_num_steps, action_key=action_key)
        self.memory = memory
        self.penalty = FailurePenalty(memory, ActionSpace.of(spec))
        self.beta = beta
        self.observation_key = observation_key
        self.register_buffer("random_frames_left", torch.tensor(random_frames, dtype=torch.long))

    def step(self, frames: int = 1) -> None:
        """Advances the epsilon schedule and the all-random start by ``frames`` env steps."""
        self.random_frames_left.sub_(frames).clamp_(min=0)
        super().step(frames)

    def action_probs(self, states: torch.Tensor) -> torch.Tensor:
        """The exploratory draw's probabilities ``[B, n_actions]`` for states ``[B, state_dim]``."""
        return torch.softmax(-self.beta * self.penalty.every_action(states), dim=-1)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if exploration_type() not in (ExplorationType.RANDOM, None):
            return tensordict
        action = tensordict.get(self.action_key)
        states = tensordict.get(self.observation_key)
        batch = action.shape[:-1]
        eps = 1.0 if int(self.random_frames_left) > 0 else self.eps
        explore = torch.rand(batch, device=action.device) < eps
        if explore.any():
            probs = self.action_probs(states[explore].reshape(int(explore.sum()), -1))
            drawn = torch.multinomial(probs, 1).squeeze(-1)
            action = action.clone()
            action[explore] = torch.nn.functional.one_hot(drawn, action.shape[-1]).to(action.dtype)
            tensordict.set(self.action_key, action)
        return tensordict
