"""A run of any algorithm, built and trained: seeding, both envs, the agent, its Trainer and Checkpointer.

An algorithm module gives an agent class ``Agent(config, base_env)`` (:class:`dmm_rl.agents.dqn.DQN`,
:class:`dmm_rl.agents.sac.SAC`); :func:`build` and :func:`train` do the rest the same way for all of them.
"""

from __future__ import annotations

import os
from collections.abc import Callable

import torch
from torchrl.envs import EnvBase, GymEnv, TransformedEnv

from dmm_rl.runs import checkpoint
from dmm_rl.runs.async_collection import AsyncCollection
from dmm_rl.runs.checkpoint import CheckpointError
from dmm_rl.runs.checkpointer import Checkpointer, collection_state, load_collection_state
from dmm_rl.runs.config import RunConfig, fingerprint
from dmm_rl.runs.training import Trainer, TrainResult
from dmm_rl.runs.vector import GymFactory, float32_observations

EnvFactory = Callable[[], EnvBase]


class Agent:
    """What the run layer needs of an algorithm's pieces: a subclass builds ``env`` (the training env over
    ``base_env``), ``memory`` (None without DMM), ``actor``, ``collector``, ``buffer``, ``loss`` and ``optim``
    and defines ``learn(batch, frames) -> logs`` (the batch as the collector gave it: ``[time]``, or
    ``[envs, time]`` from several envs); this base gives their dims and their state."""

    @property
    def dims(self) -> dict:
        return {
            "observation": int(self.env.observation_spec["observation"].shape[-1]),
            "action": int(self.env.action_spec.shape[-1]),
        }

    def state_dict(self) -> dict:
        """Everything but the replay buffer's contents: the loss's networks (and targets), the optimizer,
        the memory (and a rate shield's visits), the collector's counters and current observation, the
        training env's internal state, and what :meth:`extra_state` adds."""
        return {
            "loss": self.loss.state_dict(),
            "optim": self.optim.state_dict(),
            "memory": self.memory.state_dict() if self.memory is not None else None,
            "visits": None if getattr(self, "visits", None) is None else self.visits.state_dict(),
            **collection_state(self.collector, self.base_env),
            "transforms": transform_state(self.env),
            **self.extra_state(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.loss.load_state_dict(state["loss"])
        self.optim.load_state_dict(state["optim"])
        if self.memory is not None:
            self.memory.load_state_dict(state["memory"])
        if getattr(self, "visits", None) is not None:
            self.visits.load_state_dict(state["visits"])
        load_collection_state(self.collector, self.base_env, state)
        if isinstance(self.env, TransformedEnv):
            self.env.transform.load_state_dict(state["transforms"], strict=False)
        self.load_extra_state(state)

    @staticmethod
    def make_base_env(config: RunConfig, make_env: EnvFactory) -> EnvBase:
        """The untransformed training env the agent gets: one ``make_env()`` (an algorithm that steps several
        copies at once, as PPO does, overrides this)."""
        return make_env()

    @property
    def warm_log(self) -> str | None:
        """The failure log the run starts from (a warm start's), or None: what the run's repeats count as
        met before its first step (:mod:`dmm_rl.runs.repeats`)."""
        dmm = self.config.dmm
        return None if dmm is None else dmm.initial_memory

    def preferred_actions(self, data) -> torch.Tensor | None:
        """The index of the action the policy prefers at each step of ``data`` with no mask (its greedy
        action: what a shield's refusal overrides), or None where the agent has no such preference to read.
        :class:`~dmm_rl.runs.training.Trainer` counts the steps whose mask refused it."""
        return None

    def collected(self, data) -> None:
        """Collection-side bookkeeping after each batch, before :meth:`learn` (e.g. DQN's exploration
        schedule); in an asynchronous run the worker's agent does it too."""

    def evaluation_env(self, env: EnvBase) -> EnvBase:
        """The greedy evaluation env as this agent acts in it (e.g. under its shield); default ``env``."""
        return env

    def extra_state(self) -> dict:
        """An algorithm's own state besides the common one (e.g. DQN's exploration schedule)."""
        return {}

    def load_extra_state(self, state: dict) -> None:
        """Restores :meth:`extra_state`."""


def transform_state(env: EnvBase) -> dict:
    """The extra states of the training env's transforms (e.g. a :class:`~dmm_rl.FailureRecorder`'s history
    of the last k steps per env); their shared memory is saved once, as the agent's ``memory``."""
    if not isinstance(env, TransformedEnv):
        return {}
    return {k: v for k, v in env.transform.state_dict().items() if k.endswith("_extra_state")}


def gym_env(env_id: str) -> EnvBase:
    """TorchRL's ``GymEnv(env_id)``, its float64 observations (MuJoCo's) as float32 for the networks."""
    return float32_observations(GymEnv(env_id))


def build(
    agent_class: type,
    config: RunConfig,
    make_env: EnvFactory | None = None,
    make_eval_env: EnvFactory | None = None,
) -> Trainer:
    """A run of ``config``, built and seeded: torch's seed, both envs (training ``seed``, evaluation
    ``seed + 10_000``), the agent and its :class:`~dmm_rl.runs.training.Trainer`, with a
    :class:`~dmm_rl.runs.checkpointer.Checkpointer` at ``config.checkpoint_root``. Call ``close()`` when done.

    Args:
        agent_class: builds the agent from ``(config, base_env)``.
        config: the run's settings.
        make_env: builds a fresh, untransformed env with an ``"observation"`` key; default
            :func:`gym_env` of ``config.env_id`` (:class:`~dmm_rl.runs.vector.GymFactory`, which also
            gives several copies as one batched env). With ``config.async_collection`` the collection worker
            builds its env with it too, so it must pickle (a module-level function or a partial of one).
        make_eval_env: builds the greedy evaluation and test env; default ``make_env``.
    """
    torch.manual_seed(config.seed)
    make_env = make_env or GymFactory(config.env_id)  # gym_env's env, and a batched one (runs.vector)
    base_env, eval_env = agent_class.make_base_env(config, make_env), (make_eval_env or make_env)()
    base_env.set_seed(config.seed)
    eval_env.set_seed(config.seed + 10_000)
    agent = agent_class(config, base_env)
    eval_env = agent.evaluation_env(eval_env)
    collection = AsyncCollection(agent_class, config, make_env, agent) if config.async_collection else None
    trainer = Trainer(config, agent, eval_env, collection)
    try:
        meta = {"dims": trainer.agent.dims, "config": fingerprint(config)}
        Checkpointer(trainer, config.checkpoint_root, meta, keep=config.keep_checkpoints)
    except CheckpointError:
        trainer.close()
        raise
    return trainer


def train(
    agent_class: type,
    config: RunConfig,
    make_env: EnvFactory | None = None,
    make_eval_env: EnvFactory | None = None,
    resume: str | os.PathLike | None = None,
) -> TrainResult:
    """Trains one agent on one seed; stops at ``config.target_return`` (greedy eval mean) or ``max_frames``.

    ``resume``: a checkpoint folder, or a run's checkpoint root (its ``latest``), to continue from; the
    result is the one the run would have given uninterrupted. None starts afresh, which a run with
    ``checkpoint_every`` refuses over an existing checkpoint (and its CSV logs start empty).
    """
    trainer = build(agent_class, config, make_env, make_eval_env)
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
