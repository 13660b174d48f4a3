"""FailureRecorder: the env transform that writes each failure ``(s_t, a_t)`` into a FailureMemory."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform

from dmm_rl import validation
from dmm_rl.memory import FailureMemory
from dmm_rl.transforms.predicates import Predicate, failure_mask, terminated_not_truncated


class FailureRecorder(Transform):
    """Adds ``(s_t, a_t)`` of every transition that ``predicate`` marks as a failure to ``memory``.

    A failure is an env event, so this is an env transform: it sees each transition once, at collection
    time, for every sub-env of a batched env, and also in a plain ``env.rollout()``. Keep it in the
    learner's process (``TransformedEnv(ParallelEnv(...), recorder)``), where the memory lives.

    Args:
        memory: the memory to write (shared by reference with the :class:`~dmm_rl.DMMReward` that reads it).
        predicate: ``transition -> bool mask`` (default :func:`terminated_not_truncated`).
        observation_key, action_key: where ``s_t`` and the action encoding ``a_t`` live.
        steps_before: 1 (the failing step, the paper's), or ``k``: the failing step and the ``k - 1`` before
            it in the same episode, the step ``j`` back with weight ``decay ** j`` (follows each sub-env's
            trajectory, so it needs the env).
        decay: that weight's discount per step back, in (0, 1].

    Examples:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> from dmm_rl import FailureMemory, FailureRecorder
        >>> memory = FailureMemory(state_dim=4, action_dim=2)
        >>> env = TransformedEnv(GymEnv("CartPole-v1"), FailureRecorder(memory))
        >>> _ = env.rollout(1000, break_when_any_done=True)
        >>> len(memory)  # a random policy drops the pole before 1000 steps
        1
    """

    def __init__(
        self,
        memory: FailureMemory,
        predicate: Predicate | None = None,
        *,
        observation_key: NestedKey = "observation",
        action_key: NestedKey = "action",
        steps_before: int = 1,
        decay: float = 1.0,
    ) -> None:
        if not isinstance(memory, FailureMemory):
            raise TypeError(f"FailureRecorder: memory must be a FailureMemory, got {type(memory).__name__}.")
        if predicate is not None and not callable(predicate):
            raise TypeError(f"FailureRecorder: predicate must be callable, got {predicate!r}.")
        super().__init__(in_keys=[observation_key, action_key], out_keys=[])
        self.memory = memory
        self.predicate = predicate or terminated_not_truncated
        self.observation_key = observation_key
        self.action_key = action_key
        self.steps_before = validation.integer(steps_before, "steps_before", "FailureRecorder", minimum=1)
        self.decay = validation.number(decay, "decay", "FailureRecorder", gt=0, le=1)
        self._history: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None  # states, actions, len

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        transition = tensordict.copy().set("next", next_tensordict)
        if self.steps_before == 1:
            self.record(transition)
        else:
            self._record_with_history(transition)
        return next_tensordict

    def record(self, transition: TensorDictBase) -> int:
        """Adds the failures of a transition tensordict (any batch shape; the failing steps themselves, also
        with ``steps_before > 1``); returns how many it added."""
        failed = failure_mask(self.predicate, transition)
        if not failed.any():
            return 0
        states = transition.get(self.observation_key)[failed]
        actions = transition.get(self.action_key)[failed]
        self.memory.add(states.reshape(states.shape[0], -1), actions.reshape(actions.shape[0], -1))
        return states.shape[0]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Offline use (a batch of transitions with a ``"next"`` entry): records its failures."""
        self.record(tensordict)
        return tensordict

    def _record_with_history(self, transition: TensorDictBase) -> int:
        """Shifts this step into each sub-env's last ``steps_before`` steps; at a failure adds them all, the
        step ``j`` back with weight ``decay ** j``; a finished episode's history is dropped."""
        batch, k = transition.batch_size, self.steps_before
        states = transition.get(self.observation_key).reshape(*batch, -1)
        actions = transition.get(self.action_key).reshape(*batch, -1).to(states.dtype)
        history = self._history
        if history is None or history[0].shape != (*batch, k, states.shape[-1]):
            history = (
                states.new_zeros(*batch, k, states.shape[-1]),
                states.new_zeros(*batch, k, actions.shape[-1]),
                torch.zeros(batch, dtype=torch.long, device=states.device),
            )
        past_s, past_a, length = history
        past_s = torch.cat([past_s[..., 1:, :], states.unsqueeze(-2)], -2)
        past_a = torch.cat([past_a[..., 1:, :], actions.unsqueeze(-2)], -2)
        length = (length + 1).clamp(max=k)
        failed = failure_mask(self.predicate, transition)
        added = 0
        if failed.any():
            back = torch.arange(k - 1, -1, -1, device=states.device)  # steps back from the failure, per slot
            valid = back < length[failed].unsqueeze(-1)  # [F, k]: slots inside the episode
            weights = (self.decay ** back.to(torch.float64)).expand_as(valid)[valid]
            self.memory.add(past_s[failed][valid], past_a[failed][valid], weights)
            added = int(valid.sum())
        done = transition.get(("next", "done"), None)
        if done is not None:
            length = length.masked_fill(done.reshape(batch), 0)
        self._history = (past_s, past_a, length)
        return added
