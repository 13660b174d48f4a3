"""DQN and DQN-DMM from TorchRL parts: one config, one training loop.

The two agents differ only in the transforms added: DQN-DMM puts a :class:`~dmm_rl.FailureRecorder` in the
training env and a :class:`~dmm_rl.DMMReward` in the replay buffer (penalty at sample time, the default) or
in the env (penalty at collection time). Everything else is TorchRL: ``QValueActor`` over an ``MLP``,
``EGreedyModule``, ``Collector``, ``TensorDictReplayBuffer`` over ``LazyTensorStorage``, ``DQNLoss``,
``HardUpdate``, ``Adam`` and a ``CSVLogger``.
"""

from __future__ import annotations

import dataclasses
import math
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import Compose, EnvBase, GymEnv, RewardSum, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MLP, EGreedyModule, QValueActor
from torchrl.objectives import DQNLoss, HardUpdate
from torchrl.record.loggers.csv import CSVLogger
from tqdm.auto import tqdm

from dmm_rl.memory import FailureMemory
from dmm_rl.transforms import DMMReward, FailureRecorder, Predicate, terminated_not_truncated

EnvFactory = Callable[[], EnvBase]


@dataclass
class DMMConfig:
    """The failure memory and penalty of DQN-DMM.

    The defaults are the bounded variant that cannot fall into the early-termination trap on a task with a
    reward of +1 per step (CartPole): ``P = max_i k_i`` lies in [0, 1], so with ``lam < 1`` every shaped
    reward stays above ``1 - lam > 0`` and ending an episode never pays. ``aggregate="sum"`` is the paper's.
    """

    sigma: float = 0.3  # in units of the scaled state
    lam: float = 0.5  # penalty weight lambda
    aggregate: str = "max"  # "sum" (paper, eq. 1), "max" or "noisy_or" (bounded)
    state_scale: tuple[float, ...] | None = None  # None: raw distance (paper)
    capacity: int = 100_000  # ring buffer size
    penalty_at: str = "sample"  # "sample": in the replay buffer; "collect": in the env
    predicate: Predicate | None = None  # what a failure is; None: terminated and not truncated
    initial_memory: str | None = None  # a saved FailureMemory to start from (earlier runs, imported logs)

    def __post_init__(self) -> None:
        if self.penalty_at not in ("sample", "collect"):
            raise ValueError(f"DMMConfig: penalty_at must be 'sample' or 'collect', got {self.penalty_at!r}.")


@dataclass
class DQNConfig:
    """Everything a run needs. The defaults are SB3 rl-zoo's tuned CartPole-v1 DQN, translated by what the
    settings do (SB3 refreshes its target once per training block of 128 gradient steps)."""

    env_id: str = "CartPole-v1"  # a gymnasium id, used when train() gets no env factory
    seed: int = 0
    max_frames: int = 50_000  # env steps of training at most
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
    dmm: DMMConfig | None = None  # None: plain DQN
    name: str | None = None  # the agent's name in results; default "dqn" or "dmm"
    log_dir: str | None = "results/logs"  # CSV logs; None: no logging
    exp_name: str | None = None  # default: "<agent>_seed<seed>"
    progress: bool = True
    num_threads: int = 1  # torch threads: small nets run fastest on one, and seeds run in parallel

    @property
    def agent(self) -> str:
        return self.name or ("dqn" if self.dmm is None else "dmm")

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
        )
        for name in positive:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
                raise ValueError(f"DQNConfig: {name} must be a positive int, got {value!r}.")
        if not (0 <= self.eps_end <= self.eps_init <= 1):
            raise ValueError(
                f"DQNConfig: need 0 <= eps_end <= eps_init <= 1, got {self.eps_end}, {self.eps_init}."
            )
        if not (0 < self.gamma <= 1) or not (self.lr > 0):
            raise ValueError(f"DQNConfig: need 0 < gamma <= 1 and lr > 0, got {self.gamma}, {self.lr}.")


@dataclass
class TrainResult:
    """What a run measured. ``frames_to_solve`` is None when the target return was never reached."""

    agent: str
    seed: int
    frames: int
    frames_to_solve: int | None
    eval_history: list[tuple[int, float]] = field(default_factory=list)  # (frames, greedy mean return)
    train_episodes: list[tuple[int, float]] = field(default_factory=list)  # (frames at end, env return)
    test_returns: list[float] = field(default_factory=list)
    failures: int = 0  # terminated-not-truncated episodes met in training
    losses: list[float] = field(default_factory=list)  # mean loss per training block
    wall_time_s: float = 0.0  # training and periodic evaluation
    env_steps_per_s: float = 0.0  # training throughput: frames per second of collection and updates
    actor: torch.nn.Module | None = field(default=None, repr=False)
    memory: FailureMemory | None = field(default=None, repr=False)

    def to_dict(self) -> dict:
        """A JSON-ready dict (without the actor and memory modules)."""
        return {
            f.name: getattr(self, f.name)
            for f in dataclasses.fields(self)
            if f.name not in ("actor", "memory")
        }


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
    }
    if dmm.initial_memory is not None:
        return FailureMemory.load(dmm.initial_memory, **dims, **kernel)
    return FailureMemory(**dims, **kernel)


def make_training_env(base: EnvBase, dmm: DMMConfig | None, memory: FailureMemory | None) -> TransformedEnv:
    """``base`` with the env return tracked (RewardSum, before any penalty) and, for DQN-DMM, the recorder
    (and the reward transform when the penalty is computed at collection time)."""
    transforms = [RewardSum(in_keys=["reward"], out_keys=["episode_reward"])]
    if dmm is not None:
        transforms.append(FailureRecorder(memory, dmm.predicate))
        if dmm.penalty_at == "collect":
            transforms.append(DMMReward(memory, dmm.lam))
    return TransformedEnv(base, Compose(*transforms))


def make_actor(env: EnvBase, hidden: tuple[int, ...]) -> QValueActor:
    """A Q-network (MLP with ReLU) wrapped as TorchRL's greedy ``QValueActor``."""
    net = MLP(out_features=env.action_spec.shape[-1], num_cells=list(hidden), activation_class=torch.nn.ReLU)
    return QValueActor(net, in_keys=["observation"], spec=env.action_spec)


@torch.no_grad()
def evaluate(env: EnvBase, actor: torch.nn.Module, episodes: int, max_steps: int = 100_000) -> list[float]:
    """Returns of greedy episodes: ``episodes`` rollouts, each giving one return per sub-env of a batched env
    (a batched eval env runs until its first sub-env is done, so give its sub-envs one episode length)."""
    returns = []
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(episodes):
            rollout = env.rollout(max_steps, actor, break_when_any_done=True)
            returns += rollout["next", "reward"].sum(dim=rollout.ndim - 1).flatten().tolist()
    return returns


def train(
    config: DQNConfig, make_env: EnvFactory | None = None, make_eval_env: EnvFactory | None = None
) -> TrainResult:
    """Trains one agent on one seed; stops at ``config.target_return`` (greedy eval mean) or ``max_frames``.

    Args:
        config: the run's settings.
        make_env: builds a fresh, untransformed env with an ``"observation"`` key and a one-hot action;
            default ``GymEnv(config.env_id)``.
        make_eval_env: builds the greedy evaluation and test env; default ``make_env``.
    """
    torch.manual_seed(config.seed)
    threads = torch.get_num_threads()
    torch.set_num_threads(config.num_threads)
    make_env = make_env or (lambda: GymEnv(config.env_id))
    dmm = config.dmm
    base_env, eval_env = make_env(), (make_eval_env or make_env)()
    base_env.set_seed(config.seed)
    eval_env.set_seed(config.seed + 10_000)
    memory = make_memory(dmm, base_env) if dmm is not None else None
    env = make_training_env(base_env, dmm, memory)

    actor = make_actor(env, config.hidden)
    explore = EGreedyModule(env.action_spec, config.eps_init, config.eps_end, config.eps_decay_frames)
    collector = Collector(
        env,
        TensorDictSequential(actor, explore),
        frames_per_batch=config.frames_per_batch,
        total_frames=math.ceil(config.max_frames / config.frames_per_batch) * config.frames_per_batch,
        init_random_frames=math.ceil(config.learning_starts / config.frames_per_batch)
        * config.frames_per_batch,
        auto_register_policy_transforms=False,
        track_traj_ids=False,
    )
    # One draw per training block: uniform sampling with replacement makes it the same as
    # `updates_per_batch` separate draws, and the buffer's transforms (the DMM penalty) run once per block.
    block_size = config.batch_size * config.updates_per_batch
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(config.buffer_size), batch_size=block_size)
    if dmm is not None and dmm.penalty_at == "sample":
        buffer.append_transform(DMMReward(memory, dmm.lam))
    loss = DQNLoss(actor, loss_function=config.loss_function, delay_value=True, double_dqn=config.double_dqn)
    loss.make_value_estimator(gamma=config.gamma)
    target_updater = HardUpdate(loss, value_network_update_interval=config.target_update_every - 1)
    optim = torch.optim.Adam(loss.parameters(), lr=config.lr)
    exp_name = config.exp_name or f"{config.agent}_seed{config.seed}"
    logger = CSVLogger(exp_name, log_dir=config.log_dir) if config.log_dir else None

    result = TrainResult(agent=config.agent, seed=config.seed, frames=0, frames_to_solve=None)
    bar = tqdm(total=config.max_frames, desc=exp_name, disable=not config.progress, unit="frame", leave=False)
    start, next_eval, eval_time = time.perf_counter(), config.eval_every, 0.0
    try:
        for data in collector:
            data = data.reshape(-1)
            buffer.extend(data)
            result.frames += data.numel()
            explore.step(data.numel())
            done = data["next", "done"].squeeze(-1)
            for ret in data["next", "episode_reward"][done].flatten().tolist():
                result.train_episodes.append((result.frames, ret))
                _log(logger, "train/episode_return", ret, result.frames)
            result.failures += int(terminated_not_truncated(data).sum())

            if result.frames >= config.learning_starts:
                block_loss, samples = 0.0, buffer.sample()
                if memory is not None:  # the mean shaping the block trained on (reward - env_reward)
                    shaping = samples["next", "reward"] - samples["next", "env_reward"]
                    _log(logger, "dmm/mean_shaping", float(shaping.mean()), result.frames)
                for batch in samples.split(config.batch_size):
                    loss_value = loss(batch)["loss"]
                    optim.zero_grad(set_to_none=True)
                    loss_value.backward()
                    torch.nn.utils.clip_grad_norm_(loss.parameters(), config.grad_clip)
                    optim.step()
                    target_updater.step()
                    block_loss += loss_value.detach()
                result.losses.append(float(block_loss) / config.updates_per_batch)
                _log(logger, "train/loss", result.losses[-1], result.frames)
            _log(logger, "train/epsilon", float(explore.eps), result.frames)
            if memory is not None:
                _log(logger, "dmm/failures_in_memory", len(memory), result.frames)

            bar.update(data.numel())
            if result.frames >= next_eval:
                next_eval += config.eval_every
                eval_start = time.perf_counter()
                mean_return = statistics.fmean(evaluate(eval_env, actor, config.eval_episodes))
                eval_time += time.perf_counter() - eval_start
                result.eval_history.append((result.frames, mean_return))
                _log(logger, "eval/return", mean_return, result.frames)
                bar.set_postfix(eval=f"{mean_return:.0f}", failures=result.failures)
                if config.target_return is not None and mean_return >= config.target_return:
                    result.frames_to_solve = result.frames
                    break
            if result.frames >= config.max_frames:
                break
        result.wall_time_s = time.perf_counter() - start
        result.env_steps_per_s = result.frames / (result.wall_time_s - eval_time)
        result.test_returns = evaluate(eval_env, actor, config.test_episodes)
    finally:
        bar.close()
        collector.shutdown()
        eval_env.close()
        torch.set_num_threads(threads)
    result.actor, result.memory = actor, memory
    return result


def _log(logger: CSVLogger | None, name: str, value: float, step: int) -> None:
    if logger is not None:
        logger.log_scalar(name, value, step=step)
