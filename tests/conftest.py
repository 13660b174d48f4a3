"""Shared fixtures: filled failure memories, and the exact float64 penalty that every path must meet."""

import pytest
import torch

from dmm_rl import FailureMemory


def _reference(memory: FailureMemory, states, actions) -> torch.Tensor:
    """The exact penalty: the dense path in float64 on the memory's own (stored) points."""
    exact = FailureMemory(
        memory.state_dim,
        memory.action_dim,
        sigma=float(memory.sigma),
        capacity=memory.capacity,
        state_scale=None if memory.state_scale.numel() == 0 else memory.state_scale.tolist(),
        aggregate=memory.aggregate,
        dtype=torch.float64,
        penalty_mode="dense",
    )
    state = memory.state_dict()
    exact.load_state_dict({k: v.double() if v.is_floating_point() else v for k, v in state.items()})
    return exact.penalty(states.double(), actions.double())


def _assert_within_tolerance(got: torch.Tensor, exact: torch.Tensor) -> None:
    err = (got.double() - exact).abs()
    tol = 1e-6 + 1e-5 * exact.abs()
    worst = int((err / tol).argmax())
    assert (err <= tol).all(), f"query {worst}: got {float(got[worst])}, exact {float(exact[worst])}"


def _data(kind: str, n: int, state_dim: int, g: torch.Generator) -> torch.Tensor:
    if kind == "spread":
        return torch.randn(n, state_dim, generator=g)
    if kind == "clustered":  # a few tight clusters far apart: tiles much narrower than the spread
        centres = 4 * torch.randn(5, state_dim, generator=g)
        return centres[torch.randint(5, (n,), generator=g)] + 0.05 * torch.randn(n, state_dim, generator=g)
    # "lattice": values on a coarse grid, so that many points sit exactly on tile and box borders (and repeat)
    return torch.randint(-6, 7, (n, state_dim), generator=g).float() * 0.25


def _queries(points: torch.Tensor, g: torch.Generator, n: int = 72) -> torch.Tensor:
    """Near the data, between points, on the points themselves, and far from everything."""
    near = points[torch.randint(len(points), (n // 3,), generator=g)] + 0.1 * torch.randn(
        n // 3, points.shape[1], generator=g
    )
    on = points[torch.randint(len(points), (n // 6,), generator=g)]
    spread = 2 * torch.randn(n - n // 3 - 2 * (n // 6), points.shape[1], generator=g)
    far = 40 + torch.randn(n // 6, points.shape[1], generator=g)
    return torch.cat([near, on, spread, far])


def _filled(n, state_dim, aggregate, sigma, kind="spread", n_actions=2, seed=0, **kw) -> tuple:
    g = torch.Generator().manual_seed(seed)
    memory = FailureMemory(
        state_dim, n_actions, sigma=sigma, capacity=kw.pop("capacity", n), aggregate=aggregate, **kw
    )
    points = _data(kind, n, state_dim, g)
    memory.add(points, torch.eye(n_actions)[torch.randint(n_actions, (n,), generator=g)])
    qs = _queries(points, g)
    qa = torch.eye(n_actions)[torch.randint(n_actions, (len(qs),), generator=g)]
    return memory, qs, qa, g


@pytest.fixture(scope="session")
def filled():
    """``filled(n, state_dim, aggregate, sigma, kind="spread", n_actions=2, seed=0, **memory_kwargs)`` ->
    ``(memory, query states, query actions, generator)``: a memory of ``n`` points of a kind ("spread",
    "clustered", "lattice") and queries near them, on them, between and far from them."""
    return _filled


@pytest.fixture(scope="session")
def reference():
    """``reference(memory, states, actions)``: the exact penalty (dense, float64, the stored points)."""
    return _reference


def _reference_all(memory: FailureMemory, states: torch.Tensor) -> torch.Tensor:
    eye = torch.eye(memory.action_dim)
    columns = [_reference(memory, states, eye[a].expand(len(states), -1)) for a in range(memory.action_dim)]
    return torch.stack(columns, 1)


@pytest.fixture(scope="session")
def reference_all():
    """``reference_all(memory, states)``: the exact penalty of every one-hot action, ``[B, A]``."""
    return _reference_all


@pytest.fixture(scope="session")
def assert_within_tolerance():
    """``assert_within_tolerance(got, exact)``: within the indexed bound ``1e-6 + 1e-5 * P``."""
    return _assert_within_tolerance
