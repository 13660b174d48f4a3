"""OutcomeLabels: the states an agent collects, labelled by what they led to.

A state is *danger* when a failure came within ``radius`` steps of it (the failing step's own state and the
``radius - 1`` before it in the same episode), *safe* once farther: it leaves a per-env queue as safe when
``radius - 1`` later steps passed without a failure, or when its episode ends without one. This is Lipton et
al.'s fear-radius labelling (Intrinsic Fear) and the outcome labels of ADVICE's contrastive keys; the danger
and the safe states each go to a buffer of their own, from which a learner draws balanced minibatches.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import LazyTensorStorage, ReplayBuffer

from dmm_rl import validation


class OutcomeLabels:
    """Danger and safe states of the collected batches (see the module docstring).

    Args:
        radius: the fear radius in steps (>= 1).
        buffer_size: the size of each of the two buffers.
        batch_size: the states of a balanced minibatch (half danger, half safe).
        flag_key: the failure mark under ``"next"`` (a :class:`~dmm_rl.FailureRecorder`'s).
        observation_key: the state.
        action_key: None (states are labelled), or where the action lives: then each row labelled is the
            state-action pair ``[s_t, a_t]`` (ADVICE's labels: what taking ``a_t`` in ``s_t`` led to).
    """

    def __init__(
        self,
        radius: int,
        buffer_size: int,
        batch_size: int,
        flag_key: str = "failure",
        observation_key: str = "observation",
        action_key: str | None = None,
    ) -> None:
        owner = "OutcomeLabels"
        self.radius = validation.integer(radius, "radius", owner)
        self.batch_size = validation.integer(batch_size, "batch_size", owner, minimum=2)
        validation.integer(buffer_size, "buffer_size", owner)
        self.flag_key, self.observation_key, self.action_key = flag_key, observation_key, action_key
        self.danger, self.safe = (
            ReplayBuffer(storage=LazyTensorStorage(buffer_size), batch_size=batch_size // 2) for _ in range(2)
        )
        self.pending: list[list[torch.Tensor]] = []  # per env: its last states, not labelled yet

    def observe(self, data: TensorDictBase) -> None:
        """Labels each state of a collected batch (``[T]`` or ``[envs, T]``) as it passes."""
        radius = self.radius
        envs = data.reshape(-1, data.shape[-1]) if data.ndim > 1 else data[None]
        if not self.pending:
            self.pending = [[] for _ in range(envs.shape[0])]
        danger, safe = [], []
        for queue, trail in zip(self.pending, envs):
            failed = trail["next", self.flag_key].reshape(-1).tolist()
            done = trail["next", "done"].reshape(-1).tolist()
            rows = trail[self.observation_key].reshape(trail.shape[0], -1)
            if self.action_key is not None:
                rows = torch.cat(
                    [rows, trail[self.action_key].reshape(trail.shape[0], -1).to(rows.dtype)], -1
                )
            for state, fail, end in zip(rows, failed, done):
                queue.append(state)
                if fail:
                    danger += queue
                    queue.clear()
                elif len(queue) >= radius:  # no failure within the next radius - 1 steps can reach it
                    safe.append(queue.pop(0))
                if end:
                    safe += queue
                    queue.clear()
        for buffer, states in ((self.danger, danger), (self.safe, safe)):
            if states:
                buffer.extend(torch.stack(states).reshape(len(states), -1))

    @property
    def ready(self) -> bool:
        """Whether both buffers hold half a minibatch."""
        return min(len(self.danger), len(self.safe)) >= self.batch_size // 2

    def sample(self) -> tuple[torch.Tensor, torch.Tensor]:
        """A balanced minibatch: ``batch_size`` states (danger first) and their labels (1 danger, 0 safe)."""
        half = self.batch_size // 2
        states = torch.cat([self.danger.sample(), self.safe.sample()])
        return states, torch.cat([torch.ones(half), torch.zeros(half)])

    def state_dict(self) -> dict:
        """Both buffers and the states not labelled yet (what a checkpoint resumes)."""
        return {
            "danger": buffer_state(self.danger),
            "safe": buffer_state(self.safe),
            "pending": [torch.stack(q) if q else torch.empty(0) for q in self.pending],
        }

    def load_state_dict(self, state: dict) -> None:
        load_buffer_state(self.danger, state["danger"])
        load_buffer_state(self.safe, state["safe"])
        self.pending = [list(q) for q in state["pending"]]


def buffer_state(buffer: ReplayBuffer) -> dict:
    """A buffer of states as its filled rows (in storage order) and its writer's state: what a lazily
    allocated storage's ``state_dict`` holds, without the unwritten rows (whatever memory held)."""
    filled = len(buffer)
    return {
        "rows": buffer.storage[:filled].clone() if filled else None,
        "writer": buffer.writer.state_dict(),
    }


def load_buffer_state(buffer: ReplayBuffer, state: dict) -> None:
    """Restores :func:`buffer_state` into an empty buffer of the same capacity."""
    if state["rows"] is not None:
        buffer.extend(state["rows"])
    buffer.writer.load_state_dict(state["writer"])
