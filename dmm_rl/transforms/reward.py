"""DMMReward: the reward transform that reads a FailureMemory (eq. 2: ``R' = R - lam * P(s_t, a_t)``)."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite, TensorSpec, Unbounded
from torchrl.envs.transforms import Transform

from dmm_rl import validation
from dmm_rl.memory import FailureMemory
from dmm_rl.penalty import TAKEN, ActionSpace, FailurePenalty
from dmm_rl.transforms import replay_cache
from dmm_rl.transforms.replay_cache import CACHE_KEY
from dmm_rl.transforms.shaping import SHAPINGS, make_shaping


class DMMReward(Transform):
    """Shapes the reward with the failure memory; by default ``reward - lam * P(s_t, a_t)`` (eq. 2).

    ``shaping`` picks the form (:mod:`dmm_rl.transforms.shaping`): ``"penalty"`` (the paper's; with its
    unnormalised ``"sum"`` the penalty grows with the failures and can make ending early pay, a bounded
    aggregate with ``lam`` below the per-step reward cannot), ``"contrastive"``, ``"potential"`` or ``"cost"``
    (``reward - lam * c``, ``c`` the transition's own failure mark under ``("next", failure_key)``, written
    by a :class:`~dmm_rl.FailureRecorder`: no kernel, the memory is not read). The env's own reward is kept
    under ``env_reward_key``. It works in two places:

    * in a ``TransformedEnv``: shaped at collection time, from the memory as it is then;
    * appended to a replay buffer: shaped at sample time from the memory as it is now, from the env's reward
      (never twice), with each transition's partial penalties kept at ``extend`` where that pays
      (:mod:`dmm_rl.transforms.replay_cache`).

    It reads ``observation_key`` and ``action_key`` (time t) and the reward, and writes the reward and
    ``env_reward_key`` (``in_keys`` / ``out_keys``); the penalty comes from a
    :class:`~dmm_rl.penalty.FailurePenalty` over the env's action space, read once from the parent env's
    action spec, or from ``action_spec`` (which a buffer's ``"contrastive"`` and ``"potential"`` forms need:
    every action, the max over actions).

    Args:
        memory: the memory to read (shared by reference with the recorder; ``clone()`` keeps sharing it); None
            for the ``"cost"`` form, which reads none.
        lam: the penalty weight lambda (>= 0).
        shaping: ``"penalty"`` (default), ``"contrastive"``, ``"potential"`` or ``"cost"``.
        gamma: the learner's discount, for ``"potential"`` only.
        action_spec: the env's action spec (default: the parent env's, in a ``TransformedEnv``).
        observation_key, action_key, reward_key: where ``s_t``, ``a_t`` and the reward live.
        env_reward_key: where the unshaped reward is kept.
        failure_key: the failure mark under ``"next"`` that the ``"cost"`` form reads.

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
        memory: FailureMemory | None,
        lam: float = 1.0,
        *,
        shaping: str = "penalty",
        gamma: float = 0.99,
        action_spec: TensorSpec | None = None,
        observation_key: NestedKey = "observation",
        action_key: NestedKey = "action",
        reward_key: NestedKey = "reward",
        env_reward_key: NestedKey = "env_reward",
        failure_key: NestedKey = "failure",
    ) -> None:
        validation.one_of(shaping, "shaping", "DMMReward", SHAPINGS)
        if not isinstance(memory, FailureMemory) and not (memory is None and shaping == "cost"):
            raise TypeError(
                f"DMMReward: memory must be a FailureMemory (None only for the 'cost' form, which reads no "
                f"memory), got {type(memory).__name__}."
            )
        lam = validation.number(lam, "lam", "DMMReward", ge=0)
        self.gamma = validation.number(gamma, "gamma", "DMMReward", gt=0, le=1)
        super().__init__(
            in_keys=[observation_key, action_key, reward_key], out_keys=[reward_key, env_reward_key]
        )
        self.memory = memory
        self.register_buffer("lam", torch.tensor(lam))
        self.shaping = shaping
        self.form = make_shaping(shaping, self.gamma)
        self.action_space = None if action_spec is None else ActionSpace.of(action_spec)
        self._penalty: FailurePenalty | None = None
        self.observation_key = observation_key
        self.action_key = action_key
        self.reward_key = reward_key
        self.env_reward_key = env_reward_key
        self.failure_key = failure_key

    def shaped(
        self,
        states: torch.Tensor,
        actions: torch.Tensor,
        reward: torch.Tensor,
        next_states: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The shaped reward of a batch of transitions (any leading batch shape; ``next_states`` is needed by
        the ``"potential"`` form only)."""
        return self._shaped(states, actions, reward, next_states, cached=None)

    @property
    def penalty(self) -> FailurePenalty:
        """The penalty over the env's action space: ``action_spec``'s, else the parent env's (read once),
        else unknown (the taken actions only)."""
        if self._penalty is None:
            space = self.action_space
            if space is None and self.parent is not None:
                space = ActionSpace.of(self.parent.full_action_spec[self.action_key])
            self._penalty = FailurePenalty(self.memory, space)
        return self._penalty

    def _queries(self, states, actions, next_states, batch: torch.Size):
        """The penalty's query of a batch: states ``[n B, state_dim]``, the taken actions (or None), what is
        asked of them, and ``n``."""
        flat = batch.numel()
        next_flat = None if next_states is None else next_states.reshape(flat, -1)
        states_q, n = self.form.queries(states.reshape(flat, -1), next_flat)
        kind = self.form.ask(self.penalty)
        return states_q, actions.reshape(flat, -1) if kind == TAKEN else None, kind, n

    def _shaped(self, states, actions, reward, next_states, cached: TensorDictBase | None) -> torch.Tensor:
        batch = reward.shape[: states.ndim - 1]
        states_q, taken, kind, n = self._queries(states, actions, next_states, batch)
        if cached is not None:
            p = replay_cache.read(cached, self.penalty, states_q, taken, kind, n)
        else:
            p = self.penalty.of(states_q, taken, kind)
        term = self.form.term(p, actions.reshape(batch.numel(), -1), self.lam)
        return reward + term.to(reward.dtype).reshape(batch + (1,) * (reward.ndim - len(batch)))

    def _next_states(self, nxt: TensorDictBase) -> torch.Tensor | None:
        return nxt.get(self.observation_key) if self.form.needs_next_state else None

    # in an env: time-t state and action, time-t+1 reward
    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        reward = next_tensordict.get(self.reward_key)
        next_tensordict.set(self.env_reward_key, reward)
        if self.form.reads_flag:
            next_tensordict.set(self.reward_key, self._cost(next_tensordict, reward))
            return next_tensordict
        states, actions = tensordict.get(self.observation_key), tensordict.get(self.action_key)
        next_tensordict.set(
            self.reward_key, self.shaped(states, actions, reward, self._next_states(next_tensordict))
        )
        return next_tensordict

    def _cost(self, nxt: TensorDictBase, reward: torch.Tensor) -> torch.Tensor:
        """``reward - lam * c`` from the transition's failure mark ``c`` (the ``"cost"`` form)."""
        flag = nxt.get(self.failure_key, None)
        if flag is None:
            raise KeyError(
                f"DMMReward: the 'cost' shaping reads the failure mark ('next', {self.failure_key!r}) that a "
                f"FailureRecorder writes (put one before this transform); keys: {list(nxt.keys())}."
            )
        term = self.form.term(flag.reshape(reward.shape).to(reward.dtype), None, self.lam)
        return reward + term.to(reward.dtype)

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
        if self.form.reads_flag:
            nxt.set(self.reward_key, self._cost(nxt, reward))
            return tensordict
        states, actions = tensordict.get(self.observation_key), tensordict.get(self.action_key)
        cached = tensordict.get(CACHE_KEY, None)
        nxt.set(self.reward_key, self._shaped(states, actions, reward, self._next_states(nxt), cached))
        return tensordict

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        """At a replay buffer's ``extend``: keeps each transition's partial penalties (nothing in an env,
        where ``parent`` is set)."""
        if self.parent is not None or "next" not in tensordict.keys() or self.form.reads_flag:
            return tensordict
        states, actions = tensordict.get(self.observation_key), tensordict.get(self.action_key)
        next_states = tensordict.get(("next", self.observation_key)) if self.form.needs_next_state else None
        states_q, taken, kind, n = self._queries(states, actions, next_states, tensordict.batch_size)
        return replay_cache.store(tensordict, self.penalty, states_q, taken, kind, n)

    def transform_output_spec(self, output_spec: Composite) -> Composite:
        output_spec = output_spec.clone()
        reward_spec = output_spec["full_reward_spec", self.reward_key]
        output_spec["full_observation_spec", self.env_reward_key] = reward_spec.clone()
        # The penalty can push a bounded reward below its low bound: the shaped reward is unbounded.
        output_spec["full_reward_spec", self.reward_key] = Unbounded(
            shape=reward_spec.shape, dtype=reward_spec.dtype, device=reward_spec.device
        )
        return output_spec
