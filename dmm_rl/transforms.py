"""TorchRL transforms around a shared :class:`~dmm_rl.FailureMemory`.

The data path is one-directional: :class:`FailureRecorder` writes failures into the memory, the memory holds
them, :class:`DMMReward` reads them to penalise rewards (eq. 2 of the paper: ``R' = R - lam * P(s, a)``).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite, Unbounded
from torchrl.envs import EnvBase
from torchrl.envs.transforms import Compose, Transform

from dmm_rl.greedy import first_max
from dmm_rl.memory import FailureMemory

Predicate = Callable[[TensorDictBase], torch.Tensor]


# -- failure predicates: transition tensordict (time-t keys plus "next") -> bool mask of its batch shape ----
def terminated_not_truncated(transition: TensorDictBase) -> torch.Tensor:
    """A failure is an episode that ended by termination, not by a time limit (the default predicate)."""
    nxt = transition.get("next")
    terminated = nxt.get("terminated")
    truncated = nxt.get("truncated", None)
    return terminated & ~truncated if truncated is not None else terminated


def reward_below(threshold: float, reward_key: NestedKey = ("next", "reward")) -> Predicate:
    """A predicate that marks the transitions whose reward is below ``threshold`` as failures."""

    def predicate(transition: TensorDictBase) -> torch.Tensor:
        return transition.get(reward_key) < threshold

    predicate.__name__ = f"reward_below({threshold:g})"
    return predicate


# -- transforms ---------------------------------------------------------------------------------------------
class FailureRecorder(Transform):
    """Adds ``(s_t, a_t)`` of every transition that ``predicate`` marks as a failure to ``memory``.

    It is an env transform because a failure is an env event: it sees each transition once, at collection
    time, before the transition is used anywhere, for every sub-env of a batched env, and also in plain
    ``env.rollout()`` with no buffer or collector. Put it outside worker processes
    (``TransformedEnv(ParallelEnv(...), recorder)``) so the memory lives in the learner's process.

    Args:
        memory: the memory to write (shared by reference with the :class:`DMMReward` that reads it).
        predicate: ``transition -> bool mask`` over the transition tensordict (time-t keys plus ``"next"``);
            default :func:`terminated_not_truncated`. :func:`reward_below` or any callable also works.
        observation_key: key of the state ``s_t``.
        action_key: key of the action ``a_t`` (its encoding: one-hot for discrete actions).
        steps_before: how many steps of the trajectory to record at each failure: 1 (the failing step
            only, the paper's) or ``k`` for the failing step and the ``k - 1`` before it in the same
            episode, the step ``j`` steps before the failure with weight ``decay ** j`` (so a state that led
            to a failure a few steps later is penalised too, less). Needs the env: it follows each
            sub-env's trajectory (the last ``k`` steps are not checkpointed).
        decay: the weight's discount per step back, in (0, 1].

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
        if isinstance(steps_before, bool) or not isinstance(steps_before, int) or steps_before < 1:
            raise ValueError(f"FailureRecorder: steps_before must be an int >= 1, got {steps_before!r}.")
        if isinstance(decay, bool) or not isinstance(decay, (int, float)) or not 0 < decay <= 1:
            raise ValueError(f"FailureRecorder: decay must be a number in (0, 1], got {decay!r}.")
        super().__init__(in_keys=[observation_key, action_key], out_keys=[])
        self.memory = memory
        self.predicate = predicate or terminated_not_truncated
        self.observation_key = observation_key
        self.action_key = action_key
        self.steps_before = steps_before
        self.decay = float(decay)
        self._history: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None  # states, actions, len

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        transition = tensordict.copy().set("next", next_tensordict)
        if self.steps_before == 1:
            self.record(transition)
        else:
            self._record_with_history(transition)
        return next_tensordict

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
        failed = self._failed(transition)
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

    def _failed(self, transition: TensorDictBase) -> torch.Tensor:
        failed = self.predicate(transition)
        failed = failed.reshape(transition.batch_size) if failed.numel() == transition.numel() else failed
        if failed.shape != transition.batch_size or failed.dtype != torch.bool:
            raise ValueError(
                f"FailureRecorder: predicate {getattr(self.predicate, '__name__', self.predicate)} must "
                f"return "
                f"a bool mask of the batch shape {tuple(transition.batch_size)}, got "
                f"{failed.dtype} of shape {tuple(failed.shape)}."
            )
        return failed

    def record(self, transition: TensorDictBase) -> int:
        """Adds the failures of a transition tensordict (any batch shape; the failing steps themselves, also
        with ``steps_before > 1``, which needs the env's trajectory); returns how many it added."""
        failed = self._failed(transition)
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


SHAPINGS = ("penalty", "contrastive", "potential")
# Where a DMMReward in a replay buffer keeps each transition's partial penalties (written at extend).
CACHE_KEY = "dmm_cache"


class DMMReward(Transform):
    """Shapes the reward with the failure memory; by default ``reward' = reward - lam * P(s_t, a_t)`` (eq. 2).

    ``shaping`` picks the form (all read the same memory; ``P`` is the memory's aggregate and kernel):

    * ``"penalty"``, the paper's eq. 2: ``reward - lam * P(s_t, a_t)``. With the paper's unnormalised
      ``"sum"`` the penalty grows with the number of failures and, once it exceeds the per-step reward, makes
      ending episodes early pay; a bounded aggregate (``"max"``, ``"noisy_or"``) with ``lam`` below the
      smallest per-step reward keeps every shaped reward positive.
    * ``"contrastive"``: ``reward - lam * (P(s_t, a_t) - min_a P(s_t, a))`` for one-hot discrete actions: only
      the choice among the actions of a state is steered, not the value of being in it (a state where every
      action failed alike costs nothing extra).
    * ``"potential"``: potential-based shaping (Ng, Harada & Russell, ICML 1999),
      ``reward + gamma * Phi(s_t+1) - Phi(s_t)`` with ``Phi(s) = -lam * max_a P(s, a)`` (how close ``s`` lies
      to a recorded failure, for one-hot discrete actions). Over an episode the shaping telescopes to
      ``gamma^T Phi(s_T) - Phi(s_0)``, so the optimal policy is unchanged and, as ``Phi <= 0``, ending an
      episode early can only cost. ``Phi`` is taken at ``s_T`` as observed, also at a terminal step.

    The env's own reward is kept under ``env_reward_key`` for logging. The same class works in two places:

    * in a ``TransformedEnv``: the shaping is computed at collection time, from the memory as it is then;
    * appended to a replay buffer: it is recomputed at sample time from the memory as it is now, so a
      transition stored before a failure was recorded is shaped by the current failure set. The base reward
      is ``("next", env_reward_key)`` when the transition has one, so it is never shaped twice. Where the
      memory is large enough to be indexed, ``extend`` stores each transition's partial penalties under
      ``"dmm_cache"`` and sampling adds only the failures recorded since
      (:meth:`FailureMemory.penalty_from`: the same result within the indexed tolerance, a fraction of the
      work); elsewhere sampling computes them afresh.

    Args:
        memory: the memory to read (shared by reference with the :class:`FailureRecorder` that writes it;
            ``clone()`` of this transform keeps sharing it).
        lam: the penalty weight lambda (>= 0).
        shaping: ``"penalty"`` (default), ``"contrastive"`` or ``"potential"`` (above).
        gamma: the discount of the potential-based form (the learner's; only used by ``"potential"``).
        observation_key, action_key, reward_key: where ``s_t``, ``a_t`` and the reward live (``s_t+1`` is
            ``observation_key`` under ``"next"``).
        env_reward_key: where the unshaped reward is kept.

    Examples:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> from dmm_rl import DMMReward, FailureMemory
        >>> memory = FailureMemory(state_dim=4, action_dim=2, sigma=0.5, aggregate="max")
        >>> env = TransformedEnv(GymEnv("CartPole-v1"), DMMReward(memory, lam=0.5))
        >>> data = env.rollout(5)
        >>> sorted(k for k in data["next"].keys() if "reward" in k)
        ['env_reward', 'reward']
    """

    def __init__(
        self,
        memory: FailureMemory,
        lam: float = 1.0,
        *,
        shaping: str = "penalty",
        gamma: float = 0.99,
        observation_key: NestedKey = "observation",
        action_key: NestedKey = "action",
        reward_key: NestedKey = "reward",
        env_reward_key: NestedKey = "env_reward",
    ) -> None:
        if not isinstance(memory, FailureMemory):
            raise TypeError(f"DMMReward: memory must be a FailureMemory, got {type(memory).__name__}.")
        if isinstance(lam, bool) or not isinstance(lam, (int, float)) or not math.isfinite(lam) or lam < 0:
            raise ValueError(f"DMMReward: lam must be a finite number >= 0, got {lam!r}.")
        if shaping not in SHAPINGS:
            raise ValueError(f"DMMReward: shaping must be one of {SHAPINGS}, got {shaping!r}.")
        if isinstance(gamma, bool) or not isinstance(gamma, (int, float)) or not 0 < gamma <= 1:
            raise ValueError(f"DMMReward: gamma must be a number in (0, 1], got {gamma!r}.")
        super().__init__(in_keys=[reward_key], out_keys=[reward_key])
        self.memory = memory
        self.register_buffer("lam", torch.tensor(float(lam)))
        self.shaping = shaping
        self.gamma = float(gamma)
        self.observation_key = observation_key
        self.action_key = action_key
        self.reward_key = reward_key
        self.env_reward_key = env_reward_key

    def shaped(
        self,
        states: torch.Tensor,
        actions: torch.Tensor,
        reward: torch.Tensor,
        next_states: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The shaped reward of a batch of transitions (any leading batch shape; ``next_states`` is needed by
        the ``"potential"`` form only)."""
        return self._shaped(states, actions, reward, next_states, cache=None)

    def _shaped(self, states, actions, reward, next_states, cache: TensorDictBase | None) -> torch.Tensor:
        batch = reward.shape[: states.ndim - 1]
        states_q, actions_q, n = self._queries(states, actions, next_states, batch)
        flat_actions = actions.reshape(batch.numel(), -1)
        if cache is None:
            if actions_q is None:
                p = self.memory.penalty_all_actions(states_q)
            else:
                p = self.memory.penalty(states_q, actions_q[:, 0])[:, None]
        else:  # [*batch, n, K] partials, [*batch, 2] stamps -> the query rows' (n blocks of the batch)
            partial = cache.get("partial").reshape(batch.numel(), n, -1).transpose(0, 1).flatten(0, 1)
            stamp = cache.get("stamp").reshape(batch.numel(), 2).repeat(n, 1)
            p = self.memory.penalty_from(states_q, actions_q, partial, stamp)
        term = self._term(p, flat_actions)
        return reward + term.to(reward.dtype).reshape(batch + (1,) * (reward.ndim - len(batch)))

    def _queries(
        self, states: torch.Tensor, actions: torch.Tensor, next_states: torch.Tensor | None, batch: torch.Size
    ) -> tuple[torch.Tensor, torch.Tensor | None, int]:
        """What the shaping asks the memory, ``n`` blocks of the flattened batch: states ``[n B, state_dim]``
        and actions ``[n B, 1, action_dim]`` (None: every discrete action)."""
        states = states.reshape(batch.numel(), -1)
        if self.shaping == "potential":
            if next_states is None:
                raise ValueError("DMMReward: the 'potential' shaping needs the next states.")
            return torch.cat([states, next_states.reshape(batch.numel(), -1)]), None, 2
        if self.shaping == "contrastive":
            return states, None, 1
        return states, actions.reshape(batch.numel(), 1, -1), 1

    def _term(self, p: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """The shaping term of each transition from the memory's answers ``p`` to :meth:`_queries`."""
        if self.shaping == "potential":
            phi, next_phi = (-self.lam * p.amax(-1)).chunk(2)
            return self.gamma * next_phi - phi
        if self.shaping == "contrastive":
            chosen = _one_hot_index(actions, self.memory.action_dim)
            return -self.lam * (p.gather(1, chosen[:, None])[:, 0] - p.amin(-1))
        return -self.lam * p[:, 0]

    # in an env: time-t state and action, time-t+1 reward
    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        reward = next_tensordict.get(self.reward_key)
        next_tensordict.set(self.env_reward_key, reward)
        states, actions = tensordict.get(self.observation_key), tensordict.get(self.action_key)
        next_states = next_tensordict.get(self.observation_key) if self.shaping == "potential" else None
        next_tensordict.set(self.reward_key, self.shaped(states, actions, reward, next_states))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        # env_reward is registered like RewardSum's episode_reward: an observation-spec entry, so it needs a
        # value at reset too.
        tensordict_reset.set(self.env_reward_key, self.parent.full_reward_spec[self.reward_key].zero())
        return tensordict_reset

    # in a replay buffer: the whole transition, reward under "next"
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        nxt = tensordict.get("next")
        reward = nxt.get(self.env_reward_key, None)
        if reward is None:
            reward = nxt.get(self.reward_key)
            nxt.set(self.env_reward_key, reward)
        states, actions = tensordict.get(self.observation_key), tensordict.get(self.action_key)
        next_states = nxt.get(self.observation_key) if self.shaping == "potential" else None
        cache = tensordict.get(CACHE_KEY, None)
        nxt.set(self.reward_key, self._shaped(states, actions, reward, next_states, cache))
        return tensordict

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        """At a replay buffer's ``extend``: stores the memory's partial penalties of each transition under
        ``CACHE_KEY``, so that sampling adds only the failures recorded since
        (:meth:`FailureMemory.penalty_partial`; where the memory takes its dense path nothing is computed
        and sampling computes the penalty afresh). In an env it does nothing."""
        if self._in_env() or "next" not in tensordict.keys():
            return tensordict
        batch = tensordict.batch_size
        states, actions = tensordict.get(self.observation_key), tensordict.get(self.action_key)
        next_states = tensordict.get(("next", self.observation_key)) if self.shaping == "potential" else None
        states_q, actions_q, n = self._queries(states, actions, next_states, batch)
        partial, stamp = self.memory.penalty_partial(states_q, actions_q)
        partial = partial.reshape(n, batch.numel(), -1).transpose(0, 1).reshape(*batch, n, -1)
        cache = {"partial": partial, "stamp": stamp[: batch.numel()].reshape(*batch, 2)}
        return tensordict.set(CACHE_KEY, tensordict.empty().update(cache))

    def _in_env(self) -> bool:
        """Whether an env holds this transform (directly or through Composes), not a replay buffer."""
        holder = self
        while True:
            ref = holder.__dict__.get("_container")
            holder = ref() if ref is not None else None
            if not isinstance(holder, Compose):
                return isinstance(holder, EnvBase)

    def transform_output_spec(self, output_spec: Composite) -> Composite:
        output_spec = output_spec.clone()
        reward_spec = output_spec["full_reward_spec", self.reward_key]
        output_spec["full_observation_spec", self.env_reward_key] = reward_spec.clone()
        # The penalty can push a bounded reward below its low bound: the shaped reward is unbounded.
        output_spec["full_reward_spec", self.reward_key] = Unbounded(
            shape=reward_spec.shape, dtype=reward_spec.dtype, device=reward_spec.device
        )
        return output_spec


def _one_hot_index(actions: torch.Tensor, n: int) -> torch.Tensor:
    """The index of each one-hot action row ``[B, n]``: its first 1 (:func:`dmm_rl.greedy.first_max`, the
    action a OneHot env executes; TorchRL's own ``QValueModule`` marks every tied maximum, so a row from a
    user's pipeline can hold two 1s); a clear error for any other encoding."""
    if actions.shape[-1] != n or not ((actions == 0) | (actions == 1)).all() or not actions.any(-1).all():
        raise ValueError(f"DMMReward: 'contrastive' needs one-hot actions of {n}; got other rows.")
    return first_max(actions)
