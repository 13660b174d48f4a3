"""Asynchronous collection: a worker process one batch ahead, a policy lag of exactly one batch, the same
failures in the learner's memory as the worker recorded, deterministic per seed, clear errors."""

from __future__ import annotations

import copy
import dataclasses
import functools

import pytest
import torch
from test_pipelines import PENDULUM_DMM, TINY_SAC  # the same tiny SAC run, here asynchronous
from torchrl.envs import GymEnv

from dmm_rl import FailureMemory
from dmm_rl.agents.dqn import DQN, DMMConfig, DQNConfig, train
from dmm_rl.agents.sac import train as train_sac
from dmm_rl.experiments.recipe import base_config, task_parser
from dmm_rl.runs.async_collection import AsyncCollection, CollectionError, new_failures
from dmm_rl.runs.run import gym_env

pytestmark = pytest.mark.slow  # a collection worker process per run

SMALL = DQNConfig(
    max_frames=768,
    frames_per_batch=128,
    learning_starts=0,
    batch_size=32,
    updates_per_batch=4,
    target_update_every=8,
    buffer_size=2048,
    eval_every=384,
    eval_episodes=1,
    test_episodes=1,
    hidden=(16, 16),
    target_return=None,
    progress=False,
    log_dir=None,
    async_collection=True,
)
DMM = DMMConfig(sigma=0.3, lam=0.5, aggregate="max", explore_beta=5.0)


def test_policy_lag_is_exactly_one_batch():
    """Batch k's Q-values are those of the weights the learner had after batch k - 2 (the first two
    batches: the initial weights), not the weights after batch k - 1 that a sequential run would use."""
    agent = DQN(SMALL, gym_env(SMALL.env_id))
    collection = AsyncCollection(DQN, SMALL, functools.partial(gym_env, SMALL.env_id), agent)
    weights, batches = [copy.deepcopy(agent.actor.state_dict())], []
    try:
        for data in collection:
            batches.append(data.reshape(-1))
            agent.collected(data)
            agent.learn(data.reshape(-1), 128 * len(batches))
            weights.append(copy.deepcopy(agent.actor.state_dict()))
    finally:
        collection.close()
    assert len(batches) == 6
    probe = copy.deepcopy(agent.actor)
    used = []
    for data in batches:
        explained = []
        for w in weights:
            probe.load_state_dict(w)
            with torch.no_grad():
                values = probe(data.select("observation").clone())["action_value"]
            explained.append(torch.allclose(values, data["action_value"], rtol=0, atol=1e-6))
        assert explained.count(True) == 1
        used.append(explained.index(True))
    assert used == [0, 0, 1, 2, 3, 4]


def test_run_is_deterministic_and_memory_gets_every_worker_failure():
    config = dataclasses.replace(SMALL, dmm=DMM)
    first, second = train(config), train(config)
    for name in ("losses", "train_episodes", "eval_history", "failures", "test_returns"):
        assert getattr(first, name) == getattr(second, name), name
    assert first.failures > 0 and len(first.memory) == first.failures == len(first.train_episodes)
    assert torch.equal(first.memory.states[: len(first.memory)], second.memory.states[: len(second.memory)])


class StepFails(GymEnv):
    """CartPole that raises on its 50th step: in the worker only (the learner's copy never steps)."""

    def _step(self, tensordict):
        self.steps = getattr(self, "steps", 0) + 1
        if self.steps == 50:
            raise RuntimeError("the arm lost power")
        return super()._step(tensordict)


def test_worker_error_is_raised_with_its_traceback():
    config = dataclasses.replace(SMALL)
    with pytest.raises(CollectionError, match="(?s)collection worker failed.*the arm lost power"):
        train(config, make_env=functools.partial(StepFails, "CartPole-v1"))


def test_unpicklable_factory_is_refused_clearly():
    with pytest.raises(ValueError, match="does not pickle"):
        train(SMALL, make_env=lambda: gym_env("CartPole-v1"))


def test_recipes_take_async():
    parser = task_parser("doc", ["dqn"], frames=100, out="x")
    assert base_config(DQNConfig(), parser.parse_args(["--async"]), 1.0).async_collection
    assert not base_config(DQNConfig(), parser.parse_args([]), 1.0).async_collection


def test_sac_dmm_collects_asynchronously():
    """Continuous actions: SAC-DMM on InvertedPendulum-v5, its falls recorded in the worker, learned in the
    main process."""
    config = dataclasses.replace(TINY_SAC, async_collection=True, dmm=PENDULUM_DMM)
    result = train_sac(config)
    assert result.frames == 300 and result.losses and result.failures > 0
    assert len(result.memory) == result.failures


def test_new_failures_follow_the_ring_and_refuse_an_overflow():
    memory = FailureMemory(2, 2, capacity=4)
    memory.add(torch.zeros(3, 2), torch.eye(2)[[0, 1, 0]])
    before = int(memory.total_added)
    memory.add(torch.tensor([[1.0, 1.0], [2.0, 2.0]]), torch.eye(2)[[1, 1]], torch.tensor([1.0, 0.5]))
    states, actions, weights = new_failures(memory, before)  # slots 3 and 0: across the ring's end
    assert states.tolist() == [[1.0, 1.0], [2.0, 2.0]] and weights.tolist() == [1.0, 0.5]
    assert actions.tolist() == [[0.0, 1.0], [0.0, 1.0]]
    assert new_failures(memory, int(memory.total_added)) is None and new_failures(None, 0) is None
    with pytest.raises(CollectionError, match="overflow the memory's capacity 4"):
        new_failures(memory, 0)
