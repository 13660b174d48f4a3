"""Training flushes denormal floats (``RunConfig.flush_denormal``, on by default; a guard against the slow
path of denormal arithmetic in the eager Adam): the updates stay what they were, and the caller's own
setting comes back."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from dmm_rl.agents.dqn import DQNConfig, make_trainer
from dmm_rl.runs.training import flushed_denormals, flushes_denormals

CAN_FLUSH = torch.set_flush_denormal(True)
torch.set_flush_denormal(False)
pytestmark = pytest.mark.skipif(not CAN_FLUSH, reason="this CPU cannot flush denormals")


@pytest.fixture(autouse=True)
def denormals_kept():
    """Every test starts and ends with the process default: denormals kept."""
    torch.set_flush_denormal(False)
    yield
    torch.set_flush_denormal(False)


def test_inside_denormals_are_flushed_and_the_setting_comes_back():
    tiny = torch.tensor([1e-30])
    assert not flushes_denormals() and float(tiny * 1e-10) > 0
    with flushed_denormals():
        assert flushes_denormals() and float(tiny * 1e-10) == 0
    assert not flushes_denormals()
    with flushed_denormals(enabled=False):
        assert not flushes_denormals()


def test_a_caller_that_flushes_already_keeps_flushing():
    torch.set_flush_denormal(True)
    with flushed_denormals():
        pass
    assert flushes_denormals()


def test_the_setting_comes_back_after_an_error():
    with pytest.raises(RuntimeError), flushed_denormals():
        raise RuntimeError("inside")
    assert not flushes_denormals()


def test_adam_on_denormal_moments_updates_the_same_with_them_flushed():
    """The mechanism the default rests on: a third of the weights (units that stopped learning) get
    gradients of 1e-19, whose squares' moving average is denormal, the rest ordinary ones; 50 Adam steps:
    flushing changes the moments, not one bit of the parameters."""
    g = torch.Generator().manual_seed(0)
    start = torch.empty(4096).uniform_(-0.1, 0.1, generator=g)
    stopped = torch.rand(4096, generator=g) < 0.3
    grads = [torch.randn(4096, generator=g).mul_(1e-3).masked_fill_(stopped, 1e-19) for _ in range(50)]

    def trained(flush: bool) -> tuple[torch.Tensor, torch.Tensor]:
        p = start.clone().requires_grad_()
        adam = torch.optim.Adam([p], lr=5e-4)
        with flushed_denormals(flush):
            for grad in grads:
                p.grad = grad.clone()
                adam.step()
        return p.detach(), adam.state[p]["exp_avg_sq"]

    (kept, kept_v), (flushed, flushed_v) = trained(False), trained(True)
    tiny = torch.finfo(torch.float32).tiny
    assert ((kept_v > 0) & (kept_v < tiny)).any()  # the moments did go denormal
    assert not ((flushed_v > 0) & (flushed_v < tiny)).any()
    assert torch.equal(kept, flushed)


def test_a_run_trains_the_same_network_with_denormals_flushed_or_kept():
    config = DQNConfig(
        max_frames=1536, learning_starts=256, updates_per_batch=16, hidden=(32, 32), target_return=None,
        test_episodes=1, log_dir=None, progress=False,
    )  # fmt: skip

    def params(flush: bool) -> list[torch.Tensor]:
        trainer = make_trainer(dataclasses.replace(config, flush_denormal=flush))
        try:
            trainer.run()
            return [p.detach().clone() for p in trainer.agent.loss.parameters()]
        finally:
            trainer.close()

    flushed = params(True)
    assert not flushes_denormals()  # the caller's setting, as it was
    for p, q in zip(params(False), flushed):
        assert torch.equal(p, q)
