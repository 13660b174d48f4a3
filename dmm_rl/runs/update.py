"""GradientStep: one gradient step of a TorchRL loss module, the same for every agent, eager or compiled.

A step is the loss (the sum of the loss module's outputs named by ``terms``), ``zero_grad``, ``backward``, an
optional clip of the gradients' norm (:func:`clip_grad_norm`), the optimizer's step and the target networks'
update. With ``compile``, ``torch.compile`` compiles the loss module's forward (AOTAutograd compiles its
backward with it) and the optimizer's step (inductor fuses Adam's element-wise updates; a fused Adam is one
kernel already, called directly by :class:`FusedAdamStep`, eager or compiled); the clip and the target update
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
import torch.optim.optimizer as optimizer_hooks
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


def make_adam(params, lr: float, fused: bool) -> torch.optim.Adam:
    """TorchRL's agents' Adam: torch's fused kernel when ``fused`` (faster, equal to float rounding)."""
    return torch.optim.Adam(params, lr=lr, fused=fused or None)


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
        fused = any(group.get("fused") for group in optim.param_groups)  # already one kernel: not compiled
        if compile:
            getattr(loss, "in_keys", None)  # a loss sets its keys on first use: now, not as a recompile
        self.compiled = compile
        self.forward = torch.compile(loss, dynamic=False) if compile else loss
        if fused:
            self.optimizer_step = FusedAdamStep(optim)
        else:
            self.optimizer_step = torch.compile(optim.step) if compile else optim.step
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
    """``torch.nn.utils.clip_grad_norm_(parameters, max_norm)`` (the 2-norm), by torch's own operations and
    so bit for bit, without its grouping of the tensors by device and dtype at every call when they share
    one (CPU or CUDA): 0.05 vs 0.15 ms a step on one CPU thread, a twentieth of a compiled update. Mixed
    devices or dtypes, or other tensors, go to torch's function."""
    grads = [p.grad for p in parameters if p.grad is not None]
    if not grads:
        return
    first = grads[0]
    if first.device.type not in ("cpu", "cuda") or any(
        type(g) is not torch.Tensor or g.device != first.device or g.dtype != first.dtype for g in grads
    ):
        torch.nn.utils.clip_grad_norm_(parameters, max_norm)
        return
    total = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads, 2.0)), 2.0)
    torch._foreach_mul_(grads, torch.clamp(max_norm / (total + 1e-6), max=1.0))


class FusedAdamStep:
    """``optim.step()`` of a fused ``torch.optim.Adam`` by the kernel calls torch's step makes
    (``torch._foreach_add_`` of the steps, then ``torch._fused_adam_``, per group, on the same lists in the
    same order), without the bookkeeping around them at every call (the hooks' and profiler's wrappers, the
    lists rebuilt by ``_init_group``, the tensors grouped by device and dtype): bit for bit torch's step,
    0.10 vs 0.16 ms for a 256-256 MLP on one CPU thread (``recipes/bench_overhead.py``), 3% of a compiled
    update. Anything else goes to ``optim.step()``: another optimizer, a first step (no state yet), hooks, a
    patched ``step``, ``amsgrad``, AdamW's decoupled decay, a tensor ``lr``, gradient scaling, mixed devices
    or dtypes."""

    def __init__(self, optim: torch.optim.Optimizer) -> None:
        self.optim = optim

    def __call__(self) -> None:
        calls = self._kernel_calls()
        if calls is None:
            self.optim.step()
            return
        with torch.no_grad():
            for tensors, group in calls:
                torch._foreach_add_(tensors[-1], 1)
                beta1, beta2 = group["betas"]
                torch._fused_adam_(
                    *tensors[:4],
                    [],
                    tensors[4],
                    amsgrad=False,
                    lr=group["lr"],
                    beta1=float(beta1),
                    beta2=float(beta2),
                    weight_decay=group["weight_decay"],
                    eps=group["eps"],
                    maximize=group.get("maximize", False),
                    grad_scale=None,
                    found_inf=None,
                )

    def _kernel_calls(self) -> list[tuple[tuple[list[torch.Tensor], ...], dict]] | None:
        """Per group with gradients: (params, grads, first moments, second moments, steps) and the group;
        None where torch's own step must run."""
        optim = self.optim
        if (
            type(optim) is not torch.optim.Adam
            or "step" in vars(optim)
            or optim._optimizer_step_pre_hooks
            or optim._optimizer_step_post_hooks
            or optimizer_hooks._global_optimizer_pre_hooks
            or optimizer_hooks._global_optimizer_post_hooks
            or getattr(optim, "grad_scale", None) is not None
            or getattr(optim, "found_inf", None) is not None
        ):
            return None
        calls = []
        for group in optim.param_groups:
            if (
                not group.get("fused")
                or group.get("amsgrad")
                or group.get("decoupled_weight_decay")  # older torch: no such setting
                or group.get("differentiable")
                or isinstance(group["lr"], torch.Tensor)
            ):
                return None
            params = [p for p in group["params"] if p.grad is not None]
            if not params:
                continue
            first = params[0]
            states = [optim.state.get(p) for p in params]
            if any(
                not state
                or type(p) not in (torch.Tensor, torch.nn.Parameter)
                or p.device != first.device
                or p.dtype != first.dtype
                for p, state in zip(params, states)
            ):
                return None
            tensors = (
                params,
                [p.grad for p in params],
                [state["exp_avg"] for state in states],
                [state["exp_avg_sq"] for state in states],
                [state["step"] for state in states],
            )
            calls.append((tensors, group))
        return calls


def cache_lookup(trusted: bool) -> contextlib.AbstractContextManager:
    """Dynamo's stance for a call: only the differentiating guards when ``trusted``, else all of them."""
    if not trusted:
        return contextlib.nullcontext()
    return torch.compiler.set_stance("default", skip_guard_eval_unsafe=True)
