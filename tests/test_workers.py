"""Failures recorded in worker processes reach the learner's memory: ParallelEnv and collector workers
with a shared memory, concurrent writers, failures that travel in the data, and a loud private copy."""

from __future__ import annotations

import functools
import multiprocessing
import os
import warnings

import pytest
import torch
from multisets import failing, held
from torchrl.collectors import MultiAsyncCollector, MultiSyncCollector
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import GymEnv, ParallelEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from dmm_rl import DMMReward, FailureMemory, FailureRecorder, flagged

pytestmark = pytest.mark.slow  # worker processes (ParallelEnv, collectors, spawn)


def recorded_env(memory: FailureMemory | None) -> TransformedEnv:
    return TransformedEnv(GymEnv("CartPole-v1"), FailureRecorder(memory))


@pytest.mark.parametrize("factory", ["partial", "lambda"])
def test_parallel_env_workers_write_the_learners_memory(factory):
    """Both ways TorchRL sends a factory to its workers: cloudpickled (a partial), and a lambda, which it
    wraps in an EnvCreator (that loads the learner's shared buffers into each worker's env)."""
    memory = FailureMemory(4, 2, capacity=10_000).share_memory()
    make = functools.partial(recorded_env, memory) if factory == "partial" else lambda: recorded_env(memory)
    env = ParallelEnv(2, make)
    try:
        env.set_seed(0)
        data = env.rollout(300, break_when_any_done=False)
    finally:
        env.close()
    assert int(data["next", "failure"].sum()) == len(memory) > 0  # the mark and the memory agree
    assert held(memory) == failing(data)


@pytest.mark.parametrize("collector_class", [MultiSyncCollector, MultiAsyncCollector])
def test_collector_workers_write_the_learners_memory(collector_class):
    memory = FailureMemory(4, 2, capacity=10_000).share_memory()
    collector = collector_class(
        [functools.partial(recorded_env, memory)] * 2, None, frames_per_batch=200, total_frames=1000
    )
    returned = []
    buffer = TensorDictReplayBuffer(storage=LazyMemmapStorage(2000), batch_size=256)
    buffer.append_transform(DMMReward(memory, lam=0.5))  # the learner's buffer reads the workers' failures
    try:
        for batch in collector:
            # every failure of a returned batch is in the learner's memory by then
            assert set(failing(batch)) <= set(held(memory))
            returned += failing(batch)
            buffer.extend(batch.reshape(-1))
    finally:
        collector.shutdown()
    sample = buffer.sample()
    assert float((sample["next", "env_reward"] - sample["next", "reward"]).max()) > 0  # penalties are read
    assert returned and len(held(memory)) == len(set(held(memory)))  # none twice
    if collector_class is MultiSyncCollector:
        assert held(memory) == sorted(returned)
    else:  # asynchronous workers collect ahead: the failures of frames never returned are in it too
        assert set(returned) <= set(held(memory))


def _write(memory: FailureMemory, writer: int, n: int) -> None:
    for i in range(n):
        memory.add(torch.tensor([[float(writer), float(i)]]), torch.tensor([[1.0]]))


@pytest.mark.parametrize("capacity", [4000, 64], ids=["no-wrap", "wrap"])
def test_concurrent_writers_lose_nothing(capacity):
    memory = FailureMemory(2, 1, capacity=capacity).share_memory()
    context = multiprocessing.get_context("spawn")
    writers = [context.Process(target=_write, args=(memory, w, 500)) for w in range(4)]
    for p in writers:
        p.start()
    for p in writers:
        p.join()
        assert p.exitcode == 0
    assert int(memory.total_added) == 2000 and len(memory) == min(2000, capacity)
    points = [tuple(map(int, r)) for r in memory.states[: len(memory)].tolist()]
    assert len(set(points)) == len(points)  # no slot written twice by two writers
    if capacity >= 2000:
        assert sorted(points) == [(w, i) for w in range(4) for i in range(500)]
    else:  # the ring holds the newest points: each writer's newest, a suffix of what it wrote
        for w in range(4):
            mine = sorted(i for v, i in points if v == w)
            assert mine == list(range(500 - len(mine), 500))


def test_failures_that_travel_in_the_data_make_the_same_memory():
    env = ParallelEnv(2, functools.partial(recorded_env, None))  # workers mark; nobody writes a memory
    try:
        env.set_seed(1)
        data = env.rollout(300, break_when_any_done=False).reshape(-1)
    finally:
        env.close()
    learner = FailureMemory(4, 2, capacity=10_000)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(1000), batch_size=64)
    buffer.append_transform(FailureRecorder(learner, flagged()))
    buffer.extend(data)
    direct = FailureMemory(4, 2, capacity=10_000)
    FailureRecorder(direct).record(data)
    assert len(learner) > 0 and held(learner) == held(direct)
    buffer.sample()  # sampling records nothing more
    assert held(learner) == held(direct)


def test_recorder_specs_hold_in_and_out_of_workers():
    memory = FailureMemory(4, 2).share_memory()
    check_env_specs(recorded_env(memory))
    for env in (
        ParallelEnv(2, functools.partial(recorded_env, memory)),
        TransformedEnv(ParallelEnv(2, functools.partial(GymEnv, "CartPole-v1")), FailureRecorder(memory)),
    ):
        try:
            check_env_specs(env)
        finally:
            env.close()


def test_a_private_copy_in_another_process_warns_once():
    memory = FailureMemory(4, 2)
    memory.home_pid = os.getpid() + 1  # as a copy in a worker sees it: made by another process, not shared
    env = recorded_env(memory)
    with pytest.warns(RuntimeWarning, match=r"private copy.*share_memory\(\)") as caught:
        env.rollout(200, break_when_any_done=False)
    assert len(memory) > 1 and sum("private copy" in str(w.message) for w in caught) == 1
    shared = FailureMemory(4, 2).share_memory()
    shared.home_pid = os.getpid() + 1
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        recorded_env(shared).rollout(200, break_when_any_done=False)


def test_a_shared_memory_pickles_by_reference_and_a_private_one_by_value():
    import pickle

    import cloudpickle

    shared, private = FailureMemory(2, 1).share_memory(), FailureMemory(2, 1)
    for memory in (shared, private):
        for copy in (pickle.loads(pickle.dumps(memory)), cloudpickle.loads(cloudpickle.dumps(memory))):
            copy.add(torch.ones(1, 2), torch.ones(1, 1))
            assert len(copy) == (len(shared) if memory is shared else 1)
    assert len(shared) == 2 and len(private) == 0


def rewarded_env(memory: FailureMemory) -> TransformedEnv:
    return TransformedEnv(GymEnv("CartPole-v1"), DMMReward(memory, lam=0.5))


def test_readers_in_workers_see_the_learners_memory_as_it_grows():
    memory = FailureMemory(4, 2, sigma=100.0, aggregate="max").share_memory()  # a kernel wide as the task
    env = ParallelEnv(2, functools.partial(rewarded_env, memory))
    try:
        before = env.rollout(20, break_when_any_done=False)
        memory.add(torch.zeros(2, 4), torch.eye(2))  # the learner records, after the workers started
        after = env.rollout(20, break_when_any_done=False)
    finally:
        env.close()
    assert torch.equal(before["next", "reward"], before["next", "env_reward"])  # nothing to read yet
    assert (after["next", "reward"] < after["next", "env_reward"]).all()  # the workers read the new points
