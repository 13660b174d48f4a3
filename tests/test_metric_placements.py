"""A keyed FailureMemory (a learned metric, ``MLPKeys``) wherever TorchRL lets a user put it: ParallelEnv
workers, MultiSync / MultiAsync collector workers, replay buffers (with and without CachedReward's kept
partials), a checkpoint of an env's state_dict, and CUDA. As the raw memory's tests do for the raw memory
(tests/test_workers.py, tests/test_pipelines.py), each check is exact: the keys held are the metric's keys
of the states held, and every penalty read anywhere is the learner's ``memory.penalty`` in the space the
memory was in when it was read."""

from __future__ import annotations

import functools
import multiprocessing
import time

import pytest
import torch
from multisets import failing, held
from torchrl.collectors import MultiAsyncCollector, MultiSyncCollector
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import Compose, GymEnv, ParallelEnv, TransformedEnv

from dmm_rl import DMMReward, FailureMemory, FailureRecorder
from dmm_rl.metrics import MLPKeys
from dmm_rl.penalty import FailurePenalty
from dmm_rl.transforms import CACHE_KEY, CachedReward, reward_below

LAM = 0.5
NEVER = reward_below(-1e9)  # CartPole's reward is 1: a predicate that never fires (a frozen memory)
cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


# -- helpers (module level: the workers start by spawn and get them pickled) ------------------------------
def keyed_memory(seed: int = 1, **kwargs) -> FailureMemory:
    kwargs = {"sigma": 0.5, "capacity": 10_000, "dtype": torch.float64, **kwargs}
    return FailureMemory(4, 2, metric=MLPKeys(4, 3, hidden=(8,), seed=seed), **kwargs)


def trained(memory: FailureMemory, seed: int = 5) -> torch.nn.Module:
    """An encoder of the memory's metric's shape with other weights (what a learner hands over)."""
    encoder = memory.metric.encoder()
    with torch.no_grad():
        g = torch.Generator().manual_seed(seed)
        for p in encoder.parameters():
            p.add_(torch.randn(p.shape, generator=g, dtype=p.dtype).to(p.device))
    return encoder


def snapshot(memory: FailureMemory) -> FailureMemory:
    """A private copy of ``memory`` as it is now (its points, keys and metric weights; not shared)."""
    copy = keyed_memory(seed=99, aggregate=memory.aggregate, capacity=memory.capacity)
    copy.load_state_dict({k: v.cpu() for k, v in memory.state_dict().items()})
    return copy


def recorded_env(memory: FailureMemory) -> TransformedEnv:
    return TransformedEnv(GymEnv("CartPole-v1"), FailureRecorder(memory))


def shaped_env(memory: FailureMemory, predicate=None) -> TransformedEnv:
    return TransformedEnv(
        GymEnv("CartPole-v1"), Compose(FailureRecorder(memory, predicate), DMMReward(memory, lam=LAM))
    )


def assert_keyed(memory: FailureMemory) -> None:
    """Every stored point's key is the metric's key of its state, as the metric is now."""
    n = len(memory)
    assert n > 0
    want = memory.metric(memory.states[:n])
    assert torch.allclose(memory.keys[:n], want, rtol=0, atol=1e-12), (memory.keys[:n] - want).abs().max()


def paid(data) -> torch.Tensor:
    """The penalty term a batch was shaped with: ``(env_reward - reward) / lam``, ``[N]`` float64."""
    data = data.reshape(-1)
    return ((data["next", "env_reward"] - data["next", "reward"]).reshape(-1) / LAM).double()


def penalty_of(memory: FailureMemory, data) -> torch.Tensor:
    data = data.reshape(-1)
    return memory.penalty(data["observation"], data["action"]).cpu()


def close(a: torch.Tensor, b: torch.Tensor, atol: float = 1e-5) -> torch.Tensor:
    """Row-wise closeness at float32 reward precision (the shaped reward is float32)."""
    return (a.cpu() - b.cpu()).abs() <= atol + 1e-5 * b.cpu().abs()


def filled_memory(steps: int = 300, **kwargs) -> FailureMemory:
    """A keyed memory holding the failures of a random CartPole rollout recorded in the learner."""
    memory = keyed_memory(**kwargs)
    env = recorded_env(memory)
    env.set_seed(0)
    torch.manual_seed(0)
    env.rollout(steps, break_when_any_done=False)
    assert len(memory) > 5
    return memory


# -- (1) ParallelEnv workers write the learner's keyed memory ---------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("factory", ["partial", "lambda"])
def test_parallel_env_workers_key_in_the_shared_metric(factory):
    """Failures recorded in ParallelEnv workers are in the learner's memory keyed by the shared metric; after
    the learner's ``update_metric`` the old points are keyed again and the workers' new ones are keyed in the
    new space (they read the learner's new weights). A partial is cloudpickled; a lambda goes through
    TorchRL's EnvCreator, which loads the learner's state_dict (the metric's weights among it) in each
    worker."""
    memory = keyed_memory().share_memory()
    make = functools.partial(recorded_env, memory) if factory == "partial" else lambda: recorded_env(memory)
    env = ParallelEnv(2, make)
    try:
        env.set_seed(0)
        first = env.rollout(150, break_when_any_done=False)
        assert len(memory) == int(first["next", "failure"].sum()) > 0
        assert held(memory) == failing(first)
        assert_keyed(memory)
        before = memory.metric.weights.clone()
        assert memory.update_metric(trained(memory)) == len(memory)
        assert not torch.equal(memory.metric.weights, before)
        assert_keyed(memory)
        second = env.rollout(150, break_when_any_done=False)
    finally:
        env.close()
    n_first = len(failing(first))
    assert len(memory) == n_first + int(second["next", "failure"].sum()) > n_first
    assert held(memory) == sorted(failing(first) + failing(second))
    assert_keyed(memory)  # the workers' writes after the update: keyed by the new weights


# -- (2) collector workers read the learner's re-keyed memory ---------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("collector_class", [MultiSyncCollector, MultiAsyncCollector])
def test_collector_workers_penalise_in_the_new_space(collector_class):
    """Worker envs hold FailureRecorder + DMMReward over the shared keyed memory; the memory is frozen in
    the workers (their predicate never fires), so every penalty a worker paid is the learner's
    ``memory.penalty`` of the same (s, a) in the space the memory was in at that step. The learner calls
    ``update_metric`` after the first batch. A MultiSyncCollector's workers collect a batch only when asked,
    so every later batch is wholly in the new space. A MultiAsyncCollector's workers run ahead: each
    worker's batch in flight at the update may hold old-space rows first, then new ones (never back), and
    every other batch is wholly new: at most one batch per worker is not, arriving in any order."""
    memory = filled_memory().share_memory()
    size, old = len(memory), snapshot(memory)
    workers = 2
    collector = collector_class(
        [functools.partial(shaped_env, memory, NEVER)] * workers, None, frames_per_batch=100, total_frames=700
    )
    spaces = []  # per batch after the update: "new" or "mixed"
    differ = 0
    try:
        for i, batch in enumerate(collector):
            got = paid(batch)
            if i == 0:  # collected before any update: the old space, exactly
                assert close(got, penalty_of(old, batch)).all()
                assert float(got.max()) > 0.01  # the penalties are read (not all zero)
                memory.update_metric(trained(memory))
                assert_keyed(memory)
                fresh = snapshot(memory)  # the new space, in a memory that never held the old keys
                continue
            new, was = close(got, penalty_of(fresh, batch)), close(got, penalty_of(old, batch))
            assert (new | was).all(), "a penalty of neither space"
            differ += int((penalty_of(fresh, batch) - penalty_of(old, batch)).abs().gt(1e-3).sum())
            if new.all():
                spaces.append("new")
                continue
            assert collector_class is MultiAsyncCollector, "a sync worker's batch after the update is old"
            # old rows first, then new: a worker's rows are in time order, and the space changes once
            last_old = int(torch.nonzero(~new).max())
            assert was[: last_old + 1].all() and new[last_old + 1 :].all()
            spaces.append("mixed")
    finally:
        collector.shutdown()
    assert len(spaces) >= 4 and differ > 100  # the two spaces differ at most rows: the check has teeth
    if collector_class is MultiSyncCollector:
        assert spaces == ["new"] * len(spaces)
    else:
        # at most one batch per worker is not wholly new (the one in flight at the update); the workers'
        # batches arrive in any order, so that batch may come after another worker's new ones
        assert spaces.count("mixed") <= workers
    assert len(memory) == size  # frozen: nothing recorded in the workers
    assert_keyed(memory)


def _read_while_rekeyed(memory: FailureMemory, queries, spaces, ready, stop, out) -> None:
    """A worker's reads, each classified: in space A, in space B, or in neither (a mix of the two)."""
    penalty = FailurePenalty(memory, None)
    counts = [0, 0, 0]
    while not stop.is_set():
        for got in (memory.penalty(*queries), penalty.taken(*queries)):
            matched = [i for i, want in enumerate(spaces) if torch.allclose(got, want, rtol=0, atol=1e-12)]
            counts[matched[0] if matched else 2] += 1
        ready.set()
    out.put(counts)


@pytest.mark.slow
def test_reads_in_a_worker_never_mix_two_spaces():
    """A worker reads the shared keyed memory while the learner re-keys it again and again: every read is in
    one space or the other, never a mix (new weights against old keys). Without
    ``FailureMemory.read_consistently`` most of these reads (6961 of 8270 in one run) were of neither."""
    memory = keyed_memory().share_memory()
    synthetic_failures(memory, 50, seed=0)
    encoders = [memory.metric.encoder(), trained(memory)]
    queries = (torch.randn(8, 4, dtype=torch.float64) * 0.3, torch.eye(2, dtype=torch.float64).repeat(4, 1))
    spaces = []
    for encoder in encoders:
        memory.update_metric(encoder)
        spaces.append(snapshot(memory).penalty(*queries))
    assert (spaces[0] - spaces[1]).abs().max() > 1e-3
    context = multiprocessing.get_context("spawn")
    ready, stop, out = context.Event(), context.Event(), context.Queue()
    reader = context.Process(target=_read_while_rekeyed, args=(memory, queries, spaces, ready, stop, out))
    reader.start()
    try:
        assert ready.wait(60)
        start, k = time.monotonic(), 0
        while time.monotonic() - start < 10 and k < 400:  # ~1 s on an idle machine
            memory.update_metric(encoders[k % 2])
            k += 1
            time.sleep(0.001)
    finally:
        stop.set()
        counts = out.get(timeout=60)
        reader.join(60)
    assert reader.exitcode == 0
    assert counts[2] == 0, f"{counts[2]} of {sum(counts)} reads mixed the two spaces"
    assert counts[0] > 0 and counts[1] > 0  # the reader saw both spaces: it read across the re-keys


# -- (3) replay buffers shape from the memory as it is at sample time -------------------------------------
def buffer_of(storage: str, sampler: str, size: int = 1000) -> TensorDictReplayBuffer:
    store = LazyTensorStorage(size) if storage == "tensor" else LazyMemmapStorage(size)
    kwargs = {}
    if sampler == "prioritized":
        from torchrl.data import PrioritizedSampler

        try:
            kwargs["sampler"] = PrioritizedSampler(max_capacity=size, alpha=0.7, beta=0.5)
        except RuntimeError as err:  # torchrl's compiled segment trees do not load against this torch
            pytest.skip(f"torchrl's C++ extension is not available here ({err})")
    return TensorDictReplayBuffer(storage=store, batch_size=128, **kwargs)


def synthetic_failures(memory: FailureMemory, n: int, seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    states = torch.randn(n, 4, generator=g, dtype=torch.float64) * torch.tensor([0.1, 0.5, 0.1, 0.5])
    actions = torch.nn.functional.one_hot(torch.randint(0, 2, (n,), generator=g), 2).double()
    memory.add(states, actions)


@pytest.mark.parametrize(
    "storage, sampler",
    [("tensor", "random"), ("memmap", "random"), ("tensor", "prioritized")],
    ids=["tensor", "memmap", "prioritized"],
)
@pytest.mark.parametrize("cached", [False, True], ids=["dmm", "cached"])
def test_replay_buffer_samples_are_shaped_in_the_new_space(storage, sampler, cached):
    """DMMReward, or CachedReward around it (kept partials on the indexed path), appended to a replay
    buffer: a sample after ``update_metric`` is shaped in the new space, the same as the learner's fresh
    ``memory.penalty``; the partials kept at ``extend`` in the old space are not reused; after more failures
    and a second ``extend`` the kept partials are brought up to date as before."""
    memory = keyed_memory(aggregate="max", penalty_mode="indexed")
    synthetic_failures(memory, 600, seed=0)
    buffer = buffer_of(storage, sampler)
    reward = DMMReward(memory, lam=LAM)
    buffer.append_transform(CachedReward(reward) if cached else reward)
    env = GymEnv("CartPole-v1")
    env.set_seed(0)
    torch.manual_seed(0)
    buffer.extend(env.rollout(400, break_when_any_done=False))
    old = snapshot(memory)

    def check(space: FailureMemory) -> torch.Tensor:
        batch = buffer.sample()
        if cached:  # real partials were kept (the indexed path's fingerprints), not the dense path's none
            assert (batch[CACHE_KEY, "stamp"][:, 1] != -1).all()
        want = penalty_of(space, batch)
        assert close(paid(batch), want).all(), (paid(batch) - want).abs().max()
        assert close(want, penalty_of(snapshot(space), batch)).all()  # a memory never keyed otherwise
        return batch

    batch = check(memory)  # before the update: the stored space
    assert float(paid(batch).max()) > 0.01
    memory.update_metric(trained(memory))
    batch = check(memory)
    moved = (penalty_of(memory, batch) - penalty_of(old, batch)).abs() > 1e-3
    assert int(moved.sum()) > 10  # the old partials would give other penalties at these rows
    synthetic_failures(memory, 20, seed=1)  # failures after the re-key: stale stamps behind the total
    check(memory)
    buffer.extend(env.rollout(200, break_when_any_done=False))  # partials kept in the new space
    synthetic_failures(memory, 20, seed=2)
    check(memory)
    assert_keyed(memory)


# -- (4) a checkpoint of an env's state_dict carries the keyed memory -------------------------------------
def fixed_rollout(env: TransformedEnv, steps: int = 200):
    env.set_seed(3)
    torch.manual_seed(3)
    return env.rollout(steps, break_when_any_done=False)


def test_env_state_dict_round_trip_keeps_the_keyed_memory(tmp_path):
    """An env's TransformedEnv state_dict (the recorder's and the reward's shared memory: points, keys, the
    trained metric's weights) saved and loaded into a fresh env of another initial metric: the same memory
    and the same shaped rewards on the same rollout; the fresh env without the load shapes otherwise."""
    memory = keyed_memory()
    env = shaped_env(memory)
    env.set_seed(0)
    env.rollout(300, break_when_any_done=False)
    memory.update_metric(trained(memory))
    assert len(memory) > 5 and any(k.endswith("memory.keys") for k in env.state_dict())
    torch.save(env.state_dict(), tmp_path / "env.pt")

    fresh_memory = keyed_memory(seed=7)
    fresh = shaped_env(fresh_memory)
    fresh.load_state_dict(torch.load(tmp_path / "env.pt", weights_only=True))
    assert torch.equal(fresh_memory.metric.weights, memory.metric.weights)
    assert len(fresh_memory) == len(memory) and held(fresh_memory) == held(memory)
    assert torch.equal(fresh_memory.keys, memory.keys)
    assert_keyed(fresh_memory)

    want, got = fixed_rollout(env), fixed_rollout(fresh)  # both record the same failures as they go
    assert torch.equal(want["next", "reward"], got["next", "reward"])
    assert float(paid(want).max()) > 0.01
    unloaded = fixed_rollout(shaped_env(keyed_memory(seed=7)))
    assert not torch.equal(unloaded["next", "reward"], want["next", "reward"])
    assert torch.equal(fresh_memory.keys, memory.keys) and len(memory) > 0


# -- (5) CUDA ---------------------------------------------------------------------------------------------
@cuda
@pytest.mark.parametrize("cached", [False, True], ids=["dmm", "cached"])
def test_replay_buffer_on_cuda_follows_the_new_space(cached):
    """A keyed memory on CUDA read by a CUDA replay buffer: samples before and after ``update_metric`` (a
    CPU-trained encoder copied into the CUDA metric) are the learner's fresh penalties."""
    memory = keyed_memory(aggregate="max").to("cuda")
    synthetic_failures(memory, 600, seed=0)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(1000, device="cuda"), batch_size=128)
    reward = DMMReward(memory, lam=LAM)
    buffer.append_transform(CachedReward(reward) if cached else reward)
    env = GymEnv("CartPole-v1")
    env.set_seed(0)
    buffer.extend(env.rollout(300, break_when_any_done=False))
    old = snapshot(memory)
    for step in range(2):
        batch = buffer.sample()
        assert batch["next", "reward"].device.type == "cuda"
        assert close(paid(batch), penalty_of(memory, batch)).all()
        if step == 0:
            memory.update_metric(trained(snapshot(memory)))  # a CPU encoder
            assert memory.metric.weights.device.type == "cuda"
    assert int(((penalty_of(memory, batch) - penalty_of(old, batch)).abs() > 1e-3).sum()) > 10
    n = len(memory)
    assert torch.allclose(memory.keys[:n], memory.metric(memory.states[:n]), atol=1e-12)


@cuda
def test_state_dict_between_cuda_and_cpu_keeps_the_keyed_memory():
    """A trained keyed memory's state_dict from CUDA into a CPU env's memory and back: the same penalties."""
    gpu = keyed_memory().to("cuda")
    synthetic_failures(gpu, 200, seed=0)
    gpu.update_metric(trained(snapshot(gpu)))
    cpu = keyed_memory(seed=7)
    env = shaped_env(cpu)
    env.load_state_dict(
        {f"transforms.0.memory.{k}": v.cpu() for k, v in gpu.state_dict().items()}, strict=False
    )
    data = fixed_rollout(TransformedEnv(GymEnv("CartPole-v1"), DMMReward(snapshot(cpu), lam=LAM)))
    assert torch.allclose(penalty_of(cpu, data), penalty_of(gpu, data), atol=1e-10)
    assert close(paid(data), penalty_of(gpu, data)).all()
    back = keyed_memory(seed=8).to("cuda")
    back.load_state_dict({k: v.cuda() for k, v in cpu.state_dict().items()})
    assert torch.allclose(penalty_of(back, data), penalty_of(cpu, data), atol=1e-10)
