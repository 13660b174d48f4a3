"""A FailureMemory in a learned space: MLPKeys, the keys of the stored points, keyed again when the metric is
trained, and the metric travelling with the memory (state_dict, files, worker processes)."""

from __future__ import annotations

import multiprocessing

import pytest
import torch
from torchrl.data import OneHot
from torchrl.envs import Compose, GymEnv, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from dmm_rl import DMMReward, FailureMemory, FailureRecorder, FailureShield
from dmm_rl.metrics import MLPKeys, metric_from_config
from dmm_rl.penalty import EVERY, ActionSpace, FailurePenalty
from dmm_rl.transforms import RateShield


def keyed_memory(**kwargs) -> FailureMemory:
    metric = MLPKeys(state_dim=4, key_dim=3, hidden=(8,), seed=1)
    return FailureMemory(4, 2, sigma=0.5, metric=metric, dtype=torch.float64, **kwargs)


def exact(memory: FailureMemory, states, actions) -> torch.Tensor:
    """The kernel sum of eq. 1 with the keys in place of the states, by hand."""
    n = len(memory)
    phi = memory.metric(states.double())
    stored = memory.metric(memory.states[:n])
    d2 = torch.cdist(phi, stored).square() + torch.cdist(actions.double(), memory.actions[:n]).square()
    return torch.exp(-d2 / (2 * 0.5**2)).sum(1)


def points(n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    states = torch.randn(n, 4, generator=g, dtype=torch.float64)
    actions = torch.nn.functional.one_hot(torch.randint(0, 2, (n,), generator=g), 2).double()
    return states, actions


def trained(metric: MLPKeys, seed: int = 5) -> torch.nn.Module:
    """An encoder of the metric's shape with other weights (what a learner hands over)."""
    encoder = metric.encoder()
    with torch.no_grad():
        g = torch.Generator().manual_seed(seed)
        for p in encoder.parameters():
            p.add_(torch.randn(p.shape, generator=g, dtype=p.dtype))
    return encoder


def test_keys_map_is_its_encoder():
    metric = MLPKeys(4, 3, hidden=(8, 8), normalize=False)
    x = torch.randn(5, 4)
    assert torch.allclose(metric.encoder()(x), metric(x), atol=1e-6)
    keys = MLPKeys(4, 3)(x)
    assert torch.allclose(keys.norm(dim=1), torch.ones(5), atol=1e-6)  # normalize: unit keys
    again = metric_from_config(metric.config())
    assert torch.equal(again.weights, metric.weights)  # the seed makes the initial weights


def test_load_encoder_refuses_other_shapes_and_nan():
    metric = MLPKeys(4, 3, hidden=(8,))
    with pytest.raises(ValueError, match="parameter shapes"):
        metric.load_encoder(MLPKeys(4, 2, hidden=(8,)).encoder())
    bad = metric.encoder()
    with torch.no_grad():
        next(bad.parameters())[0, 0] = float("nan")
    before = metric.weights.clone()
    with pytest.raises(ValueError, match="NaN"):
        metric.load_encoder(bad)
    assert torch.equal(metric.weights, before)  # nothing written


def test_penalty_is_the_kernel_of_the_keys():
    memory = keyed_memory()
    states, actions = points(50)
    memory.add(states, actions)
    q_states, q_actions = points(7, seed=3)
    assert torch.allclose(memory.penalty(q_states, q_actions), exact(memory, q_states, q_actions))
    # every action of each state, through the transforms' object
    every = FailurePenalty(memory, ActionSpace.of(OneHot(2))).every_action(q_states)
    for a in range(2):
        one_hot = torch.nn.functional.one_hot(torch.full((7,), a), 2).double()
        assert torch.allclose(every[:, a], exact(memory, q_states, one_hot))


def test_update_metric_keys_every_point_again():
    memory = keyed_memory()
    states, actions = points(30)
    memory.add(states, actions)
    q_states, q_actions = points(6, seed=4)
    before, version = memory.penalty(q_states, q_actions), memory.version
    assert memory.update_metric(trained(memory.metric)) == 30
    after = memory.penalty(q_states, q_actions)
    assert memory.version != version and not torch.allclose(before, after)
    assert torch.allclose(after, exact(memory, q_states, q_actions))
    assert torch.equal(memory.keys[:30], memory.metric(memory.states[:30]))


def test_indexed_path_and_cached_partials_follow_the_new_keys():
    memory = keyed_memory(aggregate="max", penalty_mode="indexed")
    states, actions = points(600)
    memory.add(states, actions)
    q_states, _ = points(9, seed=6)
    penalty = FailurePenalty(memory, ActionSpace.of(OneHot(2)))
    partial, stamp = penalty.keep(q_states, None, EVERY)
    memory.update_metric(trained(memory.metric))
    memory.add(*points(10, seed=7))
    dense = FailureMemory(4, 2, sigma=0.5, aggregate="max", metric=memory.metric, dtype=torch.float64)
    dense.add(memory.states[: len(memory)], memory.actions[: len(memory)])
    want = FailurePenalty(dense, ActionSpace.of(OneHot(2))).every_action(q_states)
    got = penalty.finish(q_states, None, EVERY, partial, stamp)  # the stale partial is not reused
    assert memory.penalty_path == "indexed"
    assert torch.allclose(got, want, atol=1e-5) and torch.allclose(
        penalty.every_action(q_states), want, atol=1e-5
    )


def test_weaken_measures_in_the_keys():
    memory = keyed_memory()
    states, actions = points(20)
    memory.add(states, actions)
    assert memory.weaken(states[:1], actions[:1], factor=0.5, above=0.99) >= 1
    assert float(memory.weights[0]) == 0.5


def test_file_round_trip_keeps_the_trained_metric(tmp_path):
    memory = keyed_memory()
    memory.add(*points(40))
    memory.update_metric(trained(memory.metric))
    memory.save(tmp_path / "m.pt")
    loaded = FailureMemory.load(tmp_path / "m.pt")
    assert torch.equal(loaded.metric.weights, memory.metric.weights)
    q = points(5, seed=8)
    assert torch.equal(loaded.penalty(*q), memory.penalty(*q))
    # another space on load: the same points keyed by the metric given
    other = MLPKeys(4, 3, hidden=(8,), seed=9)
    rekeyed = FailureMemory.load(tmp_path / "m.pt", metric=other)
    assert rekeyed.metric is not None and torch.equal(rekeyed.keys[:40], other.double()(rekeyed.states[:40]))


def test_a_memory_without_metric_writes_the_old_format(tmp_path):
    memory = FailureMemory(4, 2)
    memory.add(torch.zeros(1, 4), torch.tensor([[1.0, 0.0]]))
    memory.save(tmp_path / "m.pt")
    payload = torch.load(tmp_path / "m.pt", weights_only=True)
    assert payload["format_version"] == 1 and "metric" not in payload["config"]
    assert FailureMemory.load(tmp_path / "m.pt").metric is None


def test_corrupt_metric_weights_are_refused(tmp_path):
    memory = keyed_memory()
    memory.add(*points(3))
    memory.save(tmp_path / "m.pt")
    payload = torch.load(tmp_path / "m.pt", weights_only=True)
    payload["metric_weights"] = payload["metric_weights"][:-1]
    torch.save(payload, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="metric's weights"):
        FailureMemory.load(tmp_path / "bad.pt")
    payload["metric_weights"] = torch.full((59,), float("nan"), dtype=torch.float64)
    torch.save(payload, tmp_path / "nan.pt")
    with pytest.raises(ValueError, match="metric's weights"):
        FailureMemory.load(tmp_path / "nan.pt")


def test_state_dict_carries_the_metric_and_keys():
    memory = keyed_memory()
    memory.add(*points(12))
    memory.update_metric(trained(memory.metric))
    fresh = keyed_memory()
    fresh.load_state_dict(memory.state_dict())
    assert torch.equal(fresh.metric.weights, memory.metric.weights)
    q = points(4, seed=2)
    assert torch.equal(fresh.penalty(*q), memory.penalty(*q))
    with pytest.raises(ValueError, match="no 'keys'"):
        fresh.load_state_dict(FailureMemory(4, 2, dtype=torch.float64).state_dict(), strict=False)


def test_bad_metrics_are_refused_by_name():
    with pytest.raises(ValueError, match="state_scale"):
        FailureMemory(4, 2, metric=MLPKeys(4, 3), state_scale=1.0)
    with pytest.raises(ValueError, match="states of 5"):
        FailureMemory(4, 2, metric=MLPKeys(5, 3))
    with pytest.raises(TypeError, match="MLPKeys"):
        FailureMemory(4, 2, metric=torch.nn.Linear(4, 3))
    with pytest.raises(ValueError, match="no metric"):
        FailureMemory(4, 2).update_metric(MLPKeys(4, 3).encoder())
    memory = keyed_memory()
    memory.add(*points(3))
    memory.metric.weights.fill_(float("nan"))  # written by hand, past load_encoder's check
    with pytest.raises(ValueError, match="NaN or inf keys"):
        memory.penalty(*points(2))
    with pytest.raises(ValueError, match="NaN or inf keys"):
        memory.add(*points(1))
    assert len(memory) == 3  # the refused add wrote nothing


def test_the_rate_shield_refuses_learned_keys():
    keyed = FailureMemory(4, 2, aggregate="sum", metric=MLPKeys(4, 3))
    with pytest.raises(ValueError, match="one space"):
        RateShield(keyed, FailureMemory(4, 2, aggregate="sum"))


def test_metric_output_dims_change_is_refused():
    memory = keyed_memory()
    memory.metric.key_dim = 2  # a metric whose output no longer fits the keys held
    with pytest.raises(ValueError, match="keys of shape"):
        memory.add(*points(1))


def cartpole(memory: FailureMemory) -> TransformedEnv:
    return TransformedEnv(GymEnv("CartPole-v1"), Compose(FailureRecorder(memory), DMMReward(memory, 0.5)))


def test_transforms_read_the_keys_in_envs():
    memory = FailureMemory(4, 2, sigma=0.3, aggregate="max", metric=MLPKeys(4, 3))
    env = TransformedEnv(GymEnv("CartPole-v1"), Compose(FailureRecorder(memory), FailureShield(memory, 0.9)))
    check_env_specs(env)
    env.set_seed(0)
    assert env.rollout(300, break_when_any_done=False)["action_mask"].shape == (300, 2)
    assert len(memory) > 0
    serial = SerialEnv(2, lambda: cartpole(memory))
    check_env_specs(serial)
    serial.set_seed(0)
    data = serial.rollout(200, break_when_any_done=False)
    assert len(memory) > 0
    penalty = data["next", "env_reward"] - data["next", "reward"]
    assert float(penalty.max()) > 0


def _learner_trains(memory: FailureMemory, encoder: torch.nn.Module, ready, done) -> None:
    memory.update_metric(encoder)
    ready.set()
    done.wait(60)


def _worker_reads(memory: FailureMemory, queries, out) -> None:
    memory.add(*points(5, seed=11))  # a worker's write, keyed by the shared metric
    out.put(memory.penalty(*queries).tolist())


@pytest.mark.slow
def test_shared_memory_workers_see_the_trained_metric():
    memory = keyed_memory().share_memory()
    memory.add(*points(20))
    context = multiprocessing.get_context("spawn")
    ready, done = context.Event(), context.Event()
    learner = context.Process(target=_learner_trains, args=(memory, trained(memory.metric), ready, done))
    learner.start()
    assert ready.wait(60)
    out = context.Queue()
    queries = points(3, seed=12)
    worker = context.Process(target=_worker_reads, args=(memory, queries, out))
    worker.start()
    got = torch.tensor(out.get(timeout=60), dtype=torch.float64)
    worker.join(60)
    done.set()
    learner.join(60)
    assert worker.exitcode == 0 and learner.exitcode == 0
    assert len(memory) == 25  # the worker's write is here
    assert torch.allclose(got, exact(memory, *queries))  # in the learner's trained space
    assert torch.equal(memory.keys[:25], memory.metric(memory.states[:25]))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_a_keyed_memory_on_cuda():
    memory = keyed_memory().to("cuda")
    memory.add(*points(10))
    q = points(3, seed=1)
    assert torch.allclose(memory.penalty(*q).cpu(), keyed_memory_like(memory).penalty(*q))


def keyed_memory_like(memory: FailureMemory) -> FailureMemory:
    cpu = keyed_memory()
    cpu.load_state_dict({k: v.cpu() for k, v in memory.state_dict().items()})
    return cpu
