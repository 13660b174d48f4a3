"""DQN and DQN-DMM from TorchRL parts: one config, one training loop.

The two agents differ only in the transforms added: DQN-DMM puts a :class:`~dmm_rl.FailureRecorder` in the
training env and a :class:`~dmm_rl.DMMReward` in the replay buffer (penalty at sample time, the default) or
in the env (penalty at collection time). Everything else is TorchRL: ``QValueActor`` over an ``MLP``,
``EGreedyModule``, ``Collector``, ``TensorDictReplayBuffer`` over ``LazyTensorStorage``, ``DQNLoss``,
``HardUpdate``, ``Adam`` and a ``CSVLogger``. A :class:`Trainer` holds the pieces and the loop; with
``checkpoint_every`` it saves crash-safe checkpoints (:mod:`dmm_rl.checkpoint`), and
``train(..., resume=DIR)`` continues a run from one, bit for bit on CPU.
"""

from __future__ import annotations

import dataclasses
import math
import os
import statistics
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import Compose, EnvBase, GymEnv, RewardSum, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MLP, EGreedyModule
from torchrl.objectives import DQNLoss, HardUpdate
from torchrl.record.loggers.csv import CSVLogger
from tqdm.auto import tqdm

from dmm_rl import checkpoint
from dmm_rl.checkpoint import CheckpointError
from dmm_rl.exploration import FailureAwareEGreedy
from dmm_rl.greedy import FirstMaxQValueActor
from dmm_rl.memory import FailureMemory
from dmm_rl.transforms import (
    SHAPINGS,
    DMMReward,
    FailureRecorder,
    Predicate,
    terminated_not_truncated,
)

EnvFactory = Callable[[], EnvBase]


@dataclass
class DMMConfig:
    """The failure memory and penalty of DQN-DMM.

    The defaults are the bounded variant that cannot fall into the early-termination trap on a task with a
    reward of +1 per step (CartPole): ``P = max_i k_i`` lies in [0, 1], so with ``lam < 1`` every shaped
    reward stays above ``1 - lam > 0`` and ending an episode never pays. ``aggregate="sum"`` is the paper's.

    The variants: ``shaping`` picks the reward's form (:class:`~dmm_rl.DMMReward`: the paper's penalty, the
    action-contrastive one or potential-based shaping; ``lam=0`` shapes nothing); ``explore_beta`` replaces
    epsilon-greedy's uniform exploratory draw by the failure-aware one
    (:class:`~dmm_rl.exploration.FailureAwareEGreedy`); ``steps_before`` and ``decay`` record the steps
    before each failure too, discounted (:class:`~dmm_rl.FailureRecorder`); ``initial_memory`` warm-starts
    the memory.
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
    predicate: Predicate | None = None  # what a failure is; None: terminated and not truncated
    steps_before: int = 1  # record the failing step and the steps_before - 1 before it
    decay: float = 1.0  # the weight of the step j back: decay ** j
    initial_memory: str | None = None  # a saved FailureMemory to start from (earlier runs, imported logs)

    def __post_init__(self) -> None:
        if self.penalty_at not in ("sample", "collect"):
            raise ValueError(f"DMMConfig: penalty_at must be 'sample' or 'collect', got {self.penalty_at!r}.")
        if self.shaping not in SHAPINGS:
            raise ValueError(f"DMMConfig: shaping must be one of {SHAPINGS}, got {self.shaping!r}.")
        if self.lam < 0 or (self.explore_beta is not None and not math.isfinite(self.explore_beta)):
            raise ValueError(
                f"DMMConfig: need lam >= 0 and a finite explore_beta, got {self.lam}, {self.explore_beta}."
            )

    @property
    def shapes_reward(self) -> bool:
        """Whether a DMMReward shapes the reward (``lam > 0``)."""
        return self.lam > 0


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
    checkpoint_every: int | None = None  # env steps between checkpoints (and one at the end); None: none
    checkpoint_dir: str | None = None  # this run's checkpoint root; default "results/checkpoints/<run_name>"
    keep_checkpoints: int = 1  # complete checkpoints kept on disk, the newest ones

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
        optional = ("checkpoint_every",)
        for name in positive + optional:
            value = getattr(self, name)
            if value is None and name in optional:
                continue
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
        "kernel": dmm.kernel,
    }
    if dmm.initial_memory is not None:
        return FailureMemory.load(dmm.initial_memory, **dims, **kernel)
    return FailureMemory(**dims, **kernel)


def make_training_env(
    base: EnvBase, dmm: DMMConfig | None, memory: FailureMemory | None, gamma: float = 0.99
) -> TransformedEnv:
    """``base`` with the env return tracked (RewardSum, before any penalty) and, for DQN-DMM, the recorder
    (and the reward transform when the penalty is computed at collection time)."""
    transforms = [RewardSum(in_keys=["reward"], out_keys=["episode_reward"])]
    if dmm is not None:
        transforms.append(
            FailureRecorder(memory, dmm.predicate, steps_before=dmm.steps_before, decay=dmm.decay)
        )
        if dmm.penalty_at == "collect" and dmm.shapes_reward:
            transforms.append(make_reward_transform(dmm, memory, gamma))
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


class Trainer:
    """One run of DQN or DQN-DMM: its pieces, built in order, and the training loop over them.

    :meth:`state_dict` / :meth:`load_state_dict` hold everything the loop needs to continue bit for bit on
    CPU except the replay buffer's contents; :meth:`save_checkpoint` / :meth:`load_checkpoint` put both (the
    buffer with TorchRL's ``dumps`` / ``loads``) in a crash-safe checkpoint folder
    (:mod:`dmm_rl.checkpoint`). :func:`train` is the entry point; call :meth:`close` when done.

    Args:
        config: the run's settings.
        make_env: builds a fresh, untransformed env with an ``"observation"`` key and a one-hot action;
            default ``GymEnv(config.env_id)``.
        make_eval_env: builds the greedy evaluation and test env; default ``make_env``.
    """

    def __init__(
        self, config: DQNConfig, make_env: EnvFactory | None = None, make_eval_env: EnvFactory | None = None
    ) -> None:
        self.config = c = config
        torch.manual_seed(c.seed)
        self._threads = torch.get_num_threads()
        torch.set_num_threads(c.num_threads)
        make_env = make_env or (lambda: GymEnv(c.env_id))
        self.base_env, self.eval_env = make_env(), (make_eval_env or make_env)()
        self.base_env.set_seed(c.seed)
        self.eval_env.set_seed(c.seed + 10_000)
        self.memory = make_memory(c.dmm, self.base_env) if c.dmm is not None else None
        self.env = make_training_env(self.base_env, c.dmm, self.memory, c.gamma)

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
        if c.dmm is not None and c.dmm.penalty_at == "sample" and c.dmm.shapes_reward:
            self.buffer.append_transform(make_reward_transform(c.dmm, self.memory, c.gamma))
        self.loss = DQNLoss(
            self.actor, loss_function=c.loss_function, delay_value=True, double_dqn=c.double_dqn
        )
        self.loss.make_value_estimator(gamma=c.gamma)
        # torchrl >= 0.15: HardUpdate copies every `value_network_update_interval` step() calls
        self.target_updater = HardUpdate(self.loss, value_network_update_interval=c.target_update_every)
        self.optim = torch.optim.Adam(self.loss.parameters(), lr=c.lr)
        self.logger = CSVLogger(c.run_name, log_dir=c.log_dir) if c.log_dir else None

        self.result = TrainResult(agent=c.agent, seed=c.seed, frames=0, frames_to_solve=None)
        self.next_eval, self.next_checkpoint = c.eval_every, c.checkpoint_every
        self.eval_time = self.checkpoint_time = 0.0  # seconds, left out of the throughput
        if c.checkpoint_every is not None:  # fail now rather than at the first save
            try:
                for env in (self.base_env, self.eval_env):
                    checkpoint.check_env_state(env)
            except CheckpointError:
                self.close()
                raise

    def run(self) -> TrainResult:
        """Trains until the greedy target or ``max_frames`` (from where a loaded checkpoint left off), saving
        checkpoints on the way when ``config.checkpoint_every`` is set, then runs the final greedy test."""
        c, result, memory, loss, optim = self.config, self.result, self.memory, self.loss, self.optim
        bar = tqdm(
            total=c.max_frames,
            initial=result.frames,
            desc=c.run_name,
            unit="frame",
            leave=False,
            disable=not c.progress,
        )
        start = time.perf_counter() - result.wall_time_s  # a resumed run goes on counting its time
        try:
            for data in () if self.finished else self.collector:
                data = data.reshape(-1)
                self.buffer.extend(data)
                result.frames += data.numel()
                self.explore.step(data.numel())
                done = data["next", "done"].squeeze(-1)
                for ret in data["next", "episode_reward"][done].flatten().tolist():
                    result.train_episodes.append((result.frames, ret))
                    self._log("train/episode_return", ret)
                result.failures += int(terminated_not_truncated(data).sum())

                if result.frames >= c.learning_starts:
                    block_loss, samples = 0.0, self.buffer.sample()
                    if "env_reward" in samples["next"].keys():  # the mean shaping the block trained on
                        shaping = samples["next", "reward"] - samples["next", "env_reward"]
                        self._log("dmm/mean_shaping", float(shaping.mean()))
                    for batch in samples.split(c.batch_size):
                        loss_value = loss(batch)["loss"]
                        optim.zero_grad(set_to_none=True)
                        loss_value.backward()
                        torch.nn.utils.clip_grad_norm_(loss.parameters(), c.grad_clip)
                        optim.step()
                        self.target_updater.step()
                        block_loss += loss_value.detach()
                    result.losses.append(float(block_loss) / c.updates_per_batch)
                    self._log("train/loss", result.losses[-1])
                self._log("train/epsilon", float(self.explore.eps))
                if memory is not None:
                    self._log("dmm/failures_in_memory", len(memory))

                bar.update(data.numel())
                if result.frames >= self.next_eval:
                    self.next_eval += c.eval_every
                    eval_start = time.perf_counter()
                    mean_return = statistics.fmean(evaluate(self.eval_env, self.actor, c.eval_episodes))
                    self.eval_time += time.perf_counter() - eval_start
                    result.eval_history.append((result.frames, mean_return))
                    self._log("eval/return", mean_return)
                    bar.set_postfix(eval=f"{mean_return:.0f}", failures=result.failures)
                    if c.target_return is not None and mean_return >= c.target_return:
                        result.frames_to_solve = result.frames

                result.wall_time_s = time.perf_counter() - start
                due = c.checkpoint_every is not None and result.frames >= self.next_checkpoint
                if due or (c.checkpoint_every is not None and self.finished):
                    while self.next_checkpoint <= result.frames:
                        self.next_checkpoint += c.checkpoint_every
                    save_start = time.perf_counter()
                    self.save_checkpoint()
                    self.checkpoint_time += time.perf_counter() - save_start
                if self.finished:
                    break
            result.wall_time_s = time.perf_counter() - start
            busy = result.wall_time_s - self.eval_time - self.checkpoint_time
            result.env_steps_per_s = result.frames / busy if busy > 0 else 0.0
            result.test_returns = evaluate(self.eval_env, self.actor, c.test_episodes)
        finally:
            bar.close()
        result.actor, result.memory = self.actor, self.memory
        return result

    @property
    def finished(self) -> bool:
        """Training is over: the target was reached, or ``max_frames`` were collected."""
        return self.result.frames_to_solve is not None or self.result.frames >= self.config.max_frames

    def close(self) -> None:
        """Stops the collector, closes the eval env and gives back torch's thread count."""
        self.collector.shutdown()
        self.eval_env.close()
        torch.set_num_threads(self._threads)

    def _log(self, name: str, value: float) -> None:
        if self.logger is not None:
            self.logger.log_scalar(name, value, step=self.result.frames)

    # -- state ----------------------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """The run's state as tensors, numbers, strings and bytes: Q-network and target network (the loss),
        optimizer, exploration (eps), target-update counter, failure memory, the collector's counters and its
        carrier (the current observation and episode sums), both envs' internal state (see
        :func:`dmm_rl.checkpoint.env_state`), the loop's counters and results, the CSV logs' lengths and the
        global RNG states. The replay buffer's contents are not in it (:meth:`save_checkpoint` adds them)."""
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
            "carrier": self.collector._carrier.to_dict(),
            "env": {"state": checkpoint.env_state(self.base_env), "module": self.base_env.state_dict()},
            "eval_env": {"state": checkpoint.env_state(self.eval_env), "module": self.eval_env.state_dict()},
            "loop": {
                "next_eval": self.next_eval,
                "next_checkpoint": self.next_checkpoint,
                "eval_time": self.eval_time,
                "checkpoint_time": self.checkpoint_time,
            },
            "result": self.result.to_dict(),
            "logs": self._log_lengths(),
            "rng": checkpoint.rng_state(),
        }

    def load_state_dict(self, state: dict) -> None:
        """Restores :meth:`state_dict` into this trainer (built with the same config and env factories)."""
        self.loss.load_state_dict(state["loss"])
        self.optim.load_state_dict(state["optim"])
        self.explore.load_state_dict(state["explore"])
        self.target_updater.counter = state["target_updater"]["counter"]
        if self.memory is not None:
            self.memory.load_state_dict(state["memory"])
        self.collector.load_state_dict(state["collector"], strict=False)
        self.collector._carrier.update(state["carrier"])
        for env, saved in ((self.base_env, state["env"]), (self.eval_env, state["eval_env"])):
            env.load_state_dict(saved["module"])
            checkpoint.load_env_state(env, saved["state"])
        loop = state["loop"]
        self.next_eval, self.next_checkpoint = loop["next_eval"], loop["next_checkpoint"]
        self.eval_time, self.checkpoint_time = loop["eval_time"], loop["checkpoint_time"]
        for name, value in state["result"].items():
            setattr(self.result, name, value)
        self._cut_logs(state["logs"])
        checkpoint.set_rng_state(state["rng"])

    def save_checkpoint(self) -> Path:
        """Writes ``<checkpoint_root>/ckpt-<frames>`` atomically and points ``latest`` at it (keeping
        ``config.keep_checkpoints``); returns its folder."""
        for file in self._log_lengths():  # the logs' lengths in the checkpoint must be on disk too
            with open(self._log_dir() / file, "rb") as f:
                os.fsync(f.fileno())

        def write(folder: Path) -> None:
            checkpoint.save_torch(self.state_dict(), folder / "state.pt")
            if len(self.buffer):
                self.buffer.dumps(folder / "buffer")

        meta = {"frames": self.result.frames, "dims": self._dims(), "config": fingerprint(self.config)}
        root, keep = self.config.checkpoint_root, self.config.keep_checkpoints
        return checkpoint.save(root, self.result.frames, write, meta, keep=keep)

    def load_checkpoint(self, path: str | os.PathLike) -> Path:
        """Continues from a checkpoint: ``path`` is a checkpoint folder or a root with a ``latest`` pointer.

        Checks the files (sizes, checksums, format version), then the env's dims and the settings; raises a
        :class:`~dmm_rl.checkpoint.CheckpointError` naming the file when any does not fit. Returns the folder.
        """
        folder, manifest = checkpoint.open_checkpoint(path)
        where, meta = folder / checkpoint.MANIFEST, manifest["meta"]
        if meta.get("dims") != self._dims():
            raise CheckpointError(
                f"{where}: saved for an env with dims {meta.get('dims')}, this run's env has {self._dims()}."
            )
        saved, mine = meta.get("config", {}), fingerprint(self.config)
        changed = sorted(k for k in saved.keys() | mine.keys() if saved.get(k) != mine.get(k))
        if changed:
            diff = "; ".join(f"{k}: saved {saved.get(k)!r}, now {mine.get(k)!r}" for k in changed)
            raise CheckpointError(f"{where}: saved with other settings ({diff}).")
        state_file = folder / "state.pt"
        state = checkpoint.load_torch(state_file)
        try:
            if (folder / "buffer").is_dir():
                self.buffer.loads(folder / "buffer")
            self.load_state_dict(state)
        except CheckpointError:
            raise
        except Exception as err:  # noqa: BLE001 - a file that passed its checksum but does not fit this run
            reason = f"{type(err).__name__}: {err}"
            raise CheckpointError(f"{state_file}: does not fit this run ({reason}).") from None
        return folder

    def start_logs_empty(self) -> None:
        """Removes this run's old CSV scalar logs, so that they hold this run's lines only."""
        self._cut_logs({})

    def _dims(self) -> dict:
        return {
            "observation": int(self.env.observation_spec["observation"].shape[-1]),
            "action": int(self.env.action_spec.shape[-1]),
        }

    def _log_dir(self) -> Path:
        return Path(self.logger.experiment.log_dir) / "scalars"

    def _log_lengths(self) -> dict[str, int]:
        """Bytes in each CSV scalar log of this run (every line is flushed as it is logged)."""
        if self.logger is None:
            return {}
        folder = self._log_dir()
        return {p.relative_to(folder).as_posix(): p.stat().st_size for p in sorted(folder.rglob("*.csv"))}

    def _cut_logs(self, lengths: dict[str, int]) -> None:
        """Cuts each CSV log back to ``lengths`` (and removes those not in it): the lines logged after a
        checkpoint are logged again by the resumed run, so they must not stay twice."""
        for name, size in self._log_lengths().items():
            path = self._log_dir() / name
            if name not in lengths:
                path.unlink()
            elif size < lengths[name]:
                message = f"{path}: {size} bytes, shorter than the {lengths[name]} at the checkpoint."
                warnings.warn(message, stacklevel=2)
            else:
                os.truncate(path, lengths[name])


def fingerprint(config: DQNConfig) -> dict:
    """The settings that make a run what it is, JSON-ready (callables by name); a checkpoint can only be
    continued with the same ones. ``max_frames`` (a run may be extended), progress and checkpoint options
    are left out."""
    free = ("max_frames", "progress", "checkpoint_every", "checkpoint_dir", "keep_checkpoints")

    def plain(value):
        if dataclasses.is_dataclass(value):
            return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
        if isinstance(value, (list, tuple)):
            return [plain(v) for v in value]
        if callable(value):
            return f"{getattr(value, '__module__', '?')}.{getattr(value, '__name__', type(value).__name__)}"
        return value

    return {k: v for k, v in plain(config).items() if k not in free}


def train(
    config: DQNConfig,
    make_env: EnvFactory | None = None,
    make_eval_env: EnvFactory | None = None,
    resume: str | os.PathLike | None = None,
) -> TrainResult:
    """Trains one agent on one seed; stops at ``config.target_return`` (greedy eval mean) or ``max_frames``.

    Args:
        config: the run's settings.
        make_env: builds a fresh, untransformed env with an ``"observation"`` key and a one-hot action;
            default ``GymEnv(config.env_id)``.
        make_eval_env: builds the greedy evaluation and test env; default ``make_env``.
        resume: a checkpoint folder, or a run's checkpoint root (its ``latest``), to continue from; the
            result is the one the run would have given uninterrupted. None starts afresh, which a run with
            ``checkpoint_every`` refuses over an existing checkpoint (and its CSV logs start empty).
    """
    trainer = Trainer(config, make_env, make_eval_env)
    try:
        if resume is not None:
            trainer.load_checkpoint(resume)
        elif config.checkpoint_every is not None:
            found = checkpoint.latest(config.checkpoint_root)
            if found is not None:
                raise CheckpointError(
                    f"{found}: a checkpoint of this run exists; continue it with resume="
                    f"{str(config.checkpoint_root)!r} (a recipe: --resume DIR), or remove it to start afresh."
                )
            trainer.start_logs_empty()
        return trainer.run()
    finally:
        trainer.close()
