"""DQN and DQN-DMM from TorchRL parts, read top to bottom: the config, the pieces, one training step.

DQN-DMM differs from DQN only in the transforms added (a :class:`~dmm_rl.FailureRecorder` in the training
env; a :class:`~dmm_rl.DMMReward` in the replay buffer, the default, or in the env) and, for failure-aware
exploration, its exploration module. Everything else is TorchRL: ``QValueActor`` over an ``MLP``,
``EGreedyModule``, ``Collector``, ``TensorDictReplayBuffer`` over ``LazyTensorStorage``, ``DQNLoss``,
``HardUpdate`` and ``Adam``. The run around the algorithm (evaluation schedule, logs, checkpoints) is
:mod:`dmm_rl.runs.training` and :mod:`dmm_rl.runs.checkpointer`; :func:`train` puts them together.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import EnvBase
from torchrl.modules import EGreedyModule
from torchrl.objectives import DQNLoss, HardUpdate

from dmm_rl import validation
from dmm_rl.agents import registry
from dmm_rl.agents.dmm import (
    add_buffer_transforms,
    make_memory,
    make_reward_transform,
    make_training_env,
    make_visits,
    shielded_eval_env,
)
from dmm_rl.agents.encoders import value_network
from dmm_rl.agents.keys import KeyLearner
from dmm_rl.exploration import EGreedy, FailureAwareEGreedy
from dmm_rl.greedy import FirstMaxQValueActor, first_max
from dmm_rl.memory import FailureMemory
from dmm_rl.runs.config import DMMConfig, RunConfig, fingerprint, option
from dmm_rl.runs.run import Agent, EnvFactory
from dmm_rl.runs.training import Trainer, TrainResult, evaluate
from dmm_rl.runs.update import GradientStep, make_adam

__all__ = [
    "DMMConfig",
    "DQN",
    "DQNConfig",
    "EnvFactory",
    "TrainResult",
    "Trainer",
    "evaluate",
    "fingerprint",
    "make_memory",
    "make_reward_transform",
    "make_trainer",
    "option",
    "train",
]


@dataclass
class DQNConfig(RunConfig):
    """Everything a DQN run needs: the :class:`~dmm_rl.runs.config.RunConfig` settings and DQN's own. The
    defaults are SB3 rl-zoo's tuned CartPole-v1 DQN, translated by what the settings do (SB3 refreshes its
    target once per training block of 128 gradient steps)."""

    hidden: tuple[int, ...] = (256, 256)  # MLP hidden sizes (the paper: 512, 256)
    lr: float = 2.3e-3
    batch_size: int = 64
    buffer_size: int = 100_000
    learning_starts: int = 1000  # uniformly random frames before learning
    gamma: float = 0.99
    updates_per_batch: int = 128  # gradient steps per collection of frames_per_batch (SB3 gradient_steps)
    target_update_every: int = 128  # gradient steps between hard target copies
    eps_init: float = 1.0
    eps_end: float = 0.04
    eps_decay_frames: int = 8000  # linear decay over these env steps (SB3: 0.16 of 50k)
    loss_function: str = "smooth_l1"  # SB3 uses the Huber loss
    grad_clip: float = 10.0
    double_dqn: bool = False

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("batch_size", "buffer_size", "updates_per_batch", "target_update_every"):
            validation.integer(getattr(self, name), name, "DQNConfig")
        if not (0 <= self.eps_end <= self.eps_init <= 1):
            raise ValueError(
                f"DQNConfig: need 0 <= eps_end <= eps_init <= 1, got {self.eps_end}, {self.eps_init}."
            )
        if not (0 < self.gamma <= 1) or not (self.lr > 0):
            raise ValueError(f"DQNConfig: need 0 < gamma <= 1 and lr > 0, got {self.gamma}, {self.lr}.")


# -- the pieces ---------------------------------------------------------------------------------------------
def make_exploration(config: DQNConfig, spec, memory: FailureMemory | None) -> EGreedyModule:
    """TorchRL's ``EGreedyModule`` as :class:`~dmm_rl.exploration.EGreedy` (drawing inside the shield's
    action mask when the run has one), or the failure-aware one when ``config.dmm.explore_beta`` is set; the
    failure-aware one also draws the collector's initial random frames (``random_frames``)."""
    c, schedule = config, (config.eps_init, config.eps_end, config.eps_decay_frames)
    if c.dmm is None or c.dmm.explore_beta is None:
        return EGreedy(spec, *schedule, action_mask_key=mask_key(c))
    return FailureAwareEGreedy(spec, memory, c.dmm.explore_beta, *schedule, random_frames=random_frames(c))


def random_frames(config: DQNConfig) -> int:
    """The uniformly random frames before learning: ``learning_starts`` rounded up to whole batches."""
    return math.ceil(config.learning_starts / config.frames_per_batch) * config.frames_per_batch


def mask_key(config: DQNConfig) -> str | None:
    """The action mask the policy honours: the shield's, when the run has one."""
    return "action_mask" if config.dmm is not None and config.dmm.shield is not None else None


def make_actor(
    env: EnvBase, hidden: tuple[int, ...], action_mask_key: str | None = None
) -> FirstMaxQValueActor:
    """A Q-network (an MLP with ReLU over ``"observation"``, or a ConvNet and the MLP over a large image's
    ``"pixels"``: :func:`~dmm_rl.agents.encoders.value_network`) wrapped as a greedy ``QValueActor`` whose
    tied rows pick their first maximum (:mod:`dmm_rl.greedy`), among the actions of ``action_mask_key``
    when given."""
    net, in_keys = value_network(env, env.action_spec.shape[-1], hidden)
    return FirstMaxQValueActor(net, in_keys=in_keys, spec=env.action_spec, action_mask_key=action_mask_key)


class DQN(Agent):
    """DQN or DQN-DMM: its pieces, built in order, and :meth:`learn`, one training step.

    A variant changes a piece through its hook: :meth:`make_env` (the training env) and :meth:`make_policy`
    (what acts on top of the Q-network: the greedy policy and the exploration module), as
    :class:`~dmm_rl.agents.safety.SafeDQN` does.

    Args:
        config: the run's settings.
        base_env: a fresh, seeded, untransformed env with an ``"observation"`` key and a one-hot action.
    """

    def __init__(self, config: DQNConfig, base_env: EnvBase) -> None:
        self.config = c = config
        self.base_env = base_env
        self.memory = make_memory(c.dmm, base_env, c.seed) if c.dmm is not None else None
        self.visits = make_visits(c.dmm, base_env)  # a rate shield's visits (None otherwise)
        # the memory's keys learned from the outcomes of the collected states (None: the states themselves)
        self.keys = KeyLearner(c.dmm.keys, self.memory) if c.dmm is not None and c.dmm.keys else None
        self.env = self.make_env()
        self.q_actor = make_actor(self.env, c.hidden, mask_key(c))
        self.actor, self.explore = self.make_policy(self.q_actor)
        # an exploration module with its own all-random start (failure-aware, safe) draws those frames itself
        draws_random_frames = hasattr(self.explore, "random_frames_left")
        self.collector = Collector(
            self.env,
            TensorDictSequential(self.actor, self.explore),
            frames_per_batch=c.frames_per_batch,
            total_frames=c.frame_budget,
            init_random_frames=0 if draws_random_frames else random_frames(c),
            auto_register_policy_transforms=False,
            track_traj_ids=False,
        )
        # One draw per training block: uniform sampling with replacement makes it the same as
        # `updates_per_batch` separate draws, and the buffer's transforms (the DMM penalty) run once a block.
        block_size = c.batch_size * c.updates_per_batch
        self.buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(c.buffer_size), batch_size=block_size)
        add_buffer_transforms(self.buffer, c, self.memory, c.gamma, self.env.action_spec)
        self.loss = DQNLoss(
            self.q_actor, loss_function=c.loss_function, delay_value=True, double_dqn=c.double_dqn
        )
        self.loss.make_value_estimator(gamma=c.gamma)
        # torchrl >= 0.15: HardUpdate copies every `value_network_update_interval` step() calls
        self.target_updater = HardUpdate(self.loss, value_network_update_interval=c.target_update_every)
        self.optim = make_adam(self.loss.parameters(), c.lr, c.fused_adam)
        self.step = GradientStep(
            self.loss, self.optim, ("loss",), self.target_updater, c.grad_clip, compile=c.compile
        )

    def make_env(self) -> EnvBase:
        """The training env over ``base_env``: the env return tracked and, for DQN-DMM, the recorder (and
        the penalty when it is computed at collection time)."""
        return make_training_env(self.base_env, self.config, self.memory, self.config.gamma, self.visits)

    def evaluation_env(self, env: EnvBase) -> EnvBase:
        """The evaluation env, under the read-only shield when the run has one."""
        return shielded_eval_env(env, self.config, self.memory, self.visits)

    def make_policy(self, q_actor: FirstMaxQValueActor) -> tuple[TensorDictModuleBase, EGreedyModule]:
        """The greedy policy (what the Trainer evaluates; here the Q-network's argmax itself) and the
        exploration module the collector runs after it."""
        return q_actor, make_exploration(self.config, self.env.action_spec, self.memory)

    def learn(self, data: TensorDictBase, frames: int) -> dict[str, float]:
        """Stores a collected batch and, once ``frames >= learning_starts``, trains one block of
        ``updates_per_batch`` gradient steps on it; returns what to log."""
        c = self.config
        self.buffer.extend(data.reshape(-1))
        logs = {} if self.keys is None else self.keys.learn(data.numel())
        if frames >= c.learning_starts:
            block_loss, samples = 0.0, self.buffer.sample()
            if "env_reward" in samples["next"].keys():  # the mean shaping the block trained on
                shaping = samples["next", "reward"] - samples["next", "env_reward"]
                logs["dmm/mean_shaping"] = float(shaping.mean())
            for batch in samples.split(c.batch_size):
                block_loss += self.step(batch)["loss"].detach()
            logs["train/loss"] = float(block_loss) / c.updates_per_batch
        logs["train/epsilon"] = float(self.explore.eps)
        if self.memory is not None:
            logs["dmm/failures_in_memory"] = len(self.memory)
        return logs

    @torch.no_grad()
    def preferred_actions(self, data: TensorDictBase) -> torch.Tensor:
        """The Q-network's argmax at each step, without the mask (the first of tied maxima)."""
        values = self.q_actor.module[0](data.select(*self.q_actor.module[0].in_keys).clone())
        return first_max(values["action_value"])

    def collected(self, data: TensorDictBase) -> None:
        """The exploration schedule advances by the batch's frames; learned keys label its states."""
        self.explore.step(data.numel())
        if self.keys is not None:
            self.keys.observe(data)

    def extra_state(self) -> dict:
        """The exploration schedule, the target-update counter and a key learner's state."""
        state = {
            "explore": self.explore.state_dict(),
            "target_updater": {"counter": self.target_updater.counter},
        }
        if self.keys is not None:
            state["keys"] = self.keys.state_dict()
        return state

    def load_extra_state(self, state: dict) -> None:
        self.explore.load_state_dict(state["explore"])
        self.target_updater.counter = state["target_updater"]["counter"]
        if self.keys is not None:
            self.keys.load_state_dict(state["keys"])


def as_variant(config: DQNConfig, variant: type[DQNConfig], **fields) -> DQNConfig:
    """``config``'s settings (e.g. a task's base config) as the config of a DQN variant that adds its own
    ``fields`` (the safety critic's, the Lagrangian's); its ``dmm`` is dropped: a peer runs plain."""
    shared = {f.name: getattr(config, f.name) for f in dataclasses.fields(DQNConfig)}
    return variant(**{**shared, "dmm": None}, **fields)


# -- a run --------------------------------------------------------------------------------------------------
make_trainer = registry.build  # any registered algorithm's config, built; a DQNConfig's by DQN
train = registry.train  # and trained
registry.register(DQNConfig, DQN)
