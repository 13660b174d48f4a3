"""GradientStep: one gradient step of a TorchRL loss module, the same for every agent, eager or compiled.

A step is the loss (the sum of the loss module's outputs named by ``terms``), ``zero_grad``, ``backward``, an
optional clip of the gradients' norm, the optimizer's step and the target networks' update. With
``compile``, ``torch.compile`` compiles the loss module's forward (AOTAutograd compiles its backward with it)
and the optimizer's step (inductor fuses Adam's element-wise updates; a fused Adam is one kernel already);
the clip and the target update stay eager. Inductor keeps its compiled graphs on disk
(``TORCHINDUCTOR_CACHE_DIR``, default under the temp folder), so the compile, about a minute on one core, is
paid once per machine; a later run loads them in seconds. A compiled step equals the eager one to float
rounding, not bit for bit (``tests/test_fast_update.py`` states the tolerance); the eager step is what the
pinned runs pin.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase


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
        self.forward = torch.compile(loss, dynamic=False) if compile else loss
        self.optimizer_step = torch.compile(optim.step) if compile and not fused else optim.step

    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        """One step on ``batch``; returns the loss module's outputs (their graph freed by the backward)."""
        out = self.forward(batch)
        value = out[self.terms[0]]
        for term in self.terms[1:]:
            value = value + out[term]
        self.optim.zero_grad(set_to_none=True)
        value.backward()
        if self.grad_clip is not None:
            torch.nn.utils.clip_grad_norm_(self.loss.parameters(), self.grad_clip)
        self.optimizer_step()
        if self.target_updater is not None:
            self.target_updater.step()
        return out
