"""Guarded numerics of the losses: the compute dtype, autocast off, reductions, and norms and divisions that stay
finite (with finite gradients) for all-zero inputs and over the whole float range."""

from __future__ import annotations

from contextlib import contextmanager

import torch
from torch import Tensor

__all__ = ["compute_dtype", "full_precision", "reduce", "pow2_scale", "safe_norm", "safe_divide"]


def compute_dtype(*tensors: Tensor) -> torch.dtype:
    return torch.float64 if any(t.dtype == torch.float64 for t in tensors) else torch.float32


@contextmanager
def full_precision(x: Tensor):
    """Disable autocast for ``x``'s device so matmuls and reductions below really run in float32/64 (a device
    without autocast, e.g. ``meta`` for shape inference, has nothing to disable)."""
    available = getattr(torch.amp, "is_autocast_available", None)
    if available is not None and not available(x.device.type):
        yield
        return
    with torch.autocast(device_type=x.device.type, enabled=False):
        yield


def reduce(per_sample: Tensor, reduction: str, weight: Tensor | None) -> Tensor:
    if weight is not None:
        per_sample = per_sample * weight.to(per_sample.dtype)
    if reduction == "none":
        return per_sample
    if reduction == "sum":
        return per_sample.sum()
    return per_sample.mean()


def pow2_scale(x: Tensor, dims: tuple[int, ...]) -> Tensor:
    """The power of two ``2^-e`` (kept dims) that brings ``max|x|`` over ``dims`` into [0.5, 1); 1 for a zero or
    non-finite ``x`` (so NaN/Inf stay). Multiplying by it is exact, and after it squares can neither overflow nor
    underflow: the scale-invariant losses stay scale invariant over the whole float range."""
    x = x.detach()
    amax = torch.maximum(x.amax(dim=dims, keepdim=True), -x.amin(dim=dims, keepdim=True)).to(torch.float64)
    ok = (amax > 0) & torch.isfinite(amax)
    # subnormals go below the smallest normal exponent: clamp so that 2^-e itself is finite in x's dtype
    bound = 1000 if x.dtype == torch.float64 else 126
    exponent = (torch.floor(torch.log2(torch.where(ok, amax, 1.0))) + 1).clamp(-bound, bound)
    return torch.where(ok, torch.exp2(-exponent), 1.0).to(x.dtype)


def safe_norm(x: Tensor, dims: tuple[int, ...]) -> Tensor:
    """Euclidean norm over ``dims`` (kept), exactly 0 for a zero input and with a zero (not NaN) gradient there;
    NaN for a NaN input. Rescale ``x`` by :func:`pow2_scale` first where the squares could over/underflow."""
    squared = x.square().sum(dim=dims, keepdim=True)
    nonzero = squared != 0
    return torch.where(nonzero, torch.where(nonzero, squared, 1.0).sqrt(), 0.0)


def safe_divide(num: Tensor, den: Tensor) -> Tensor:
    """``num / den`` where ``den`` != 0, else 0 (the normalized version of a zero map is the zero map); a NaN
    ``den`` gives NaN."""
    nonzero = den != 0
    return torch.where(nonzero, num / torch.where(nonzero, den, 1.0), 0.0)
