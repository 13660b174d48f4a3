"""The gradient step's fused Adam is torch's ``Adam(fused=True).step()``, bit for bit, and anything it does
not cover goes to torch's step."""

from __future__ import annotations

import copy

import pytest
import torch

from dmm_rl.runs.update import FusedAdamStep


def net() -> torch.nn.Module:
    torch.manual_seed(0)
    return torch.nn.Sequential(torch.nn.Linear(4, 32), torch.nn.ReLU(), torch.nn.Linear(32, 2))


def train(model: torch.nn.Module, optim: torch.optim.Optimizer, step, steps: int = 6, skip=None) -> None:
    """``steps`` steps of a fixed regression; ``skip``: a parameter left without a gradient at step 3."""
    g = torch.Generator().manual_seed(1)
    for i in range(steps):
        x, y = torch.randn(16, 4, generator=g), torch.randn(16, 2, generator=g)
        optim.zero_grad(set_to_none=True)
        torch.nn.functional.mse_loss(model(x), y).backward()
        if skip is not None and i == 3:
            skip(model).grad = None
        step()


def assert_same(a: torch.nn.Module, b: torch.nn.Module, oa: torch.optim.Optimizer, ob: torch.optim.Optimizer):
    for p, q in zip(a.parameters(), b.parameters()):
        torch.testing.assert_close(p, q, rtol=0, atol=0)
    for sa, sb in zip(oa.state.values(), ob.state.values()):
        for key in sa:
            torch.testing.assert_close(sa[key], sb[key], rtol=0, atol=0)


def pair(**kwargs) -> tuple:
    ours, torchs = net(), net()
    make = kwargs.pop("optimizer", torch.optim.Adam)
    groups = kwargs.pop("groups", False)

    def params(m):
        if groups:  # two groups with their own learning rates
            return [{"params": m[0].parameters()}, {"params": m[2].parameters(), "lr": 3e-3}]
        return m.parameters()

    oa = make(params(ours), lr=1e-2, fused=True, **kwargs)
    ob = make(params(torchs), lr=1e-2, fused=True, **kwargs)
    return ours, torchs, oa, ob


@pytest.mark.parametrize(
    "case",
    [
        {},
        {"weight_decay": 0.1},
        {"maximize": True, "betas": (0.8, 0.9), "eps": 1e-6},
        {"groups": True},
        {"amsgrad": True},  # torch's step
        {"optimizer": torch.optim.AdamW},  # torch's step
    ],
)
def test_fused_adam_is_torchs_bit_for_bit(case):
    ours, torchs, oa, ob = pair(**case)
    train(ours, oa, FusedAdamStep(oa))
    train(torchs, ob, ob.step)
    assert_same(ours, torchs, oa, ob)


def test_the_kernel_is_called_directly_once_the_state_exists():
    model, _, optim, _ = pair()
    step = FusedAdamStep(optim)
    assert step._kernel_calls() == []  # no gradients: nothing to step, as torch's step
    for p in model.parameters():
        p.grad = torch.zeros_like(p)
    assert step._kernel_calls() is None  # no state yet: torch's step makes it
    train(model, optim, step, steps=1)
    calls = step._kernel_calls()
    assert calls is not None and len(calls[0][0][0]) == 4
    optim.register_step_pre_hook(lambda *args: None)
    assert step._kernel_calls() is None  # a hook: torch's step, which runs it


def test_a_parameter_without_gradient_and_a_loaded_state():
    ours, torchs, oa, ob = pair()
    skip = lambda m: m[0].bias  # noqa: E731
    train(ours, oa, FusedAdamStep(oa), skip=skip)
    train(torchs, ob, ob.step, skip=skip)
    assert_same(ours, torchs, oa, ob)
    # a state loaded into the optimizer (a resumed run): the next steps use the loaded tensors
    saved = ob.state_dict()
    oa.load_state_dict(copy.deepcopy(saved))  # copies: a loaded state may keep the given tensors
    ob.load_state_dict(copy.deepcopy(saved))
    train(ours, oa, FusedAdamStep(oa), steps=3)
    train(torchs, ob, ob.step, steps=3)
    assert_same(ours, torchs, oa, ob)


def test_hooks_still_run():
    model, _, optim, _ = pair()
    seen = []
    optim.register_step_post_hook(lambda *args: seen.append(1))
    train(model, optim, FusedAdamStep(optim), steps=3)
    assert seen == [1, 1, 1]
