"""What configures a run: the settings every algorithm's run shares (:class:`RunConfig`), the DMM's
(:class:`DMMConfig`), and the fingerprint that says whether a checkpoint belongs to a run.

Fields made with :func:`option` only say how a run is watched and kept (logs, progress bar, checkpoints,
its budget, which may be extended): they are left out of the fingerprint. An algorithm's config (e.g.
:class:`dmm_rl.agents.dqn.DQNConfig`) is a ``RunConfig`` with its own hyper-parameters added.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

from dmm_rl import validation
from dmm_rl.kernels import AGGREGATES, KERNELS
from dmm_rl.transforms.predicates import Predicate, terminated_not_truncated
from dmm_rl.transforms.shaping import SHAPINGS

LOGGERS = ("csv", "tensorboard", "wandb")


def option(default, **kwargs):
    """A run option: how a run is watched and kept, not what it computes (left out of its fingerprint)."""
    return field(default=default, metadata={"option": True}, **kwargs)


@dataclass(frozen=True)
class ShieldConfig:
    """The failure memory used as a shield (:class:`~dmm_rl.FailureShield`): an action is refused where
    ``P(s, a) > threshold`` and ``P(s, a) > min_a' P(s, a') + margin``; a refused action is left allowed
    with probability ``probe`` at each collection step, and a refused action that is taken and does not fail
    multiplies the weight of the failures behind the refusal by ``weaken``. The greedy evaluation runs with
    the shield (it is part of the deployed policy), without probes."""

    threshold: float = 0.5
    margin: float = 0.25
    probe: float = 0.05
    weaken: float = 0.5
    # "kernel": the rule on P(s, a) (FailureShield); "rate": on the failure rate near (s, a), failures
    # against the visits there with `prior` pseudo-visits at the run's rate (RateShield; the memory's
    # aggregate must be "sum", and the visits replace the weakening)
    rule: str = "kernel"
    prior: float = 1.0

    def __post_init__(self) -> None:
        owner = "ShieldConfig"
        validation.number(self.threshold, "threshold", owner, ge=0)
        validation.number(self.margin, "margin", owner, ge=0)
        validation.number(self.probe, "probe", owner, ge=0, le=1)
        validation.number(self.weaken, "weaken", owner, gt=0, le=1)
        validation.one_of(self.rule, "rule", owner, ("kernel", "rate"))
        validation.number(self.prior, "prior", owner, gt=0)


KEY_DESIGNS = ("classifier", "contrastive", "nca")


@dataclass(frozen=True)
class KeysConfig:
    """The memory's keys learned from what the agent's states led to (:mod:`dmm_rl.agents.keys`): the
    states labelled danger within ``radius`` steps of a failure, safe farther
    (:class:`~dmm_rl.agents.outcomes.OutcomeLabels`), an encoder ``hidden`` -> ``key_dim`` (unit keys)
    trained on balanced minibatches of ``batch_size``, ``steps_per_frame`` of them per collected frame, and
    handed to the memory (every point keyed again) every ``publish_every`` frames. ``design``:
    ``"classifier"``, the keys are a danger classifier's features (Neural Episodic Control's keys are the
    network's own features; here the network is Intrinsic Fear's classifier, a linear head on the key), or
    ``"contrastive"``, ADVICE's outcome-contrastive keys (a supervised contrastive loss, Khosla et al. 2020,
    at ``temperature``: states of one outcome near each other, far from the other's), or ``"nca"``: a linear
    map, started at ``init_scale`` (the task's own state scale; None: the raw state), trained by
    Neighbourhood Components Analysis (Goldberger et al. 2004) under the memory's own Gaussian kernel: the
    metric in which the kernel's soft nearest neighbours of a state share its outcome (keys not normalised,
    ``key_dim`` and ``hidden`` unused)."""

    design: str = "classifier"
    radius: int = 5
    key_dim: int = 8
    hidden: tuple[int, ...] = (64,)
    lr: float = 1e-3
    batch_size: int = 64
    steps_per_frame: float = 0.125
    publish_every: int = 1000
    temperature: float = 0.1
    buffer_size: int = 50_000
    init_scale: tuple[float, ...] | None = None  # "nca": the linear map's start (keys = s / init_scale)
    # label state-action pairs (ADVICE's labels), the losses' distance with the memory's action term, not
    # states alone (Intrinsic Fear's)
    pairs: bool = False

    def __post_init__(self) -> None:
        owner = "KeysConfig"
        validation.one_of(self.design, "design", owner, KEY_DESIGNS)
        for name in ("radius", "key_dim", "publish_every", "buffer_size"):
            validation.integer(getattr(self, name), name, owner)
        validation.integer(self.batch_size, "batch_size", owner, minimum=2)
        for h in self.hidden:
            validation.integer(h, "hidden", owner)
        validation.number(self.lr, "lr", owner, gt=0)
        validation.number(self.steps_per_frame, "steps_per_frame", owner, gt=0)
        validation.number(self.temperature, "temperature", owner, gt=0)
        for x in self.init_scale or ():
            validation.number(x, "init_scale", owner, gt=0)
        if self.init_scale is not None and self.design != "nca":
            raise ValueError(f"{owner}: init_scale starts the 'nca' design's linear map only.")


@dataclass
class DMMConfig:
    """The failure memory and penalty of DQN-DMM; the defaults are the bounded variant.

    ``P = max_i k_i`` lies in [0, 1], so on a task with a reward of +1 a step (CartPole) every shaped reward
    stays above ``1 - lam > 0`` for ``lam < 1``, and ending an episode early never pays; ``aggregate="sum"``
    is the paper's. ``shaping`` picks the reward's form (:class:`~dmm_rl.DMMReward`; ``lam=0`` shapes
    nothing), ``explore_beta`` the failure-aware exploration, ``steps_before``/``decay`` what the recorder
    adds per failure, ``initial_memory`` a saved memory to start from, ``shield`` the memory as a shield
    on the actions (:class:`ShieldConfig`; discrete actions), ``running_scale`` the memory's metric whitened
    by the observations' running spread (``state_scale`` its start, 1 where None), ``keys`` the memory's
    keys learned from the outcomes of the agent's states (:class:`KeysConfig`).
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
    shield: ShieldConfig | None = None  # mask the actions near recorded failures (None: no shield)
    running_scale: bool = False  # the state scale kept at the observations' running std (RunningStateScale)
    keys: KeysConfig | None = None  # keys learned from the outcomes (None: the states themselves)

    def __post_init__(self) -> None:
        """Every field checked here, as the memory and transforms would check it, so that a bad value is
        refused when the config is made (before any run starts), not in each run's worker."""
        owner = "DMMConfig"
        validation.one_of(self.penalty_at, "penalty_at", owner, ("sample", "collect"))
        validation.one_of(self.shaping, "shaping", owner, SHAPINGS)
        validation.one_of(self.aggregate, "aggregate", owner, AGGREGATES)
        validation.one_of(self.kernel, "kernel", owner, KERNELS)
        validation.number(self.sigma, "sigma", owner, gt=0)
        validation.number(self.lam, "lam", owner, ge=0)
        validation.integer(self.capacity, "capacity", owner)
        validation.integer(self.steps_before, "steps_before", owner)
        validation.number(self.decay, "decay", owner, gt=0, le=1)
        if self.explore_beta is not None:
            validation.number(self.explore_beta, "explore_beta", owner)
        for x in self.state_scale or ():
            validation.number(x, "state_scale", owner, gt=0)
        if self.shield is not None and not isinstance(self.shield, ShieldConfig):
            raise ValueError(f"{owner}: shield must be a ShieldConfig or None, got {self.shield!r}.")
        if self.keys is not None and not isinstance(self.keys, KeysConfig):
            raise ValueError(f"{owner}: keys must be a KeysConfig or None, got {self.keys!r}.")
        if self.keys is not None and (self.state_scale is not None or self.running_scale):
            raise ValueError(
                f"{owner}: learned keys are the geometry: give state_scale=None and running_scale=False."
            )
        if self.keys is not None and self.shield is not None and self.shield.rule == "rate":
            raise ValueError(
                f"{owner}: the rate shield's visits are not keyed: learned keys need rule 'kernel'."
            )
        if self.shield is not None and self.shield.rule == "rate" and self.aggregate != "sum":
            raise ValueError(
                f"{owner}: the rate shield counts the failures near (s, a) against the visits there, so the "
                f"memory's aggregate must be 'sum' (got {self.aggregate!r})."
            )


@dataclass
class RunConfig:
    """The settings of a run that every algorithm shares: the task, the seed, the budget, the evaluation
    schedule, what a failure is, the DMM (None: the plain algorithm) and the run options."""

    env_id: str = "CartPole-v1"  # a gymnasium id, used when train() gets no env factory
    seed: int = 0
    max_frames: int = option(50_000)  # env steps of training at most (a run may be extended)
    frames_per_batch: int = 256  # env steps per collection
    eval_every: int = 2000  # env steps between greedy evaluations
    eval_episodes: int = 5
    target_return: float | None = 475.0  # stop when the greedy eval mean reaches it; None: never
    test_episodes: int = 10  # the paper's final greedy test
    failure: Predicate = terminated_not_truncated  # what a training failure is: the run counts them
    dmm: DMMConfig | None = None  # None: the plain algorithm
    name: str | None = None  # the agent's name in results; default "<algorithm>" or "dmm"
    num_threads: int = 1  # torch threads: small nets run fastest on one, and seeds run in parallel
    async_collection: bool = (
        False  # collect the next batch in a worker process while learning (one batch lag)
    )
    fused_adam: bool = False  # torch's fused Adam kernel: faster, equal to Adam to float rounding
    compile: bool = (
        False  # torch.compile the gradient step (runs.update.GradientStep): faster, to float rounding
    )
    flush_denormal: bool = option(
        True  # denormal floats flushed to zero while training: the eager Adam's speed, the same values
    )
    logger: str = option("csv")  # "csv", "tensorboard" or "wandb" (torchrl.record.loggers)
    log_dir: str | None = option("results/logs")  # logs; None: no logging
    exp_name: str | None = option(None)  # default: "<agent>_seed<seed>"
    progress: bool = option(True)
    checkpoint_every: int | None = option(None)  # env steps between checkpoints (and one at the end)
    checkpoint_dir: str | None = option(None)  # default "results/checkpoints/<run_name>"
    keep_checkpoints: int = option(1)  # complete checkpoints kept on disk, the newest ones
    # the task's kernel by which a failure counts as a repeat of one met before (dmm_rl.runs.repeats);
    # None: repeats are not counted. A measure, not a setting: it changes nothing the run computes.
    repeat_kernel: DMMConfig | None = option(None)

    algorithm = "dqn"  # the plain agent's name (a class attribute, not a field)

    @property
    def agent(self) -> str:
        return self.name or (self.algorithm if self.dmm is None else "dmm")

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
        owner = type(self).__name__
        for name in ("max_frames", "frames_per_batch", "eval_every", "eval_episodes", "num_threads"):
            validation.integer(getattr(self, name), name, owner)
        validation.integer(self.keep_checkpoints, "keep_checkpoints", owner)
        if self.checkpoint_every is not None:
            validation.integer(self.checkpoint_every, "checkpoint_every", owner)
        validation.one_of(self.logger, "logger", owner, LOGGERS)
        if self.dmm is not None and self.dmm.keys is not None and self.algorithm != "dqn":
            raise ValueError(
                f"{owner}: learned keys (dmm.keys) are trained by the DQN agents only, not by "
                f"{self.algorithm!r}: give dmm.keys=None."
            )
        if self.async_collection and self.dmm is not None and self.dmm.keys is not None:
            raise ValueError(
                f"{owner}: learned keys are trained on the states the learner's process collects: run it "
                "with async_collection=False."
            )
        if self.async_collection and self.dmm is not None and self.dmm.shield is not None:
            raise ValueError(
                f"{owner}: a shield weakens the failures the world contradicts in the collecting process's "
                "memory, which an asynchronous run's learner would not see: run it with "
                "async_collection=False."
            )
        if not callable(self.failure):
            raise ValueError(f"{owner}: failure must be a predicate (callable), got {self.failure!r}.")


def as_data(value):
    """A setting as JSON-ready data: dataclasses as dicts of their fields, tuples as lists, callables by
    their qualified name."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: as_data(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, (list, tuple)):
        return [as_data(v) for v in value]
    if isinstance(value, dict):
        return {str(k): as_data(v) for k, v in value.items()}
    if callable(value):
        return f"{getattr(value, '__module__', '?')}.{getattr(value, '__name__', type(value).__name__)}"
    return value


def fingerprint(config: RunConfig) -> dict:
    """The settings that make a run what it is, JSON-ready (callables by name); a checkpoint can only be
    continued with the same ones. :func:`option` fields are left out."""
    fields = dataclasses.fields(config)
    return {f.name: as_data(getattr(config, f.name)) for f in fields if not f.metadata.get("option")}


def settings(config: RunConfig) -> dict:
    """A run's whole settings as data, options included, under the name of its config class (what a
    results file records, so that a raw run says what it is a run of)."""
    return {"config": type(config).__name__, **as_data(config)}
