"""Properties of the DMM penalty for any memory and query: hypothesis, 1000 examples on small memories.

Every property is checked for each aggregate, both dtypes and each compute path of the memory (the dense
exact form and, where the memory has one, the tiled index, forced even on tiny memories).
"""

from __future__ import annotations

import inspect

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from dmm_rl import FailureMemory

AGGREGATES = ("sum", "max", "noisy_or")
PATHS = ("dense", "indexed") if "penalty_mode" in inspect.signature(FailureMemory).parameters else ("auto",)
# The indexed path is within ATOL + RTOL * P of the exact value (dense: float rounding only).
ATOL, RTOL = 2e-6, 2e-5
# deadline None: the first calls of a path are slow (imports, index build); fixed examples, no database
FAST = settings(deadline=None, suppress_health_check=[HealthCheck.too_slow], database=None, derandomize=True)


def make_memory(shape: tuple[int, int], sigma: float, aggregate: str, dtype: torch.dtype, path: str):
    kwargs = {} if path == "auto" else {"penalty_mode": path}
    return FailureMemory(*shape, sigma=sigma, capacity=64, aggregate=aggregate, dtype=dtype, **kwargs)


@st.composite
def cases(draw, wide: bool = False, points: tuple[int, int] = (0, 12), paths: tuple[str, ...] = PATHS):
    """A memory's settings, its points and some queries. ``wide`` draws values over float32's whole finite
    range (distances overflow float32) and float64 values up to 1e150 (see the regression test below);
    otherwise values from [-5, 5], where kernels are neither all 0 nor all 1."""
    dtype = draw(st.sampled_from([torch.float32, torch.float64]))
    state_dim, action_dim = draw(st.integers(1, 4)), draw(st.integers(1, 3))
    n, queries = draw(st.integers(*points)), draw(st.integers(1, 6))
    width = 32 if dtype == torch.float32 else 64
    if not wide:
        values = st.floats(-5, 5, width=width)
    elif dtype == torch.float32:
        values = st.floats(allow_nan=False, allow_infinity=False, width=32)
    else:
        values = st.floats(-1e150, 1e150)

    def array(rows: int, cols: int) -> torch.Tensor:
        np_dtype = np.float32 if dtype == torch.float32 else np.float64
        return torch.tensor(draw(hnp.arrays(np_dtype, (rows, cols), elements=values)))

    return {
        "shape": (state_dim, action_dim),
        "sigma": draw(st.floats(0.05, 5.0)),
        "aggregate": draw(st.sampled_from(AGGREGATES)),
        "dtype": dtype,
        "path": draw(st.sampled_from(paths)),
        "points": (array(n, state_dim), array(n, action_dim)),
        "queries": (array(queries, state_dim), array(queries, action_dim)),
    }


def filled(case: dict, order: torch.Tensor | None = None) -> FailureMemory:
    memory = make_memory(case["shape"], case["sigma"], case["aggregate"], case["dtype"], case["path"])
    states, actions = case["points"]
    if order is not None:
        states, actions = states[order], actions[order]
    memory.add(states, actions)
    return memory


@settings(FAST, max_examples=300)
@given(cases())
def test_nonnegative_and_bounded(case):
    memory = filled(case)
    p = memory.penalty(*case["queries"])
    bound = len(memory) if case["aggregate"] == "sum" else 1.0
    assert p.shape == (case["queries"][0].shape[0],) and p.dtype == case["dtype"]
    assert torch.isfinite(p).all() and (p >= 0).all()
    assert (p <= bound * (1 + RTOL) + ATOL).all(), (p, bound)


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")
def test_never_nan_for_finite_input(path):
    """Huge values: distances overflow, kernels underflow to 0, and the penalty is never NaN (nor above
    its bound)."""

    @settings(FAST, max_examples=100)
    @given(cases(wide=True, paths=(path,)))
    def check(case):
        memory = filled(case)
        p = memory.penalty(*case["queries"])
        bound = len(memory) if case["aggregate"] == "sum" else 1.0
        assert not torch.isnan(p).any() and (p >= 0).all() and (p <= bound * (1 + RTOL) + ATOL).all(), p

    check()


@pytest.mark.skipif("indexed" not in PATHS, reason="no indexed path")
@pytest.mark.parametrize(
    "dtype, coordinate",
    [(torch.float64, 1.8e290), (torch.float32, 3.4028235e38), (torch.float32, 1e18)],
    ids=["float64-1.8e290", "float32-max", "float32-1e18"],
)
def test_indexed_huge_coordinate(dtype, coordinate):
    """Regressions found by test_never_nan_for_finite_input (the indexed path once gave NaN or 15): one
    failure at 0, queries at it and far away; the dense path gives 1, 1, 0."""
    memory = make_memory((1, 1), 1.0, "sum", dtype, "indexed")
    memory.add(torch.zeros(1, 1, dtype=dtype), torch.zeros(1, 1, dtype=dtype))
    p = memory.penalty(
        torch.tensor([[0.0], [0.0], [coordinate]], dtype=dtype), torch.zeros(3, 1, dtype=dtype)
    )
    assert p.tolist()[:2] == [1.0, 1.0] and p[2] <= 1e-30, p


@settings(FAST, max_examples=100)
@given(cases(points=(0, 0)))
def test_empty_memory_gives_zero(case):
    memory = filled(case)
    assert len(memory) == 0
    assert torch.equal(
        memory.penalty(*case["queries"]), torch.zeros(case["queries"][0].shape[0], dtype=case["dtype"])
    )


@settings(FAST, max_examples=250)
@given(cases(), st.randoms(use_true_random=False))
def test_order_of_the_memory_is_irrelevant(case, rnd):
    n = case["points"][0].shape[0]
    order = list(range(n))
    rnd.shuffle(order)
    p = filled(case).penalty(*case["queries"])
    q = filled(case, torch.tensor(order, dtype=torch.long)).penalty(*case["queries"])
    torch.testing.assert_close(q, p, rtol=RTOL, atol=ATOL)


@settings(FAST, max_examples=250)
@given(cases(points=(1, 1)), st.floats(0, 3), st.floats(0, 3))
def test_decreasing_with_distance_from_one_failure(case, t1, t2):
    """Along any ray from a single failure (same action), the penalty falls; at the failure it is 1."""
    memory = filled(case)
    (state,), (action,) = case["points"]
    direction = case["queries"][0][0]
    if not direction.abs().max() > 0:
        direction = torch.ones_like(direction)
    near, far = sorted((t1, t2))
    queries = torch.stack([state, state + near * direction, state + far * direction])
    p = memory.penalty(queries, action.expand(3, -1))
    assert p[0] == pytest.approx(1.0, abs=ATOL)
    assert p[0] + ATOL >= p[1] and p[1] + ATOL + RTOL * p[1] >= p[2], p
