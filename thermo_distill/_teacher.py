"""The frozen teacher: no gradients, eval mode on every forward, ``torch.no_grad()``, an optional dtype of its own;
and what the wrapper's ``.to()``/``.cuda()``/``.half()`` do to it (timm ``DistillationTeacher``'s job)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor, nn

__all__ = ["FrozenTeacher"]


class FrozenTeacher:
    """Freezes ``module`` (``requires_grad_(False)``, eval mode) and casts it to ``dtype`` once (None: its own).

    It is run under ``torch.no_grad()`` (not ``inference_mode``, whose tensors the loss could not save for
    backward), in eval mode whatever the caller's ``train()`` did. Not an ``nn.Module``: the wrapper keeps the teacher
    out of its ``state_dict()`` and ``parameters()``.
    """

    def __init__(self, module: nn.Module, dtype: torch.dtype | None) -> None:
        if dtype is not None and not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
            raise ValueError(
                f"teacher_dtype must be a floating torch.dtype (e.g. torch.bfloat16) or None, got {dtype!r}"
            )
        self.module, self.dtype = module, dtype
        module.requires_grad_(False)
        module.eval()
        if dtype is not None:
            module.to(dtype)

    def input_dtype(self) -> torch.dtype | None:
        """The dtype the teacher's input is given in: ``dtype``, else that of its first floating parameter."""
        if self.dtype is not None:
            return self.dtype
        return next((p.dtype for p in self.module.parameters() if p.is_floating_point()), None)

    def run(self, x: Tensor) -> Any:
        """``module(x)`` in eval mode under ``torch.no_grad()``."""
        self.module.eval()
        with torch.no_grad():
            return self.module(x)

    def apply(self, fn: Callable) -> None:
        """What ``nn.Module._apply`` does to the wrapper (device moves, casts) done to the teacher; ``dtype``, when
        given, stays."""
        self.module._apply(fn)
        if self.dtype is not None:
            self.module.to(self.dtype)
