"""FailureShield: the failure memory as a shield, writing TorchRL's ``action_mask`` from ``P(s, a)``.

The nonparametric counterpart of Dalal et al.'s safety layer and of Recovery RL's ``Q_risk`` filter: an
action whose ``(s, a)`` lies near recorded failures is masked, so that TorchRL's own
``QValueActor(..., action_mask_key=...)`` and ``EGreedyModule(..., action_mask_key=...)`` (and the
``ActionMask`` transform, for a collector's random frames) keep the greedy and the exploratory action out of
it, from the first repeat on.

Two rules keep it from doing harm and from a closed world:

* **Refuse only what is clearly worse.** Action ``a`` is refused in ``s`` only where ``P(s, a) > threshold``
  *and* ``P(s, a) > min_a' P(s, a') + margin``: the least penalised action is always allowed, and where
  every action is near a failure (a state that is lost whatever the agent does, as CartPole's last steps)
  none is refused.
* **The world can contradict the memory.** A refused action is left allowed with probability ``probe`` at
  each step of a collection (never in a greedy evaluation); when a refused action is taken and the step does
  not fail, the failure points behind the refusal (``w_i k_i(s, a) > threshold / 2``) have their weight
  multiplied by ``weaken``: the memory learns where it was wrong. That is a transform of its own,
  :class:`~dmm_rl.transforms.ShieldWeakening` (:mod:`dmm_rl.transforms.weakening`), which a learning shield
  (``learn=True``, the default) builds and runs at each step before it writes the next mask.

It writes the mask (``mask_key``, in the observation spec; ANDed with a mask the env already has) and the
refusals before the probes (``refused_key``: the data's record of what the memory refused, for a shield in
a replay buffer).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Binary, Composite
from torchrl.envs.utils import ExplorationType, exploration_type

from dmm_rl import validation
from dmm_rl.memory import FailureMemory
from dmm_rl.penalty import ActionSpace, FailurePenalty
from dmm_rl.transforms.placement import Placed
from dmm_rl.transforms.predicates import Predicate, terminated_not_truncated
from dmm_rl.transforms.shaped import under_next
from dmm_rl.transforms.weakening import ShieldWeakening


class FailureShield(Placed):
    """Masks the actions that the failure memory says are clearly worse than another (see the module
    docstring for the rule, the probes and the weakening). With ``learn=True`` (the default) it holds a
    :class:`~dmm_rl.transforms.ShieldWeakening` (:attr:`weakening`) and runs it at each step before writing
    the next state's mask, so that the mask reads the memory as the world just corrected it; with
    ``learn=False`` it only reads the memory (no probes, no weakening).

    Where it can sit: in an env after a :class:`~dmm_rl.FailureRecorder` (whose failure mark it reads), also
    in ``SerialEnv``/``ParallelEnv`` and collector workers once the memory is shared
    (:meth:`FailureMemory.share_memory`); in a greedy evaluation env with ``learn=False``; or appended to a
    replay buffer, where it weakens from the data at ``extend`` (the transitions' ``refused_key``, written by
    shields on other machines with ``learn=False``). Discrete (one-hot) actions only.

    Args:
        memory: the failure memory it reads (and weakens).
        threshold: ``P`` above which an action may be refused (in [0, 1] for a bounded aggregate).
        margin: how much more than the least penalised action's ``P`` a refused action must have (>= 0).
        probe: the probability that a refused action is left allowed at a step of a collection, in [0, 1].
        weaken: the factor a contradicted failure point's weight is multiplied by, in (0, 1]; 1: never.
        learn: whether refusals are probed and a contradiction weakens the memory here (False in an eval env
            or a remote worker): builds the :class:`~dmm_rl.transforms.ShieldWeakening` it runs.
        predicate: what a failure is, where no recorder's mark (``failure_key``) precedes it.
        observation_key, action_key: where ``s`` and the one-hot action live.
        mask_key: the action mask TorchRL's modules read; refused_key: the refusals before the probes.
        failure_key: a recorder's failure mark under ``"next"``.

    Examples:
        >>> import torch
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> from dmm_rl import FailureMemory, FailureShield
        >>> memory = FailureMemory(state_dim=4, action_dim=2, sigma=0.5, aggregate="max")
        >>> memory.add(torch.zeros(1, 4), torch.tensor([[1.0, 0.0]]))  # action 0 failed at s = 0
        >>> env = TransformedEnv(GymEnv("CartPole-v1"), FailureShield(memory))
        >>> shield = env.transform
        >>> shield.mask(torch.zeros(1, 4)).tolist()  # at s = 0, action 0 is refused
        [[False, True]]
    """

    def __init__(
        self,
        memory: FailureMemory,
        threshold: float = 0.5,
        margin: float = 0.25,
        *,
        probe: float = 0.0,
        weaken: float = 0.5,
        learn: bool = True,
        predicate: Predicate | None = None,
        observation_key: NestedKey = "observation",
        action_key: NestedKey = "action",
        mask_key: NestedKey = "action_mask",
        refused_key: NestedKey = "refused",
        failure_key: NestedKey = "failure",
    ) -> None:
        if not isinstance(memory, FailureMemory):
            raise TypeError(f"FailureShield: memory must be a FailureMemory, got {type(memory).__name__}.")
        owner = "FailureShield"
        self.threshold = validation.number(threshold, "threshold", owner, ge=0)
        self.margin = validation.number(margin, "margin", owner, ge=0)
        self.probe = validation.number(probe, "probe", owner, ge=0, le=1)
        self.weaken = validation.number(weaken, "weaken", owner, gt=0, le=1)
        if predicate is not None and not callable(predicate):
            raise TypeError(f"FailureShield: predicate must be callable, got {predicate!r}.")
        if memory.kernel != "gaussian" and learn and self.weaken < 1:
            raise ValueError(
                "FailureShield: the donut kernel takes no weights, so it cannot weaken: give learn=False or "
                "weaken=1."
            )
        self.learn = bool(learn)
        # the weakening: learning, and a factor that changes a weight (weaken=1 never does)
        weakening = None
        if self.learn and self.weaken < 1:
            weakening = ShieldWeakening(
                memory,
                self.threshold,
                weaken=self.weaken,
                predicate=predicate,
                observation_key=observation_key,
                action_key=action_key,
                refused_key=refused_key,
                failure_key=failure_key,
            )
        # keys of the transition: the state it masks and the env's own mask, where it has one (under "next"
        # at a step; a reset's output is the first such state), and what the weakening reads
        reads = [under_next(observation_key), under_next(mask_key)]
        if weakening is not None:
            reads += [k for k in weakening.in_keys if k not in reads]
        super().__init__(in_keys=reads, out_keys=[under_next(mask_key), under_next(refused_key)])
        self.memory = memory
        self.weakening = weakening
        self.penalty = FailurePenalty(memory, ActionSpace(True, memory.action_dim))
        self.predicate = predicate or terminated_not_truncated
        self.observation_key, self.action_key = observation_key, action_key
        self.mask_key, self.refused_key, self.failure_key = mask_key, refused_key, failure_key

    @property
    def weakened(self) -> int:
        """Failure points weakened by this shield's weakening (in this process)."""
        return 0 if self.weakening is None else self.weakening.weakened

    # -- the rule -------------------------------------------------------------------------------------
    def refused(self, states: torch.Tensor) -> torch.Tensor:
        """The actions the memory refuses ``[B, n]`` (bool) for states ``[B, state_dim]``: ``P > threshold``
        and ``P > min_a P + margin``; never every action of a state."""
        p = self.penalty.every_action(states)
        return (p > self.threshold) & (p > p.amin(-1, keepdim=True) + self.margin)

    def mask(self, states: torch.Tensor) -> torch.Tensor:
        """The allowed actions ``[B, n]`` (bool): the ones :meth:`refused` does not refuse."""
        return ~self.refused(states)

    def _write(self, out: TensorDictBase) -> TensorDictBase:
        """Writes the mask and the refusals of ``out``'s observations (any batch shape)."""
        states = out.get(self.observation_key)
        batch = states.shape[:-1]
        refused = self.refused(states.reshape(-1, states.shape[-1])).reshape(*batch, -1)
        allowed = ~refused
        if exploration_type() in (ExplorationType.RANDOM, None) and self.probe > 0 and self.learn:
            allowed = allowed | (refused & (torch.rand(refused.shape, device=refused.device) < self.probe))
        existing = out.get(self.mask_key, None)
        if existing is not None:  # the env's own mask: both must allow; never nothing
            both = allowed & existing.bool()
            allowed = torch.where(both.any(-1, keepdim=True), both, existing.bool())
        out.set(self.mask_key, allowed)
        out.set(self.refused_key, refused)
        return out

    # -- in an env ------------------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._write(tensordict_reset)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self.weakening is not None:  # the world's correction first, then the next state's mask
            self.weakening._step(tensordict, next_tensordict)
        return self._write(next_tensordict)

    def transform_output_spec(self, output_spec: Composite) -> Composite:
        # the whole spec change: the mask and the refusals, observation entries (TorchRL's default would read
        # out_keys as keys of the step's output, without "next")
        output_spec = output_spec.clone()
        output_spec["full_observation_spec"] = self.transform_observation_spec(
            output_spec["full_observation_spec"]
        )
        return output_spec

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        n = self.memory.action_dim
        action_spec = self.parent.full_action_spec[self.action_key]
        space = ActionSpace.of(action_spec)  # refuses an index (Categorical) action
        if not space.discrete or space.size != n:
            raise ValueError(
                f"FailureShield: needs one-hot actions of {n} (the memory's action_dim); the env's action "
                f"spec is {type(action_spec).__name__} of shape {tuple(action_spec.shape)} (continuous "
                "actions are not shielded)."
            )
        action_shape = action_spec.shape
        spec = Binary(n=n, shape=action_shape, dtype=torch.bool, device=observation_spec.device)
        observation_spec[self.mask_key] = spec
        observation_spec[self.refused_key] = spec.clone()
        return observation_spec

    # -- in a replay buffer: learn from the data ------------------------------------------------------
    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        """At a replay buffer's ``extend``: weakens from the stored transitions' refusals (once each); a
        read-only shield (``learn=False``) does nothing there."""
        if self.in_replay_buffer and self.weakening is not None:
            self.weakening.contradicted(tensordict)
        return tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """In a replay buffer (a sample) it does nothing: the stored transitions were read at ``extend``."""
        return tensordict


class RateShield(FailureShield):
    """A :class:`FailureShield` whose rule reads the failures near ``(s, a)`` against the visits there: the
    estimated failure rate

        ``rate(s, a) = (F(s, a) + prior * r0) / (V(s, a) + prior)``,

    ``F`` the memory's kernel sum over its failures (its aggregate ``"sum"``), ``V`` the same kernel's sum
    over ``visits`` (every ``(s, a)`` of a collection, which this shield adds at each step when it learns),
    ``r0`` the failures per visit so far, which an untried action gets (it is not forced as safe), ``prior``
    how many visits that guess weighs. An action is refused where ``rate > threshold`` and ``rate > min_a'
    rate + margin`` (the do-no-harm rule on rates): one crash in a neighbourhood visited a thousand times
    without one refuses nothing there, ten crashes in ten visits do. The visits contradict the failures as
    the weakening did, so it weakens nothing.

    Args:
        memory: the failures (``aggregate="sum"``; a recorder writes them).
        visits: the visits, of the same kernel (``sigma``, ``state_scale``, dims; ``aggregate="sum"``).
        threshold, margin, probe, learn, predicate, keys: as :class:`FailureShield`'s.
        prior: the pseudo-visits at the base rate ``r0`` (> 0).

    Examples:
        >>> import torch
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> from dmm_rl import FailureMemory
        >>> from dmm_rl.transforms import RateShield
        >>> memory, visits = (FailureMemory(4, 2, sigma=0.5, aggregate="sum") for _ in range(2))
        >>> left = torch.tensor([[1.0, 0.0]])
        >>> memory.add(torch.zeros(1, 4), left)  # one failure of action 0 at s = 0 ...
        >>> visits.add(torch.zeros(1, 4), left)  # ... in its only visit there
        >>> shield = RateShield(memory, visits, threshold=0.4, margin=0.2)
        >>> shield.mask(torch.zeros(1, 4)).tolist()  # its rate: (1 + r0) / (1 + 1) = 1; action 1: r0 = 1 ...
        [[True, True]]
        >>> visits.add(torch.zeros(9, 4), torch.tensor([[0.0, 1.0]]).expand(9, 2))  # action 1: 9 safe visits
        >>> shield.mask(torch.zeros(1, 4)).tolist()  # now 1 failure in 10 visits: r0 = 0.1, action 0 refused
        [[False, True]]
    """

    def __init__(
        self,
        memory: FailureMemory,
        visits: FailureMemory,
        threshold: float = 0.5,
        margin: float = 0.25,
        *,
        prior: float = 1.0,
        probe: float = 0.0,
        learn: bool = True,
        predicate: Predicate | None = None,
        **keys,
    ) -> None:
        super().__init__(
            memory, threshold, margin, probe=probe, weaken=1.0, learn=learn, predicate=predicate, **keys
        )
        if not isinstance(visits, FailureMemory):
            raise TypeError(f"RateShield: visits must be a FailureMemory, got {type(visits).__name__}.")
        for name, m in (("memory", memory), ("visits", visits)):
            if m.aggregate != "sum":
                raise ValueError(
                    f"RateShield: {name} counts points near (s, a): its aggregate must be 'sum'."
                )
        same = (
            visits.state_dim == memory.state_dim
            and visits.action_dim == memory.action_dim
            and float(visits.sigma) == float(memory.sigma)
            and torch.equal(visits.state_scale, memory.state_scale)
        )
        if not same:
            raise ValueError("RateShield: visits must have the memory's dims, sigma and state_scale.")
        if memory.metric is not None or visits.metric is not None:
            raise ValueError(
                "RateShield: the failures and the visits must be counted in one space; a memory with a "
                "learned metric is not supported here (use FailureShield)."
            )
        self.visits = visits
        if self.learn:  # each step's (s, a) is a visit
            self.in_keys = [*self.in_keys, self.observation_key, self.action_key]
        self.visit_penalty = FailurePenalty(visits, ActionSpace(True, visits.action_dim))
        self.prior = validation.number(prior, "prior", "RateShield", gt=0)

    def base_rate(self) -> float:
        """The failures per visit so far (1 before any visit): what an untried action is guessed at."""
        visited = len(self.visits)
        if visited == 0:
            return 1.0
        failures = float(self.memory.weights[: len(self.memory)].sum())
        return min(1.0, failures / visited)

    def rates(self, states: torch.Tensor) -> torch.Tensor:
        """The estimated failure rate of every action of each state ``[B, state_dim] -> [B, n]``."""
        failures = self.penalty.every_action(states)
        visits = self.visit_penalty.every_action(states)
        return (failures + self.prior * self.base_rate()) / (visits + self.prior)

    def refused(self, states: torch.Tensor) -> torch.Tensor:
        """``rate > threshold`` and ``rate > min_a rate + margin``; never every action of a state."""
        rate = self.rates(states)
        return (rate > self.threshold) & (rate > rate.amin(-1, keepdim=True) + self.margin)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self.learn:  # this step's (s, a) is a visit, failed or not
            states = tensordict.get(self.observation_key)
            actions = tensordict.get(self.action_key)
            self.visits.add(
                states.reshape(-1, states.shape[-1]), actions.reshape(-1, actions.shape[-1]).to(states.dtype)
            )
        return super()._step(tensordict, next_tensordict)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.in_replay_buffer:
            raise ValueError(
                "RateShield counts the visits as they are collected: put it in the env (a ParallelEnv's "
                "workers with shared memories), not in a replay buffer."
            )
        return tensordict
