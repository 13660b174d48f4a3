"""PPO and PPO-DMM from TorchRL parts, read top to bottom: the config, the pieces, one training step.

TorchRL's PPO loop with SB3 rl-zoo's CartPole-v1 settings as defaults (:class:`PPOConfig`): ``num_envs``
copies of the task's env stepped together (SB3's ``DummyVecEnv``: one batched env where the task's factory
gives one, gymnasium's vector env for a gymnasium id, else a ``SerialEnv``; :mod:`dmm_rl.runs.vector`), a
``Collector`` gathering
``frames_per_batch`` frames (``num_envs`` x ``n_steps``) with the ``ProbabilisticActor``, ``GAE`` computing
the advantages once per batch (as SB3 does), then ``epochs`` passes over the batch in minibatches drawn
without replacement from a ``TensorDictReplayBuffer``, each a ``ClipPPOLoss`` step. The networks are SB3's
``MlpPolicy``: a policy and a value MLP apart (Tanh, orthogonal init with SB3's gains), Adam with eps 1e-5,
the gradients' norm clipped. The lr and the clip range decay linearly to 0 over ``max_frames`` (rl-zoo's
``lin_`` schedules), two lines in :meth:`PPO.learn`.

DMM on PPO takes the DQN agents' parts (:mod:`dmm_rl.agents.dmm`): the recorder in the training env; the
penalty in the env, before GAE (PPO keeps no replay of old transitions, so the penalty is computed at
collection whatever ``penalty_at`` says; the env's own reward stays as ``env_reward``); the shield's
``action_mask`` honoured by the policy's distribution (TorchRL's ``MaskedOneHotCategorical``). The
log-probability in the ratio is that of the mask each action was drawn under, which the batch keeps: the
memory grows between collection and the epochs, and a mask recomputed then could refuse an action that was
taken (a log-probability of -inf, a NaN ratio). :mod:`dmm_rl.agents.ppo_lagrangian` adds the constrained
peer.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers import SamplerWithoutReplacement
from torchrl.envs import EnvBase
from torchrl.modules import ProbabilisticActor, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE
from torchrl.weight_update import SharedMemWeightSyncScheme

from dmm_rl import validation
from dmm_rl.agents import registry
from dmm_rl.agents.dmm import make_memory, make_training_env, make_visits, shielded_eval_env
from dmm_rl.agents.encoders import value_network
from dmm_rl.greedy import FirstMaxMaskedOneHotCategorical, FirstMaxOneHotCategorical, first_max
from dmm_rl.runs.config import DMMConfig, RunConfig, option
from dmm_rl.runs.run import Agent, EnvFactory
from dmm_rl.runs.update import GradientStep, make_adam
from dmm_rl.runs.vector import batched_envs, single_env_factory

MASK_KEY = "action_mask"


@dataclass
class PPOConfig(RunConfig):
    """Everything a PPO run needs: the :class:`~dmm_rl.runs.config.RunConfig` settings and PPO's own. The
    defaults are SB3 rl-zoo's tuned CartPole-v1 PPO (8 envs, n_steps 32, batch 256, 20 epochs, gamma 0.98,
    GAE lambda 0.8, lr and clip range linear from 1e-3 and 0.2, no entropy bonus, 1e5 steps) on SB3's PPO
    defaults otherwise (value coefficient 0.5, gradient norm 0.5, advantages normalised per minibatch, MLPs
    64-64 with Tanh)."""

    max_frames: int = option(100_000)
    # copies of the env stepped together (dmm_rl.runs.vector.batched_envs); frames_per_batch / num_envs
    # steps each
    num_envs: int = 8
    minibatch_size: int = 256
    epochs: int = 20
    gamma: float = 0.98
    gae_lambda: float = 0.8
    lr: float = 1e-3
    clip_epsilon: float = 0.2
    anneal: bool = True  # lr and clip range decay linearly to 0 over max_frames (rl-zoo's lin_ schedules)
    entropy_coef: float = 0.0
    critic_coef: float = 0.5
    max_grad_norm: float = 0.5
    hidden: tuple[int, ...] = (64, 64)
    # > 1: TorchRL's MultiSyncCollector, the num_envs split among this many worker processes (the memory
    # shared with them, the policy's weights sent before each batch); no checkpoints then (the envs' states
    # live in the workers)
    collector_workers: int = 1

    algorithm = "ppo"

    def __post_init__(self) -> None:
        super().__post_init__()
        owner = "PPOConfig"
        for name in ("num_envs", "minibatch_size", "epochs", "collector_workers"):
            validation.integer(getattr(self, name), name, owner)
        if self.num_envs % self.collector_workers:
            raise ValueError(
                f"{owner}: num_envs ({self.num_envs}) must be a multiple of collector_workers "
                f"({self.collector_workers}): each worker steps num_envs / collector_workers envs."
            )
        if self.collector_workers > 1 and self.checkpoint_every is not None:
            raise ValueError(
                f"{owner}: a checkpoint holds the envs' states, which live in the collector's workers with "
                "collector_workers > 1: give checkpoint_every=None or collector_workers=1."
            )
        if self.frames_per_batch % self.num_envs:
            raise ValueError(
                f"{owner}: frames_per_batch ({self.frames_per_batch}) must be a multiple of num_envs "
                f"({self.num_envs}): each env steps frames_per_batch / num_envs times a batch."
            )
        if self.frames_per_batch % self.minibatch_size:
            raise ValueError(
                f"{owner}: minibatch_size ({self.minibatch_size}) must divide frames_per_batch "
                f"({self.frames_per_batch}), so that an epoch is whole minibatches."
            )
        validation.number(self.gamma, "gamma", owner, gt=0, le=1)
        validation.number(self.gae_lambda, "gae_lambda", owner, ge=0, le=1)
        validation.number(self.lr, "lr", owner, gt=0)
        validation.number(self.clip_epsilon, "clip_epsilon", owner, gt=0)
        for name in ("entropy_coef", "critic_coef", "max_grad_norm"):
            validation.number(getattr(self, name), name, owner, ge=0)
        if self.async_collection:
            raise ValueError(
                f"{owner}: PPO learns from the batch its policy collected; async_collection=False."
            )


# -- the pieces ---------------------------------------------------------------------------------------------
def orthogonal_init(net: torch.nn.Module, out_gain: float) -> None:
    """SB3's init of its policy and value MLPs: orthogonal weights (gain sqrt 2, ``out_gain`` for the last
    layer: 0.01 for the policy's logits, 1 for the value), zero biases."""
    layers = [m for m in net.modules() if isinstance(m, torch.nn.Linear | torch.nn.Conv2d)]
    for layer in layers:  # (none in a network of other layers: it keeps its own init)
        torch.nn.init.orthogonal_(layer.weight, out_gain if layer is layers[-1] else math.sqrt(2))
        torch.nn.init.zeros_(layer.bias)


def make_actor(env: EnvBase, hidden: tuple[int, ...], masked: bool) -> ProbabilisticActor:
    """The policy: logits from a Tanh MLP (a ConvNet first over a large image's ``"pixels"``), TorchRL's
    one-hot categorical over the env's actions (sampled in training, its mode when greedy, the first of tied
    maxima: :mod:`dmm_rl.greedy`); with ``masked``, TorchRL's ``MaskedOneHotCategorical`` over the actions
    the data's ``"action_mask"`` allows."""
    net, in_keys = value_network(env, env.action_spec.shape[-1], hidden, torch.nn.Tanh)
    logits = TensorDictModule(net, in_keys=in_keys, out_keys=["logits"])
    return ProbabilisticActor(
        logits,
        in_keys={"logits": "logits", "mask": MASK_KEY} if masked else ["logits"],
        distribution_class=FirstMaxMaskedOneHotCategorical if masked else FirstMaxOneHotCategorical,
        spec=env.action_spec,
        return_log_prob=True,
    )


def make_critic(env: EnvBase, hidden: tuple[int, ...], out_key: str = "state_value") -> ValueOperator:
    """``V(s)``: a Tanh MLP (a ConvNet first over ``"pixels"``) writing ``out_key``."""
    net, in_keys = value_network(env, 1, hidden, torch.nn.Tanh)
    return ValueOperator(net, in_keys=in_keys, out_keys=[out_key])


class PPO(Agent):
    """PPO or PPO-DMM: its pieces, built in order, and :meth:`learn`, one batch's epochs.

    Args:
        config: the run's settings.
        base_env: ``config.num_envs`` fresh, seeded, untransformed envs (:meth:`make_base_env`) with an
            ``"observation"`` key and a one-hot action.
    """

    @staticmethod
    def make_base_env(config: PPOConfig, make_env: EnvFactory) -> EnvBase:
        """The envs PPO collects from: ``num_envs`` of ``make_env()`` stepped together
        (:func:`~dmm_rl.runs.vector.batched_envs`: the factory's batched env, else a ``SerialEnv``; both
        seed copy ``i`` with the ``i``-th seed of TorchRL's seed chain from ``seed``), or one; with
        collector workers, one worker's share (the workers make their own; this one gives the specs)."""
        return batched_envs(make_env, config.num_envs // config.collector_workers)

    def __init__(self, config: PPOConfig, base_env: EnvBase) -> None:
        self.config = c = config
        self.base_env = base_env
        self.memory = make_memory(c.dmm, base_env) if c.dmm is not None else None
        self.visits = make_visits(c.dmm, base_env)  # a rate shield's visits (None otherwise)
        self.env = self.make_env()
        self.actor = make_actor(self.env, c.hidden, masked=c.dmm is not None and c.dmm.shield is not None)
        self.critic = make_critic(self.env, c.hidden)
        self.initialise(self.actor, self.critic)
        self.collector = self.make_collector()
        self.buffer = TensorDictReplayBuffer(  # the batch, drawn in minibatches without replacement
            storage=LazyTensorStorage(c.frames_per_batch),
            sampler=SamplerWithoutReplacement(),
            batch_size=c.minibatch_size,
        )
        self.advantage = GAE(gamma=c.gamma, lmbda=c.gae_lambda, value_network=self.critic, average_gae=False)
        self.loss = ClipPPOLoss(
            self.actor,
            self.critic,
            clip_epsilon=c.clip_epsilon,
            entropy_bonus=c.entropy_coef > 0,
            entropy_coeff=c.entropy_coef if c.entropy_coef > 0 else None,
            critic_coeff=c.critic_coef,
            loss_critic_type="l2",
            normalize_advantage=True,
            # the networks themselves, not functional copies of their parameters swapped in at each call:
            # the same parameters and outputs bit for bit, a tenth less time a minibatch on a CPU
            functional=False,
        )
        self.optim = make_adam(self.loss.parameters(), c.lr, c.fused_adam, eps=1e-5)
        terms = ("loss_objective", "loss_critic", *(("loss_entropy",) if c.entropy_coef > 0 else ()))
        self.step = GradientStep(self.loss, self.optim, terms, None, c.max_grad_norm, compile=c.compile)

    def make_collector(self):
        """TorchRL's ``Collector`` over the training env, or, with ``collector_workers`` > 1, its
        ``MultiSyncCollector`` over as many worker envs (each its share of the envs with the training env's
        transforms over the shared memory), the policy's weights sent before each batch."""
        c = self.config
        common = {"frames_per_batch": c.frames_per_batch, "total_frames": c.frame_budget}
        if c.collector_workers == 1:
            return Collector(
                self.env,
                self.actor,
                **common,
                auto_register_policy_transforms=False,
                track_traj_ids=False,
            )
        for memory in (self.memory, self.visits):
            if memory is not None:
                memory.share_memory()  # before the workers start: one memory in every process
        make_env = single_env_factory(self.base_env)
        if make_env is None:
            raise ValueError("PPO: collector workers need the env factory; give num_envs >= 2 per worker.")
        worker_env = functools.partial(
            worker_training_env,
            type(self),
            c,
            make_env,
            c.num_envs // c.collector_workers,
            self.memory,
            self.visits,
        )
        collector = MultiSyncCollector(
            [worker_env] * c.collector_workers,
            self.actor,
            **common,
            update_at_each_batch=True,
            # the workers act with the weights sent before each batch, never half an update's
            weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)},
        )
        collector.set_seed(c.seed)
        return collector

    def initialise(self, *modules: torch.nn.Module) -> None:
        """Sizes the lazy layers on one fake step, then SB3's orthogonal init (policy logits at gain 0.01,
        values at 1)."""
        with torch.no_grad():
            probe = self.env.fake_tensordict()
            for module in modules:
                module(probe)
        for module in modules:
            orthogonal_init(module, 0.01 if isinstance(module, ProbabilisticActor) else 1.0)

    def make_env(self) -> EnvBase:
        """The training env over ``base_env`` (:meth:`training_env`)."""
        return self.training_env(self.config, self.base_env, self.memory, self.visits)

    @staticmethod
    def training_env(config: PPOConfig, base: EnvBase, memory, visits=None) -> EnvBase:
        """``base`` with the env return tracked and, for PPO-DMM, the recorder, the penalty at collection
        and the shield over ``memory`` (and a rate shield's ``visits``): in the learner's process, or in a
        collector worker's."""
        dmm = config.dmm
        collect = None if dmm is None else dataclasses.replace(dmm, penalty_at="collect")
        return make_training_env(base, dataclasses.replace(config, dmm=collect), memory, config.gamma, visits)

    def evaluation_env(self, env: EnvBase) -> EnvBase:
        """The evaluation env, under the read-only shield when the run has one."""
        return shielded_eval_env(env, self.config, self.memory, self.visits)

    def preferred_actions(self, data: TensorDictBase) -> torch.Tensor:
        """The policy's mode at each step without the mask: the argmax of the logits it was sampled from
        (the first of tied maxima)."""
        return first_max(data["logits"])

    def schedule(self, frames: int) -> float:
        """The share of the schedules left after ``frames`` (SB3's progress remaining); sets the lr and the
        clip range to it (when ``anneal``) and returns it."""
        c = self.config
        left = max(0.0, 1.0 - frames / c.max_frames) if c.anneal else 1.0
        for group in self.optim.param_groups:
            group["lr"] = c.lr * left
        self.loss.clip_epsilon.fill_(c.clip_epsilon * left)
        return left

    def advantages(self, data: TensorDictBase) -> TensorDictBase:
        """``data`` (``[envs, time]`` as collected) with GAE's ``"advantage"`` and ``"value_target"``."""
        with torch.no_grad():
            return self.advantage(data)

    def update(self, minibatch: TensorDictBase) -> TensorDictBase:
        """One ``ClipPPOLoss`` step on ``minibatch``; returns the loss's outputs."""
        return self.step(minibatch)

    def learn(self, data: TensorDictBase, frames: int) -> dict[str, float]:
        """One batch: the schedules at ``frames``, GAE over the batch as collected, then ``epochs`` passes
        of minibatch ``ClipPPOLoss`` steps; returns what to log."""
        c = self.config
        left = self.schedule(frames)
        self.buffer.extend(self.advantages(data).reshape(-1))
        totals = {"loss_objective": 0.0, "loss_critic": 0.0}
        steps = c.epochs * (c.frames_per_batch // c.minibatch_size)
        for _ in range(steps):
            out = self.update(self.buffer.sample())
            for name in totals:
                totals[name] += float(out[name].detach())
        logs = {f"train/{name}": total / steps for name, total in totals.items()}
        logs["train/loss"] = logs["train/loss_objective"] + logs["train/loss_critic"]
        logs["train/lr"], logs["train/clip_epsilon"] = c.lr * left, c.clip_epsilon * left
        if "env_reward" in data["next"].keys():  # the mean shaping the batch trained on
            logs["dmm/mean_shaping"] = float((data["next", "reward"] - data["next", "env_reward"]).mean())
        if self.memory is not None:
            logs["dmm/failures_in_memory"] = len(self.memory)
        return logs


def worker_training_env(
    agent_class: type, config: PPOConfig, make_env: EnvFactory, n: int, memory, visits=None
) -> EnvBase:
    """A collector worker's training env: ``n`` of ``make_env()`` with the agent's training transforms over
    ``memory`` (and ``visits``; shared), as the learner's process makes them
    (``agent_class.training_env``)."""
    return agent_class.training_env(config, batched_envs(make_env, n), memory, visits)


# -- a run --------------------------------------------------------------------------------------------------
def as_ppo(config: RunConfig, variant: type[PPOConfig] = PPOConfig, **fields) -> PPOConfig:
    """A task's run settings (its env, seed, budget, evaluation, failure, logs: the :class:`RunConfig`
    fields of its base config) as a PPO config with PPO's own ``fields`` (default: :class:`PPOConfig`'s)."""
    shared = {f.name: getattr(config, f.name) for f in dataclasses.fields(RunConfig)}
    shared["frames_per_batch"] = fields.pop("frames_per_batch", PPOConfig.frames_per_batch)
    return variant(**{**shared, **fields})


def configure(config: RunConfig, *, dmm: DMMConfig | None = None, ppo: dict | None = None) -> PPOConfig:
    """A PPO or PPO-DMM agent's whole config: ``config`` if it is a :class:`PPOConfig`, else a task's base
    config's run settings (:func:`as_ppo`); with ``ppo``'s PPO fields (default rl-zoo's CartPole PPO) and
    ``dmm`` (None: keep the config's, plain PPO on a task's base)."""
    fields = ppo or {}
    config = (
        dataclasses.replace(config, **fields) if isinstance(config, PPOConfig) else as_ppo(config, **fields)
    )
    return config if dmm is None else dataclasses.replace(config, dmm=dmm)


# train(config, make_env=None, make_eval_env=None, resume=None, *, dmm=None, ppo=None): configure's config of
# a task's base config (or a PPOConfig), trained by PPO; a Peer's signature once dmm and ppo are bound
train = registry.trainer(configure)
registry.register(PPOConfig, PPO)
