"""The indexed penalty (dmm_rl.kernels): equal to the float64 dense form within 1e-6 + 1e-5 * P, exact
after adds, ring overwrites, clear and load_state_dict; the discrete-action factorisation; the auto choice."""

import pytest
import torch

import dmm_rl.kernels.backend as backend_module
from dmm_rl import FailureMemory
from dmm_rl.kernels import tiled as kernels
from dmm_rl.penalty import ActionSpace, FailurePenalty

AGGREGATES = ["sum", "max", "noisy_or"]


@pytest.mark.parametrize("aggregate", AGGREGATES)
@pytest.mark.parametrize(
    "n, state_dim, sigma, kind",
    [
        (3000, 4, 0.3, "spread"),
        (2000, 2, 0.1, "clustered"),
        (2000, 3, 0.5, "lattice"),
        (1500, 8, 1.0, "spread"),
        (1000, 1, 0.05, "lattice"),
    ],
)
def test_indexed_matches_float64_dense(
    aggregate, n, state_dim, sigma, kind, filled, reference, assert_within_tolerance
):
    memory, qs, qa, _ = filled(n, state_dim, aggregate, sigma, kind, penalty_mode="indexed")
    assert memory.penalty_path == "indexed"
    assert_within_tolerance(memory.penalty(qs, qa), reference(memory, qs, qa))
    assert memory.backend.cache.index is not None and memory.backend.cache.groups is not None  # factorised


@pytest.mark.parametrize("aggregate", AGGREGATES)
def test_float64_memory_and_state_scale(aggregate, filled, reference, assert_within_tolerance):
    memory, qs, qa, _ = filled(
        2000, 3, aggregate, 0.4, dtype=torch.float64, state_scale=[2.0, 0.5, 1.0], penalty_mode="indexed"
    )
    got = memory.penalty(qs, qa)
    assert got.dtype == torch.float64
    assert_within_tolerance(got, reference(memory, qs, qa))


@pytest.mark.parametrize("aggregate", AGGREGATES)
def test_continuous_actions_index_the_joined_vectors(aggregate, reference, assert_within_tolerance):
    g = torch.Generator().manual_seed(3)
    memory = FailureMemory(3, 2, sigma=0.5, capacity=2000, aggregate=aggregate, penalty_mode="indexed")
    memory.add(torch.randn(2000, 3, generator=g), torch.rand(2000, 2, generator=g))
    qs, qa = torch.randn(64, 3, generator=g), torch.rand(64, 2, generator=g)
    assert_within_tolerance(memory.penalty(qs, qa), reference(memory, qs, qa))
    assert memory.backend.cache.groups is None


@pytest.mark.parametrize("aggregate", AGGREGATES)
def test_factorised_equals_direct_for_one_hot_actions(
    aggregate, monkeypatch, filled, reference, assert_within_tolerance
):
    memory, qs, qa, _ = filled(1500, 3, aggregate, 0.6, n_actions=3, penalty_mode="indexed")
    factorised = memory.penalty(qs, qa)
    assert memory.backend.cache.groups is not None
    monkeypatch.setattr(kernels, "MAX_GROUPS", 0)  # no factorisation: one index over [state, action]
    memory.invalidate_index()
    direct = memory.penalty(qs, qa)
    assert memory.backend.cache.groups is None
    exact = reference(memory, qs, qa)
    assert_within_tolerance(factorised, exact)
    assert_within_tolerance(direct, exact)


@pytest.mark.parametrize("mode", ["dense", "indexed"])
@pytest.mark.parametrize("aggregate", AGGREGATES)
def test_every_action_is_each_action(mode, aggregate, filled, reference, assert_within_tolerance):
    memory, qs, _, _ = filled(1500, 3, aggregate, 0.5, n_actions=3, penalty_mode=mode)
    every = FailurePenalty(memory, ActionSpace(True, 3)).every_action(qs)
    assert torch.equal(every, memory.penalty(qs, torch.eye(3).expand(len(qs), 3, 3)))  # K actions per state
    assert every.shape == (len(qs), 3)
    for a in range(3):
        qa = torch.eye(3)[a].expand(len(qs), -1)
        assert_within_tolerance(every[:, a], reference(memory, qs, qa))


@pytest.mark.parametrize("aggregate", AGGREGATES)
def test_adding_after_querying_stays_exact(aggregate, filled, reference, assert_within_tolerance):
    memory, qs, qa, g = filled(2048, 3, aggregate, 0.3, capacity=2100, penalty_mode="indexed")
    memory.penalty(qs, qa)
    built = memory.backend.cache
    assert built.built_total == 2048  # the index holds [0, 2048): a multiple of its tail limit, 256
    # points near the queries go to the dense tail: the index is not rebuilt
    memory.add(qs[:40] + 0.01, qa[:40])
    assert_within_tolerance(memory.penalty(qs, qa), reference(memory, qs, qa))
    # the ring wraps: new points overwrite indexed ones, which must leave the index
    memory.add(qs * 0.5, qa)
    memory.add(torch.randn(60, 3, generator=g), torch.eye(2)[torch.randint(2, (60,), generator=g)])
    assert int(memory.total_added) > memory.capacity and memory.backend.cache is built
    assert_within_tolerance(memory.penalty(qs, qa), reference(memory, qs, qa))
    assert memory.backend.cache is built and int(memory.total_added) - built.built_total <= built.tail_limit
    # a long tail triggers a rebuild, still exact
    memory.add(torch.randn(2000, 3, generator=g), torch.eye(2)[torch.randint(2, (2000,), generator=g)])
    assert_within_tolerance(memory.penalty(qs, qa), reference(memory, qs, qa))
    assert memory.backend.cache is not built


def test_clear_and_load_state_dict_drop_the_index(filled, reference, assert_within_tolerance):
    memory, qs, qa, g = filled(2000, 3, "sum", 0.4, penalty_mode="indexed")
    memory.penalty(qs, qa)
    memory.clear()
    assert torch.equal(memory.penalty(qs, qa), torch.zeros(len(qs)))
    memory.add(qs[:5], qa[:5])
    assert_within_tolerance(memory.penalty(qs, qa), reference(memory, qs, qa))
    other, _, _, _ = filled(2000, 3, "sum", 0.4, seed=7)
    memory.load_state_dict(other.state_dict())
    assert_within_tolerance(memory.penalty(qs, qa), reference(other, qs, qa))


def test_index_is_not_persisted(filled):
    memory, qs, qa, _ = filled(2000, 3, "max", 0.3, penalty_mode="indexed")
    memory.penalty(qs, qa)
    assert set(memory.state_dict()) == {"sigma", "state_scale", "states", "actions", "weights", "total_added"}
    assert "penalty_mode" not in memory.config()


def test_auto_picks_dense_for_tiny_memories_and_high_dims(filled, reference, assert_within_tolerance):
    tiny, qs, qa, _ = filled(50, 4, "max", 0.3)
    assert tiny.penalty_mode == "auto" and tiny.penalty_path == "dense"
    size = backend_module.INDEX_MIN_SIZE["max"][4]
    large, qs, qa, _ = filled(size, 4, "max", 0.3)
    assert large.penalty_path == "indexed"
    assert_within_tolerance(large.penalty(qs, qa), reference(large, qs, qa))
    wide, _, _, _ = filled(size, backend_module.INDEX_MAX_DIM + 1, "max", 0.3)
    assert wide.penalty_path == "dense"
    large.penalty_mode = "dense"
    assert large.penalty_path == "dense"
    with pytest.raises(ValueError, match="penalty_mode must be one of"):
        FailureMemory(2, 2, penalty_mode="fast")


@pytest.mark.parametrize("mode", ["dense", "indexed"])
def test_far_queries_give_exact_zero(mode, filled):
    for aggregate in AGGREGATES:
        memory, _, qa, _ = filled(2000, 2, aggregate, 0.1, penalty_mode=mode)
        far = torch.full((len(qa), 2), 30.0)
        assert torch.equal(memory.penalty(far, qa), torch.zeros(len(qa)))


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")
@pytest.mark.parametrize(
    "dtype, coordinate", [(torch.float64, 1.8e290), (torch.float32, 3.4028235e38), (torch.float32, 1e18)]
)
def test_huge_coordinates_take_the_dense_path(dtype, coordinate):
    """Beyond MAX_ABS the float32 bounds overflow and queries meet the FAR markers: dense answers."""
    memory = FailureMemory(1, 1, sigma=1.0, capacity=64, dtype=dtype, penalty_mode="indexed")
    memory.add(torch.zeros(1, 1, dtype=dtype), torch.zeros(1, 1, dtype=dtype))
    queries = torch.tensor([[0.0], [0.0], [coordinate]], dtype=dtype)
    p = memory.penalty(queries, torch.zeros(3, 1, dtype=dtype))
    assert p.tolist() == [1.0, 1.0, 0.0]
    memory.add(queries[2:], torch.zeros(1, 1, dtype=dtype))  # a huge point
    p = memory.penalty(torch.zeros(2, 1, dtype=dtype), torch.zeros(2, 1, dtype=dtype))
    assert p.tolist() == [1.0, 1.0]


@pytest.mark.parametrize("aggregate", AGGREGATES)
def test_same_points_give_the_same_bits_whatever_the_query_history(aggregate, filled):
    """While the ring has not wrapped, what the index holds is a function of ``total_added``: a memory queried
    after every add and a fresh copy of its points answer bit for bit alike (a resumed run needs it)."""
    memory, qs, qa, g = filled(3000, 4, aggregate, 0.3, capacity=20_000)
    for n in (1, 50, 300, 700):  # crosses rebuilds and the auto path's choice
        memory.add(torch.randn(n, 4, generator=g), torch.eye(2)[torch.randint(2, (n,), generator=g)])
        memory.penalty(qs, qa)
        fresh = FailureMemory(4, 2, sigma=0.3, capacity=20_000, aggregate=aggregate)
        fresh.load_state_dict(memory.state_dict())
        assert memory.penalty_path == fresh.penalty_path
        assert torch.equal(memory.penalty(qs, qa), fresh.penalty(qs, qa))
        every = torch.eye(2).expand(len(qs), 2, 2)
        assert torch.equal(memory.penalty(qs, every), fresh.penalty(qs, every))
