"""DQN and DQN-DMM from TorchRL parts, read top to bottom: the config, the pieces, one training step.

DQN-DMM differs from DQN only in the transforms added (a :class:`~dmm_rl.FailureRecorder` in the training
env; a :class:`~dmm_rl.DMMReward` in the replay buffer, the default, or in the env) and, for failure-aware
exploration, its exploration module. Everything else is TorchRL: ``QValueActor`` over an ``MLP``,
``EGreedyModule``, ``Collector``, ``TensorDictReplayBuffer`` over ``LazyTensorStorage``, ``DQNLoss``,
``HardUpdate`` and ``Adam``. The run around the algorithm (evaluation schedule, logs, checkpoints) is
:mod:`dmm_rl.training` and :mod:`dmm_rl.checkpointer`; :func:`train` puts them together.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import Compose, EnvBase, GymEnv, RewardSum, TransformedEnv
from torchrl.modules import MLP, EGreedyModule
from torchrl.objectives import DQNLoss, HardUpdate

from dmm_rl import checkpoint, validation
from dmm_rl.checkpoint import CheckpointError
from dmm_rl.checkpointer import Checkpointer
from dmm_rl.exploration import FailureAwareEGreedy
from dmm_rl.greedy import FirstMaxQValueActor
from dmm_rl.memory import FailureMemory
from dmm_rl.training import Trainer, TrainResult, evaluate
from dmm_rl.transforms import SHAPINGS, DMMReward, FailureRecorder, Predicate, terminated_not_truncated

__all__ = ["DMMConfig", "DQN", "DQNConfig", "TrainResult", "Trainer", "evaluate", "make_trainer", "train"]
EnvFactory = Callable[[], EnvBase]


def option(default, **kwargs):
    """A run option: how a run is watched and kept, not what it computes (left out of its fingerprint)."""
    return field(default=default, metadata={"option": True}, **kwargs)


@dataclass
class DMMConfig:
    """The failure memory and penalty of DQN-DMM; the defaults are the bounded variant.

    ``P = max_i k_i`` lies in [0, 1], so on a task with a reward of +1 a step (CartPole) every shaped reward
    stays above ``1 - lam > 0`` for ``lam < 1``, and ending an episode early never pays; ``aggregate="sum"``
    is the paper's. ``shaping`` picks the reward's form (:class:`~dmm_rl.DMMReward`; ``lam=0`` shapes
    nothing), ``explore_beta`` the failure-aware exploration, ``steps_before``/``decay`` what the recorder
    adds per failure, ``initial_memory`` a saved memory to start from.
    """

    sigma: float = 0.3  # in units of the scaled state
    lam: float = 0.5  # penalty weight lambda; 0: no reward shaping (exploration only)
    aggregate: str = "max"  # "sum" (paper, eq. 1), "max" or "noisy_or" (bounded)
    kernel: str = "gaussian"  # or "donut" (Grollman & Billard's, see FailureMemory)
    shaping: str = "penalty"  # "penalty" (eq. 2), "contrastive" or "potential" (see DMMReward)
    explore_beta: float | None = None  # failure-aware exploration's beta; None: uniform (EGreedyModule)
    state_scale: tuple[float, ...] | None = None  # None: raw distance (paper)
    capacity: int = 100_000  # ring buffer size
    penalty_at: str = "sample"  # "sample": in the replay buffer; "collect": in the env
    predicate: Predicate | None = None  # what the recorder records; None: the run's failure predicate
    steps_before: int = 1  # record the failing step and the steps_before - 1 before it
    decay: float = 1.0  # the weight of the step j back: decay ** j
    initial_memory: str | None = None  # a saved FailureMemory to start from (earlier runs, imported logs)

    def __post_init__(self) -> None:
        if self.penalty_at not in ("sample", "collect"):
            raise ValueError(f"DMMConfig: penalty_at must be 'sample' or 'collect', got {self.penalty_at!r}.")
        if self.shaping not in SHAPINGS:
            raise ValueError(f"DMMConfig: shaping must be one of {SHAPINGS}, got {self.shaping!r}.")
        validation.number(self.lam, "lam", "DMMConfig", ge=0)
        if self.explore_beta is not None:
            validation.number(self.explore_beta, "explore_beta", "DMMConfig")


@dataclass
class DQNConfig:
    """Everything a run needs. The defaults are SB3 rl-zoo's tuned CartPole-v1 DQN, translated by what the
    settings do (SB3 refreshes its target once per training block of 128 gradient steps). Fields made with
    :func:`option` only say how the run is watched and kept."""

    env_id: str = "CartPole-v1"  # a gymnasium id, used when train() gets no env factory
    seed: int = 0
    max_frames: int = option(50_000)  # env steps of training at most (a run may be extended)
    hidden: tuple[int, ...] = (256, 256)  # MLP hidden sizes (the paper: 512, 256)
    lr: float = 2.3e-3
    batch_size: int = 64
    buffer_size: int = 100_000
    learning_starts: int = 1000  # uniformly random frames before learning
    gamma: float = 0.99
    frames_per_batch: int = 256  # env steps per collection (SB3 train_freq)
    updates_per_batch: int = 128  # gradient steps per collection (SB3 gradient_steps)
    target_update_every: int = 128  # gradient steps between hard target copies
    eps_init: float = 1.0
    eps_end: float = 0.04
    eps_decay_frames: int = 8000  # linear decay over these env steps (SB3: 0.16 of 50k)
    loss_function: str = "smooth_l1"  # SB3 uses the Huber loss
    grad_clip: float = 10.0
    double_dqn: bool = False
    eval_every: int = 2000  # env steps between greedy evaluations
    eval_episodes: int = 5
    target_return: float | None = 475.0  # stop when the greedy eval mean reaches it; None: never
    test_episodes: int = 10  # the paper's final greedy test
    failure: Predicate = terminated_not_truncated  # what a training failure is: the run counts them
    dmm: DMMConfig | None = None  # None: plain DQN
    name: str | None = None  # the agent's name in results; default "dqn" or "dmm"
    num_threads: int = 1  # torch threads: small nets run fastest on one, and seeds run in parallel
    log_dir: str | None = option("results/logs")  # CSV logs; None: no logging
    exp_name: str | None = option(None)  # default: "<agent>_seed<seed>"
    progress: bool = option(True)
    checkpoint_every: int | None = option(None)  # env steps between checkpoints (and one at the end)
    checkpoint_dir: str | None = option(None)  # default "results/checkpoints/<run_name>"
    keep_checkpoints: int = option(1)  # complete checkpoints kept on disk, the newest ones

    @property
    def agent(self) -> str:
        return self.name or ("dqn" if self.dmm is None else "dmm")

    @property
    def run_name(self) -> str:
        """The run's name in logs and checkpoint folders: ``exp_name`` or ``"<agent>_seed<seed>"``."""
        return self.exp_name or f"{self.agent}_seed{self.seed}"

    @property
    def frame_budget(self) -> int:
        """The env steps a run trains at most: ``max_frames`` rounded up to whole collection batches."""
        return math.ceil(self.max_frames / self.frames_per_batch) * self.frames_per_batch

    @property
    def checkpoint_root(self) -> Path:
        """Where this run's checkpoints go."""
        return Path(self.checkpoint_dir or f"results/checkpoints/{self.run_name}")

    def __post_init__(self) -> None:
        positive = (
            "max_frames",
            "batch_size",
            "buffer_size",
            "frames_per_batch",
            "updates_per_batch",
            "target_update_every",
            "eval_every",
            "eval_episodes",
            "num_threads",
            "keep_checkpoints",
        )
        for name in positive + (() if self.checkpoint_every is None else ("checkpoint_every",)):
            validation.integer(getattr(self, name), name, "DQNConfig")
        if not (0 <= self.eps_end <= self.eps_init <= 1):
            raise ValueError(
                f"DQNConfig: need 0 <= eps_end <= eps_init <= 1, got {self.eps_end}, {self.eps_init}."
            )
        if not (0 < self.gamma <= 1) or not (self.lr > 0):
            raise ValueError(f"DQNConfig: need 0 < gamma <= 1 and lr > 0, got {self.gamma}, {self.lr}.")
        if not callable(self.failure):
            raise ValueError(f"DQNConfig: failure must be a predicate (callable), got {self.failure!r}.")


def fingerprint(config: DQNConfig) -> dict:
    """The settings that make a run what it is, JSON-ready (callables by name); a checkpoint can only be
    continued with the same ones. :func:`option` fields are left out."""

    def plain(value):
        if dataclasses.is_dataclass(value):
            return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
        if isinstance(value, (list, tuple)):
            return [plain(v) for v in value]
        if callable(value):
            return f"{getattr(value, '__module__', '?')}.{getattr(value, '__name__', type(value).__name__)}"
        return value

    return {
        f.name: plain(getattr(config, f.name))
        for f in dataclasses.fields(config)
        if not f.metadata.get("option")
    }


# -- the pieces ---------------------------------------------------------------------------------------------
def make_memory(dmm: DMMConfig, env: EnvBase) -> FailureMemory:
    """A failure memory sized for ``env``'s observation and action encodings, holding the points of
    ``dmm.initial_memory`` if given (with this config's kernel settings, not the file's)."""
    dims = {
        "state_dim": env.observation_spec["observation"].shape[-1],
        "action_dim": env.action_spec.shape[-1],
    }
    kernel = {
        "sigma": dmm.sigma,
        "capacity": dmm.capacity,
        "state_scale": dmm.state_scale,
        "aggregate": dmm.aggregate,
        "kernel": dmm.kernel,
    }
    if dmm.initial_memory is not None:
        return FailureMemory.load(dmm.initial_memory, **dims, **kernel)
    return FailureMemory(**dims, **kernel)


def make_training_env(base: EnvBase, config: DQNConfig, memory: FailureMemory | None) -> TransformedEnv:
    """``base`` with the env return tracked (RewardSum, before any penalty) and, for DQN-DMM, the recorder
    (and the reward transform when the penalty is computed at collection time)."""
    dmm = config.dmm
    transforms = [RewardSum(in_keys=["reward"], out_keys=["episode_reward"])]
    if dmm is not None:
        predicate = dmm.predicate or config.failure
        transforms.append(FailureRecorder(memory, predicate, steps_before=dmm.steps_before, decay=dmm.decay))
        if dmm.penalty_at == "collect" and dmm.lam > 0:
            transforms.append(make_reward_transform(dmm, memory, config.gamma))
    return TransformedEnv(base, Compose(*transforms))


def make_reward_transform(dmm: DMMConfig, memory: FailureMemory, gamma: float) -> DMMReward:
    """The DMMReward of ``dmm`` (its shaping; ``gamma`` is the learner's, for the potential-based form)."""
    return DMMReward(memory, dmm.lam, shaping=dmm.shaping, gamma=gamma)


def make_exploration(config: DQNConfig, spec, memory: FailureMemory | None) -> EGreedyModule:
    """TorchRL's ``EGreedyModule``, or the failure-aware one when ``config.dmm.explore_beta`` is set; the
    failure-aware one also draws the collector's initial random frames (``random_frames``)."""
    c, schedule = config, (config.eps_init, config.eps_end, config.eps_decay_frames)
    if c.dmm is None or c.dmm.explore_beta is None:
        return EGreedyModule(spec, *schedule)
    return FailureAwareEGreedy(spec, memory, c.dmm.explore_beta, *schedule, random_frames=random_frames(c))


def random_frames(config: DQNConfig) -> int:
    """The uniformly random frames before learning: ``learning_starts`` rounded up to whole batches."""
    return math.ceil(config.learning_starts / config.frames_per_batch) * config.frames_per_batch


def make_actor(env: EnvBase, hidden: tuple[int, ...]) -> FirstMaxQValueActor:
    """A Q-network (MLP with ReLU) wrapped as a greedy ``QValueActor`` whose tied rows pick their first
    maximum (:mod:`dmm_rl.greedy`)."""
    net = MLP(out_features=env.action_spec.shape[-1], num_cells=list(hidden), activation_class=torch.nn.ReLU)
    return FirstMaxQValueActor(net, in_keys=["observation"], spec=env.action_spec)


class DQN:
    """DQN or DQN-DMM: its pieces, built in order, and :meth:`learn`, one training step.

    Args:
        config: the run's settings.
        base_env: a fresh, seeded, untransformed env with an ``"observation"`` key and a one-hot action.
    """

    def __init__(self, config: DQNConfig, base_env: EnvBase) -> None:
        self.config = c = config
        self.base_env = base_env
        self.memory = make_memory(c.dmm, base_env) if c.dmm is not None else None
        self.env = make_training_env(base_env, c, self.memory)
        self.actor = make_actor(self.env, c.hidden)
        self.explore = make_exploration(c, self.env.action_spec, self.memory)
        # the failure-aware exploration draws the initial random frames itself
        initial_random = 0 if isinstance(self.explore, FailureAwareEGreedy) else random_frames(c)
        self.collector = Collector(
            self.env,
            TensorDictSequential(self.actor, self.explore),
            frames_per_batch=c.frames_per_batch,
            total_frames=c.frame_budget,
            init_random_frames=initial_random,
            auto_register_policy_transforms=False,
            track_traj_ids=False,
        )
        # One draw per training block: uniform sampling with replacement makes it the same as
        # `updates_per_batch` separate draws, and the buffer's transforms (the DMM penalty) run once a block.
        block_size = c.batch_size * c.updates_per_batch
        self.buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(c.buffer_size), batch_size=block_size)
        if c.dmm is not None and c.dmm.penalty_at == "sample" and c.dmm.lam > 0:
            self.buffer.append_transform(make_reward_transform(c.dmm, self.memory, c.gamma))
        self.loss = DQNLoss(
            self.actor, loss_function=c.loss_function, delay_value=True, double_dqn=c.double_dqn
        )
        self.loss.make_value_estimator(gamma=c.gamma)
        # torchrl >= 0.15: HardUpdate copies every `value_network_update_interval` step() calls
        self.target_updater = HardUpdate(self.loss, value_network_update_interval=c.target_update_every)
        self.optim = torch.optim.Adam(self.loss.parameters(), lr=c.lr)

    def learn(self, data: TensorDictBase, frames: int) -> dict[str, float]:
        """Stores a collected batch and, once ``frames >= learning_starts``, trains one block of
        ``updates_per_batch`` gradient steps on it; returns what to log."""
        c = self.config
        self.buffer.extend(data)
        self.explore.step(data.numel())
        logs = {}
        if frames >= c.learning_starts:
            block_loss, samples = 0.0, self.buffer.sample()
            if "env_reward" in samples["next"].keys():  # the mean shaping the block trained on
                shaping = samples["next", "reward"] - samples["next", "env_reward"]
                logs["dmm/mean_shaping"] = float(shaping.mean())
            for batch in samples.split(c.batch_size):
                loss_value = self.loss(batch)["loss"]
                self.optim.zero_grad(set_to_none=True)
                loss_value.backward()
                torch.nn.utils.clip_grad_norm_(self.loss.parameters(), c.grad_clip)
                self.optim.step()
                self.target_updater.step()
                block_loss += loss_value.detach()
            logs["train/loss"] = float(block_loss) / c.updates_per_batch
        logs["train/epsilon"] = float(self.explore.eps)
        if self.memory is not None:
            logs["dmm/failures_in_memory"] = len(self.memory)
        return logs

    @property
    def dims(self) -> dict:
        return {
            "observation": int(self.env.observation_spec["observation"].shape[-1]),
            "action": int(self.env.action_spec.shape[-1]),
        }

    def state_dict(self) -> dict:
        """Everything but the replay buffer's contents: Q-network and target network (the loss), optimizer,
        exploration, target-update counter, memory, the collector's counters and current observation, and
        the training env's internal state (:func:`dmm_rl.checkpoint.env_state`)."""
        collector = self.collector.state_dict()
        for key in ("policy_state_dict", "env_state_dict"):  # the actor and the memory are saved on their own
            collector.pop(key, None)
        return {
            "loss": self.loss.state_dict(),
            "optim": self.optim.state_dict(),
            "explore": self.explore.state_dict(),
            "target_updater": {"counter": self.target_updater.counter},
            "memory": self.memory.state_dict() if self.memory is not None else None,
            "collector": dict(collector),
            # TorchRL keeps the collector's current observation (and episode sums) in the private
            # `_carrier`, which its state_dict does not hold
            "carrier": self.collector._carrier.to_dict(),
            "env": {"state": checkpoint.env_state(self.base_env), "module": self.base_env.state_dict()},
        }

    def load_state_dict(self, state: dict) -> None:
        self.loss.load_state_dict(state["loss"])
        self.optim.load_state_dict(state["optim"])
        self.explore.load_state_dict(state["explore"])
        self.target_updater.counter = state["target_updater"]["counter"]
        if self.memory is not None:
            self.memory.load_state_dict(state["memory"])
        self.collector.load_state_dict(state["collector"], strict=False)
        self.collector._carrier.update(state["carrier"])
        self.base_env.load_state_dict(state["env"]["module"])
        checkpoint.load_env_state(self.base_env, state["env"]["state"])


# -- a run --------------------------------------------------------------------------------------------------
def make_trainer(
    config: DQNConfig, make_env: EnvFactory | None = None, make_eval_env: EnvFactory | None = None
) -> Trainer:
    """A run of ``config``, built and seeded: torch's seed, both envs (training ``seed``, evaluation
    ``seed + 10_000``), the :class:`DQN` and its :class:`~dmm_rl.training.Trainer`, with a
    :class:`~dmm_rl.checkpointer.Checkpointer` at ``config.checkpoint_root``. Call ``close()`` when done.

    Args:
        config: the run's settings.
        make_env: builds a fresh, untransformed env with an ``"observation"`` key and a one-hot action;
            default ``GymEnv(config.env_id)``.
        make_eval_env: builds the greedy evaluation and test env; default ``make_env``.
    """
    torch.manual_seed(config.seed)
    make_env = make_env or (lambda: GymEnv(config.env_id))
    base_env, eval_env = make_env(), (make_eval_env or make_env)()
    base_env.set_seed(config.seed)
    eval_env.set_seed(config.seed + 10_000)
    trainer = Trainer(config, DQN(config, base_env), eval_env)
    try:
        meta = {"dims": trainer.agent.dims, "config": fingerprint(config)}
        Checkpointer(trainer, config.checkpoint_root, meta, keep=config.keep_checkpoints)
    except CheckpointError:
        trainer.close()
        raise
    return trainer


def train(
    config: DQNConfig,
    make_env: EnvFactory | None = None,
    make_eval_env: EnvFactory | None = None,
    resume: str | os.PathLike | None = None,
) -> TrainResult:
    """Trains one agent on one seed; stops at ``config.target_return`` (greedy eval mean) or ``max_frames``.

    Args:
        config: the run's settings.
        make_env, make_eval_env: the env factories (see :func:`make_trainer`).
        resume: a checkpoint folder, or a run's checkpoint root (its ``latest``), to continue from; the
            result is the one the run would have given uninterrupted. None starts afresh, which a run with
            ``checkpoint_every`` refuses over an existing checkpoint (and its CSV logs start empty).
    """
    trainer = make_trainer(config, make_env, make_eval_env)
    try:
        if resume is not None:
            trainer.checkpointer.load(resume)
        elif config.checkpoint_every is not None:
            found = checkpoint.latest(config.checkpoint_root)
            if found is not None:
                raise CheckpointError(
                    f"{found}: a checkpoint of this run exists; continue it with resume="
                    f"{str(config.checkpoint_root)!r} (a recipe: --resume DIR), or remove it to start afresh."
                )
            trainer.checkpointer.cut_logs({})
        return trainer.run()
    finally:
        trainer.close()
