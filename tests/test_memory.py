"""FailureMemory: eq. 1 exactly, the ring, persistence and bad input."""

import math

import pytest
import torch

import dmm_rl.kernels.backend as backend_module
from dmm_rl import FailureMemory


def brute_force(states, actions, fs, fa, sigma, scale=None, aggregate="sum"):
    """Eq. 1 (and the bounded aggregates) as a plain double loop in float64."""
    out = []
    for s, a in zip(states.tolist(), actions.tolist()):
        ks = []
        for si, ai in zip(fs.tolist(), fa.tolist()):
            d2 = sum(((x - y) / (scale[j] if scale else 1.0)) ** 2 for j, (x, y) in enumerate(zip(s, si)))
            d2 += sum((x - y) ** 2 for x, y in zip(a, ai))
            ks.append(math.exp(-d2 / (2 * sigma**2)))
        if aggregate == "sum":
            out.append(sum(ks))
        elif aggregate == "max":
            out.append(max(ks))
        else:
            out.append(1 - math.prod(1 - k for k in ks))
    return torch.tensor(out, dtype=torch.float64)


def filled(n=50, state_dim=3, action_dim=2, **kw):
    g = torch.Generator().manual_seed(0)
    memory = FailureMemory(state_dim, action_dim, capacity=kw.pop("capacity", 1000), **kw)
    states = torch.randn(n, state_dim, generator=g, dtype=torch.float64)
    actions = torch.eye(action_dim, dtype=torch.float64)[torch.randint(action_dim, (n,), generator=g)]
    memory.add(states, actions)
    return memory, states, actions


@pytest.mark.parametrize("aggregate", ["sum", "max", "noisy_or"])
@pytest.mark.parametrize("scale", [None, [2.0, 0.5, 1.0]])
def test_penalty_matches_brute_force(aggregate, scale):
    memory, fs, fa = filled(state_scale=scale, sigma=0.7, aggregate=aggregate, dtype=torch.float64)
    g = torch.Generator().manual_seed(1)
    qs = torch.randn(20, 3, generator=g, dtype=torch.float64)
    qa = torch.eye(2, dtype=torch.float64)[torch.randint(2, (20,), generator=g)]
    expected = brute_force(qs, qa, fs, fa, 0.7, scale, aggregate)
    got = memory.penalty(qs, qa)
    assert got.dtype == torch.float64 and got.shape == (20,)
    torch.testing.assert_close(got, expected, rtol=1e-9, atol=0)


def test_float32_default_is_close_to_float64():
    m32, fs, fa = filled(sigma=0.5)
    m64, _, _ = filled(sigma=0.5, dtype=torch.float64)
    qs, qa = fs[:10] + 0.1, fa[:10]
    assert m32.penalty(qs, qa).dtype == torch.float32
    torch.testing.assert_close(m32.penalty(qs, qa).double(), m64.penalty(qs, qa), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("aggregate", ["sum", "max", "noisy_or"])
def test_chunked_equals_unchunked(monkeypatch, aggregate):
    memory, fs, fa = filled(n=300, aggregate=aggregate, dtype=torch.float64)
    qs, qa = fs[:40] * 0.9, fa[:40]
    whole = memory.penalty(qs, qa)
    monkeypatch.setattr(backend_module, "CHUNK_BYTES", 16 * 8 * 40)  # a few points per chunk
    torch.testing.assert_close(memory.penalty(qs, qa), whole, rtol=1e-12, atol=0)


def test_empty_memory_gives_zeros():
    memory = FailureMemory(4, 2)
    assert len(memory) == 0
    assert torch.equal(memory.penalty(torch.randn(5, 4), torch.ones(5, 2)), torch.zeros(5))


def test_bounded_aggregates_stay_in_unit_interval():
    for aggregate in ("max", "noisy_or"):
        memory, fs, fa = filled(n=200, aggregate=aggregate, sigma=2.0)
        p = memory.penalty(fs, fa)
        assert (p >= 0).all() and (p <= 1).all()
    memory, fs, fa = filled(n=200, aggregate="sum", sigma=2.0)
    assert memory.penalty(fs, fa).max() > 1  # the paper's sum grows with the number of failures


def test_ring_overwrites_oldest():
    memory = FailureMemory(1, 1, sigma=0.1, capacity=3, dtype=torch.float64)
    memory.add(torch.arange(5.0).reshape(5, 1), torch.zeros(5, 1))
    assert len(memory) == 3 and int(memory.total_added) == 5
    p = memory.penalty(torch.arange(5.0).reshape(5, 1), torch.zeros(5, 1))
    assert p[:2].max() < 1e-10 and torch.allclose(p[2:], torch.ones(3, dtype=torch.float64))
    memory.add(torch.tensor([[10.0]] * 5), torch.zeros(5, 1))  # a batch larger than the ring keeps its newest
    assert len(memory) == 3
    assert memory.penalty(torch.tensor([[4.0]]), torch.zeros(1, 1)) < 1e-10


def test_state_scale_divides_the_state():
    scaled = FailureMemory(2, 1, sigma=1.0, state_scale=[10.0, 10.0])
    raw = FailureMemory(2, 1, sigma=1.0)
    for m in (scaled, raw):
        m.add(torch.zeros(1, 2), torch.zeros(1, 1))
    q = torch.tensor([[3.0, 4.0]])
    torch.testing.assert_close(scaled.penalty(q, torch.zeros(1, 1)), raw.penalty(q / 10, torch.zeros(1, 1)))


def test_save_load_round_trip(tmp_path):
    memory, fs, fa = filled(capacity=30, sigma=0.4, state_scale=[1.0, 2.0, 3.0], aggregate="noisy_or")
    path = tmp_path / "sub" / "memory.pt"
    memory.save(path)
    loaded = FailureMemory.load(path)
    assert len(loaded) == len(memory) == 30
    assert loaded.config() == memory.config()
    torch.testing.assert_close(loaded.penalty(fs, fa), memory.penalty(fs, fa))
    # the ring order survives: the next add overwrites the same (oldest) point in both
    memory.add(fs[:1] + 5, fa[:1])
    loaded.add(fs[:1] + 5, fa[:1])
    torch.testing.assert_close(loaded.penalty(fs, fa), memory.penalty(fs, fa))
    assert list(tmp_path.joinpath("sub").iterdir()) == [path]  # no temp files left behind


def test_load_rejects_other_dims_version_and_garbage(tmp_path):
    memory, _, _ = filled()
    path = tmp_path / "m.pt"
    memory.save(path)
    with pytest.raises(ValueError, match=r"m\.pt.*state_dim=3.*state_dim=4"):
        FailureMemory.load(path, state_dim=4)
    payload = torch.load(path, weights_only=True)
    payload["format_version"] = 99
    torch.save(payload, tmp_path / "v99.pt")
    with pytest.raises(ValueError, match=r"v99\.pt.*version 99"):
        FailureMemory.load(tmp_path / "v99.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a torch file")
    with pytest.raises(ValueError, match=r"junk\.pt"):
        FailureMemory.load(tmp_path / "junk.pt")
    torch.save({"something": 1}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match=r"other\.pt: not a FailureMemory"):
        FailureMemory.load(tmp_path / "other.pt")


def test_failed_save_keeps_previous_file(tmp_path, monkeypatch):
    memory, fs, fa = filled()
    path = tmp_path / "m.pt"
    memory.save(path)
    before = path.read_bytes()
    memory.add(fs + 1, fa)

    def broken_save(obj, f):
        f.write(b"half a file")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        memory.save(path)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["m.pt"]


def test_state_dict_round_trip_and_mismatch():
    memory, fs, fa = filled(capacity=100)
    fresh = FailureMemory(3, 2, capacity=100)
    fresh.load_state_dict(memory.state_dict())
    assert len(fresh) == len(memory)
    torch.testing.assert_close(fresh.penalty(fs, fa), memory.penalty(fs, fa))
    with pytest.raises(ValueError, match="capacity, dim"):
        FailureMemory(3, 2, capacity=99).load_state_dict(memory.state_dict())


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"sigma": 0.0}, "sigma must be"),
        ({"sigma": -1.0}, "sigma must be"),
        ({"sigma": float("nan")}, "sigma must be"),
        ({"capacity": 0}, "capacity must be"),
        ({"state_dim": 0}, "state_dim must be"),
        ({"state_scale": [1.0, 0.0, 1.0]}, "state_scale must be finite and > 0"),
        ({"state_scale": [1.0, 2.0]}, "state_scale must have 3 values"),
        ({"aggregate": "mean"}, "aggregate must be one of"),
    ],
)
def test_bad_constructor_arguments(kwargs, message):
    args = {"state_dim": 3, "action_dim": 2, **kwargs}
    with pytest.raises(ValueError, match=message):
        FailureMemory(**args)


@pytest.mark.parametrize(
    "states, actions, message",
    [
        (torch.zeros(3), torch.zeros(3, 2), r"states must have shape \[B, 3\], got \(3,\)"),
        (torch.zeros(2, 4), torch.zeros(2, 2), r"states must have shape \[B, 3\], got \(2, 4\)"),
        (torch.zeros(2, 3), torch.zeros(2, 3), r"actions must have shape \[B, 2\]"),
        (torch.zeros(2, 3), torch.zeros(3, 2), "2 states but 3 actions"),
        (torch.tensor([[0.0, float("nan"), 0.0]]), torch.zeros(1, 2), "states contains NaN or inf"),
        (torch.zeros(1, 3), torch.tensor([[float("inf"), 0.0]]), "actions contains NaN or inf"),
    ],
)
def test_bad_input_raises_and_adds_nothing(states, actions, message):
    memory, _, _ = filled(n=5)
    for method in (memory.add, memory.penalty):
        with pytest.raises(ValueError, match=message):
            method(states, actions)
    assert len(memory) == 5 and int(memory.total_added) == 5


def test_a_refused_add_writes_nothing_even_on_a_wrapped_ring():
    """All or nothing: the donut kernel refuses weights, and the refusal comes before any slot is written."""
    memory = FailureMemory(2, 2, sigma=0.5, capacity=4, kernel="donut")
    memory.add(torch.arange(12.0).reshape(6, 2), torch.eye(2).repeat(3, 1))  # wrapped: holds points 2..5
    before = {k: v.clone() for k, v in memory.state_dict().items()}
    with pytest.raises(ValueError, match="donut kernel takes no weights"):
        memory.add(torch.zeros(3, 2), torch.eye(2)[[0, 1, 0]], torch.tensor([1.0, 0.5, 1.0]))
    assert all(torch.equal(before[k], v) for k, v in memory.state_dict().items())


def test_save_and_load_keep_a_wrapped_ring_as_it_was(tmp_path):
    memory = FailureMemory(1, 1, sigma=0.5, capacity=100)
    memory.add(torch.arange(250.0)[:, None], torch.ones(250, 1))
    memory.save(tmp_path / "m.pt")
    loaded = FailureMemory.load(tmp_path / "m.pt")
    assert int(loaded.total_added) == 250 and len(loaded) == 100
    assert torch.equal(loaded.states, memory.states)  # the same slots: the next add overwrites the oldest
    for m in (memory, loaded):
        m.add(torch.tensor([[999.0]]), torch.ones(1, 1))
    assert torch.equal(loaded.states, memory.states) and 150.0 not in loaded.states
    bigger = FailureMemory.load(tmp_path / "m.pt", capacity=500)  # another ring: the points, oldest first
    assert len(bigger) == 100 and bigger.states[:100, 0].tolist() == list(range(150, 250))
