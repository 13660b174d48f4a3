"""The DMM's parts for any algorithm's run: the memory, the recorder in the training env, the reward
transform in the replay buffer (or in the env), the shield on the actions (in the training env, and read-only
in the evaluation env). An algorithm (:mod:`dmm_rl.agents.dqn`,
:mod:`dmm_rl.agents.sac`) builds its own pieces and adds these; with ``config.dmm`` None it is the plain
algorithm.
"""

from __future__ import annotations

import dataclasses

from torchrl.data import ReplayBuffer, TensorSpec
from torchrl.envs import ActionMask, Compose, EnvBase, RewardSum, TransformedEnv

from dmm_rl.agents.keys import make_metric
from dmm_rl.memory import FailureMemory
from dmm_rl.runs.config import DMMConfig, RunConfig, ShieldConfig
from dmm_rl.transforms import (
    CachedReward,
    ContrastiveReward,
    CostReward,
    DMMReward,
    FailureRecorder,
    FailureShield,
    PotentialReward,
    RateShield,
    RunningStateScale,
    ShapedReward,
)


def make_memory(dmm: DMMConfig, env: EnvBase, seed: int = 0) -> FailureMemory:
    """A failure memory sized for ``env``'s observation and action encodings, holding the points of
    ``dmm.initial_memory`` if given (with this config's kernel settings, not the file's); with
    ``dmm.keys``, its learned metric's initial weights seeded by ``seed``."""
    dims = {
        "state_dim": env.observation_spec["observation"].shape[-1],
        "action_dim": env.action_spec.shape[-1],
    }
    kernel = {
        "sigma": dmm.sigma,
        "capacity": dmm.capacity,
        "state_scale": 1.0 if dmm.running_scale and dmm.state_scale is None else dmm.state_scale,
        "aggregate": dmm.aggregate,
        "kernel": dmm.kernel,
    }
    if dmm.keys is not None:
        kernel["metric"] = make_metric(dmm.keys, dims["state_dim"], seed)
    if dmm.initial_memory is not None:
        return FailureMemory.load(dmm.initial_memory, **dims, **kernel)
    return FailureMemory(**dims, **kernel)


def make_visits(dmm: DMMConfig | None, env: EnvBase) -> FailureMemory | None:
    """The visits a rate shield counts the failures against (:class:`~dmm_rl.transforms.RateShield`): a
    memory of the failure memory's kernel, or None for any other run."""
    if dmm is None or dmm.shield is None or dmm.shield.rule != "rate":
        return None
    return make_memory(dataclasses.replace(dmm, initial_memory=None), env)


def make_reward_transform(
    dmm: DMMConfig,
    memory: FailureMemory,
    gamma: float,
    action_spec: TensorSpec,
    *,
    in_buffer: bool = False,
) -> ShapedReward | CachedReward:
    """The reward transform of ``dmm.shaping``: :class:`~dmm_rl.DMMReward` (``"penalty"``),
    :class:`~dmm_rl.transforms.ContrastiveReward`, :class:`~dmm_rl.transforms.PotentialReward` (``gamma``
    the learner's) or :class:`~dmm_rl.transforms.CostReward` (the recorder's mark, no memory);
    ``action_spec`` the env's, for the forms that ask about every action or the max over them. In a replay
    buffer (``in_buffer``) a memory's form keeps its partials: :class:`~dmm_rl.transforms.CachedReward`."""
    if dmm.shaping == "cost":
        return CostReward(dmm.lam)
    if dmm.shaping == "potential":
        reward = PotentialReward(memory, dmm.lam, gamma=gamma, action_spec=action_spec)
    elif dmm.shaping == "contrastive":
        reward = ContrastiveReward(memory, dmm.lam, action_spec=action_spec)
    else:
        reward = DMMReward(memory, dmm.lam, action_spec=action_spec)
    return CachedReward(reward) if in_buffer else reward


def make_training_env(
    base: EnvBase,
    config: RunConfig,
    memory: FailureMemory | None,
    gamma: float,
    visits: FailureMemory | None = None,
) -> TransformedEnv:
    """``base`` with the env return tracked (RewardSum, before any penalty) and, for DQN-DMM, the recorder
    (and the reward transform when the penalty is computed at collection time, and the shield with TorchRL's
    ``ActionMask``, which keeps a collector's random frames inside the mask)."""
    dmm = config.dmm
    transforms = [RewardSum(in_keys=["reward"], out_keys=["episode_reward"])]
    if dmm is not None:
        predicate = dmm.predicate or config.failure
        if dmm.running_scale:  # the metric follows the observations' spread
            transforms.append(RunningStateScale(memory))
        transforms.append(FailureRecorder(memory, predicate, steps_before=dmm.steps_before, decay=dmm.decay))
        if dmm.penalty_at == "collect" and dmm.lam > 0:
            transforms.append(make_reward_transform(dmm, memory, gamma, base.action_spec))
        if dmm.shield is not None:
            transforms += [
                make_shield(dmm.shield, memory, predicate, learn=True, visits=visits),
                ActionMask(),
            ]
    return TransformedEnv(base, Compose(*transforms), auto_unwrap=True)  # one Compose over a transformed base


def failure_marking_env(base: EnvBase, failure, flag_key: str) -> TransformedEnv:
    """``base`` with the env return tracked and the run's failures marked in the data under
    ``("next", flag_key)`` (a :class:`~dmm_rl.FailureRecorder` without a memory): the training env of the
    peers that learn from the failure marks (the safety critic, the Lagrangian agents)."""
    recorder = FailureRecorder(None, failure, flag_key=flag_key)
    return TransformedEnv(
        base,
        Compose(RewardSum(in_keys=["reward"], out_keys=["episode_reward"]), recorder),
        auto_unwrap=True,
    )


def make_shield(
    shield: ShieldConfig,
    memory: FailureMemory,
    predicate,
    learn: bool,
    visits: FailureMemory | None = None,
) -> FailureShield:
    """The :class:`~dmm_rl.FailureShield` of ``shield`` (a :class:`~dmm_rl.transforms.RateShield` over
    ``visits`` for the ``"rate"`` rule): learning and probing in the training env, read-only (no probes, no
    weakening, no visits added) in the evaluation env."""
    probe = shield.probe if learn else 0.0
    if shield.rule == "rate":
        return RateShield(
            memory,
            visits,
            shield.threshold,
            shield.margin,
            prior=shield.prior,
            probe=probe,
            learn=learn,
            predicate=predicate,
        )
    return FailureShield(
        memory,
        shield.threshold,
        shield.margin,
        probe=probe,
        weaken=shield.weaken,
        learn=learn,
        predicate=predicate,
    )


def shielded_eval_env(
    eval_env: EnvBase,
    config: RunConfig,
    memory: FailureMemory | None,
    visits: FailureMemory | None = None,
) -> EnvBase:
    """The evaluation env with the read-only shield when the run has one (the deployed policy acts under
    it)."""
    dmm = config.dmm
    if dmm is None or dmm.shield is None:
        return eval_env
    shield = make_shield(dmm.shield, memory, dmm.predicate or config.failure, learn=False, visits=visits)
    return TransformedEnv(eval_env, shield, auto_unwrap=True)


def add_buffer_transforms(
    buffer: ReplayBuffer,
    config: RunConfig,
    memory: FailureMemory | None,
    gamma: float,
    action_spec: TensorSpec,
) -> None:
    """Appends the reward transform that shapes sampled rewards (the default ``penalty_at="sample"``; a
    memory's form with its partials kept, :class:`~dmm_rl.transforms.CachedReward`)."""
    dmm = config.dmm
    if dmm is not None and dmm.penalty_at == "sample" and dmm.lam > 0:
        buffer.append_transform(make_reward_transform(dmm, memory, gamma, action_spec, in_buffer=True))
