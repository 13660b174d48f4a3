"""GradientStep: one gradient step of a TorchRL loss module, the same for every agent, eager or compiled.

A step is the loss (the sum of the loss module's outputs named by ``terms``), ``zero_grad``, ``backward``, an
optional clip of the gradients' norm (:func:`clip_grad_norm`), the optimizer's step and the target networks'
update. With ``compile``, ``torch.compile`` compiles the loss module's forward (AOTAutograd compiles its
backward with it) and the optimizer's step (inductor fuses Adam's element-wise updates; a fused Adam,
``torch.optim.Adam(fused=True)``, is one kernel already and steps eagerly); the clip and the target update
stay eager. Once warm (:data:`WARM_STEPS` steps on batches of one layout), the compiled loss checks only the
guards that told its compiled graphs apart (``torch.compiler.set_stance(skip_guard_eval_unsafe=True)``):
checking all ~4000 guards of the loss module and the batch's tensordict each call took a sixth of a compiled
update on one machine (2.82 vs 2.33 ms) and a tenth on a faster one (2.08 vs 1.90 ms;
``recipes/bench_overhead.py``), and a training loop feeds the same structure every step. A batch of another
layout (keys, shapes, dtypes, device) is checked in full until it is warm too, so it recompiles rather than
running a graph traced for another input; a trusted call that would recompile all the same (torch refuses to
under the stance) runs again with every guard checked. What a trusted call does not see: a change to the loss
module's own settings after the warm-up (its Python attributes: ``double_dqn``, a new loss function); build a
new step for those (no agent here changes them during a run). Inductor keeps its compiled graphs on disk
(``TORCHINDUCTOR_CACHE_DIR``, default under the temp folder), so the compile, about a minute on one core, is
paid once per machine; a later run loads them in seconds. A compiled step equals the eager one to float
rounding, not bit for bit (``tests/test_fast_update.py`` states the tolerance); the eager step is what the
pinned runs pin."""

from __future__ import annotations

import collections
import contextlib
from collections.abc import Iterator, Sequence

import torch
from tensordict import TensorDictBase

WARM_STEPS = 3  # compiled steps with every guard checked before only the differentiating ones are
_trust_warm_caches = True  # False inside every_guard_checked()


@contextlib.contextmanager
def every_guard_checked() -> Iterator[None]:
    """Inside, every compiled step checks all of Dynamo's guards at every call, as before the steps trusted
    their warm caches: the reference that benchmarks and tests hold the trusted step against."""
    global _trust_warm_caches
    saved, _trust_warm_caches = _trust_warm_caches, False
    try:
        yield
    finally:
        _trust_warm_caches = saved


def make_adam(params, lr: float, fused: bool, eps: float = 1e-8) -> torch.optim.Adam:
    """TorchRL's agents' Adam: torch's fused kernel when ``fused`` (faster, equal to float rounding), else
    its ``foreach`` implementation, which on a CPU makes the single-tensor loop's element-wise calls, in the
    same order, on lists of tensors (the same values bit for bit, with less Python a step: 0.13 against
    0.18 ms for PPO's two 64-64 MLPs on one thread)."""
    return torch.optim.Adam(params, lr=lr, eps=eps, fused=fused or None, foreach=None if fused else True)


class GradientStep:
    """One gradient step of ``loss`` (see the module docstring).

    Args:
        loss: the TorchRL loss module (``DQNLoss``, ``SACLoss``, ...).
        optim: the optimizer over its parameters.
        terms: the loss module's outputs whose sum is minimised (``("loss",)`` for ``DQNLoss``).
        target_updater: ``HardUpdate``/``SoftUpdate`` of the loss's target networks, stepped after each
            update (None: none).
        grad_clip: the gradients' norm is clipped to it (None: no clip).
        compile: compile the loss's forward and backward and the optimizer's step.
    """

    def __init__(
        self,
        loss: torch.nn.Module,
        optim: torch.optim.Optimizer,
        terms: Sequence[str],
        target_updater=None,
        grad_clip: float | None = None,
        compile: bool = False,
    ) -> None:
        self.loss, self.optim, self.terms = loss, optim, tuple(terms)
        self.target_updater, self.grad_clip = target_updater, grad_clip
        fused = any(group.get("fused") for group in optim.param_groups)  # one kernel already: not compiled
        if compile:
            getattr(loss, "in_keys", None)  # a loss sets its keys on first use: now, not as a recompile
        self.compiled = compile
        self.forward = torch.compile(loss, dynamic=False) if compile else loss
        self.optimizer_step = torch.compile(optim.step) if compile and not fused else optim.step
        self.warm_steps: collections.Counter = collections.Counter()  # batch layout -> its steps so far

    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        """One step on ``batch``; returns the loss module's outputs (their graph freed by the backward)."""
        out = self.loss_outputs(batch)
        value = out[self.terms[0]]
        for term in self.terms[1:]:
            value = value + out[term]
        self.optim.zero_grad(set_to_none=True)
        value.backward()
        if self.grad_clip is not None:
            clip_grad_norm(list(self.loss.parameters()), self.grad_clip)
        self.optimizer_step()  # its compiled frames recompile under the stance: every guard checked
        if self.target_updater is not None:
            self.target_updater.step()
        return out

    def loss_outputs(self, batch: TensorDictBase) -> TensorDictBase:
        """The loss module's outputs on ``batch``, compiled or eager. A trusted call that would recompile
        (something beyond the batch's layout changed; torch refuses to recompile under the stance) runs
        again with every guard checked, and every layout warms up anew."""
        trusted = self.trusts_cache(batch)
        try:
            with cache_lookup(trusted):
                return self.forward(batch)
        except RuntimeError as err:  # raised on entering the frame, before the graph ran
            if not trusted or "skip_guard_eval_unsafe" not in str(err):
                raise
            self.warm_steps.clear()
            return self.forward(batch)

    def trusts_cache(self, batch: TensorDictBase) -> bool:
        """Whether the compiled calls on ``batch`` may check only the guards that tell the compiled graphs
        apart: after :data:`WARM_STEPS` steps on batches of its layout (keys, shapes, dtypes, device) with
        every guard checked."""
        if not self.compiled:
            return False
        layout = (
            batch.device,
            tuple(batch.batch_size),
            tuple((key, value.shape, value.dtype) for key, value in batch.items(True, True)),
        )
        self.warm_steps[layout] += 1
        return _trust_warm_caches and self.warm_steps[layout] > WARM_STEPS


@torch.no_grad()
def clip_grad_norm(parameters: Sequence[torch.Tensor], max_norm: float) -> None:
    """``torch.nn.utils.clip_grad_norm_(parameters, max_norm)`` (the 2-norm), bit for bit, without its
    grouping of the tensors by device and dtype at every call when they are CPU tensors of one dtype: the
    same norms and products one tensor at a time, which is what torch's foreach kernels do on a CPU: 0.063
    vs 0.090 ms a step for a 256-256 MLP on one CPU thread, as fast as the private ``torch._foreach_norm``
    and ``torch._foreach_mul_`` calls it replaces (0.064 ms). Other devices (whose foreach kernels reduce
    otherwise), mixed dtypes or other tensors go to torch's function."""
    grads = [p.grad for p in parameters if p.grad is not None]
    if not grads:
        return
    first = grads[0]
    if first.device.type != "cpu" or any(
        type(g) is not torch.Tensor or g.device != first.device or g.dtype != first.dtype for g in grads
    ):
        torch.nn.utils.clip_grad_norm_(parameters, max_norm)
        return
    norms = torch.stack([torch.linalg.vector_norm(g, 2.0) for g in grads])
    scale = torch.clamp(max_norm / (torch.linalg.vector_norm(norms, 2.0) + 1e-6), max=1.0)
    for g in grads:
        g.mul_(scale)


def cache_lookup(trusted: bool) -> contextlib.AbstractContextManager:
    """Dynamo's stance for a call: only the differentiating guards when ``trusted``, else all of them."""
    if not trusted:
        return contextlib.nullcontext()
    return torch.compiler.set_stance("default", skip_guard_eval_unsafe=True)
