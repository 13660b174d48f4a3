"""The gradient step's clip is torch's ``clip_grad_norm_``, bit for bit, for every kind of gradients."""

from __future__ import annotations

import pytest
import torch

from dmm_rl.runs.update import clip_grad_norm


def params(scale: float, dtypes=(torch.float32,), missing: bool = False) -> list[torch.nn.Parameter]:
    """Parameters with gradients of norm about ``scale`` (one without a gradient when ``missing``)."""
    g = torch.Generator().manual_seed(0)
    shapes = [(256, 4), (256,), (256, 256), (256,), (2, 256), (2,)]
    out = []
    for i, shape in enumerate(shapes):
        p = torch.nn.Parameter(torch.randn(shape, generator=g, dtype=dtypes[i % len(dtypes)]))
        p.grad = torch.randn(shape, generator=g, dtype=p.dtype) * scale / 300
        out.append(p)
    if missing:
        out[1].grad = None
    return out


@pytest.mark.parametrize(
    "case",
    [
        dict(scale=100.0),  # clipped
        dict(scale=1.0),  # below the norm: multiplied by 1.0
        dict(scale=100.0, missing=True),
        dict(scale=100.0, dtypes=(torch.float64,)),
        dict(scale=100.0, dtypes=(torch.float32, torch.float64)),  # mixed: torch's own grouping
        dict(scale=float("inf")),
        dict(scale=float("nan")),
    ],
)
def test_clip_is_torchs_bit_for_bit(case):
    ours, torchs = params(**case), params(**case)
    clip_grad_norm(ours, 10.0)
    torch.nn.utils.clip_grad_norm_(torchs, 10.0)
    for p, q in zip(ours, torchs):
        assert (p.grad is None) == (q.grad is None)
        if p.grad is not None:
            torch.testing.assert_close(p.grad, q.grad, rtol=0, atol=0, equal_nan=True)


def test_clip_without_gradients_does_nothing():
    p = torch.nn.Parameter(torch.ones(3))
    clip_grad_norm([p], 1.0)
    assert p.grad is None
