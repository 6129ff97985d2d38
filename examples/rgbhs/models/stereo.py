"""Stereo geometry: cost volumes, soft-argmin, and the disparity <-> depth conversions."""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor


def build_cost_volume(f_left: Tensor, f_right: Tensor, max_disp: int) -> Tensor:
    """L1 cost volume: ``cost[:, d, y, x] = mean_c |f_L[c, y, x] - f_R[c, y, x - d]|``, 0 where ``x - d < 0``.

    Args:
        f_left, f_right: (B, C, H, W) features of the left and right views.
        max_disp: number of disparities ``d = 0 .. max_disp - 1`` (in this map's pixels).

    Returns:
        (B, max_disp, H, W); a lower cost means a better match. When an input needs a gradient, backward
        recomputes one disparity plane at a time and keeps only the inputs (not one |difference| map per
        disparity): ``benchmarks/bench_cost_volume.py``.

    Example:
        >>> f = torch.randn(1, 4, 2, 8)
        >>> vol = build_cost_volume(f, torch.roll(f, -2, dims=-1), 4)  # right view shifted by 2 px
        >>> vol[0, :, :, 2:6].argmin(0).unique().tolist()
        [2]
    """
    if not isinstance(f_left, Tensor) or not isinstance(f_right, Tensor) or f_left.dim() != 4:
        raise ValueError("f_left and f_right must be (B, C, H, W) tensors")
    if f_left.shape != f_right.shape:
        raise ValueError(
            f"f_left and f_right must have the same shape, got {tuple(f_left.shape)} and {tuple(f_right.shape)}"
        )
    if int(max_disp) != max_disp or max_disp < 1:
        raise ValueError(f"max_disp must be a positive integer, got {max_disp}")
    if torch.is_grad_enabled() and (f_left.requires_grad or f_right.requires_grad):
        return _L1CostVolume.apply(f_left, f_right, int(max_disp))
    return _l1_cost_volume(f_left, f_right, int(max_disp))


class _L1CostVolume(torch.autograd.Function):
    """:func:`build_cost_volume` with a backward that recomputes one disparity plane at a time.

    Autograd through the plain loop keeps every plane's ``|difference|`` map, a (B, C, H, W) tensor per disparity
    (3.2 GiB for the stride-2 volume of a 256 x 640 stereo batch of 4, ``benchmarks/bench_cost_volume.py``); this
    keeps only the two inputs and holds one plane's difference at a time in backward.
    """

    @staticmethod
    def forward(ctx: Any, f_left: Tensor, f_right: Tensor, max_disp: int) -> Tensor:
        ctx.save_for_backward(f_left, f_right)
        ctx.max_disp = max_disp
        return _l1_cost_volume(f_left, f_right, max_disp)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor, Tensor, None]:
        f_left, f_right = ctx.saved_tensors
        width = f_left.shape[-1]
        grad = grad / f_left.shape[1]  # the mean over channels
        grad_left, grad_right = torch.zeros_like(f_left), torch.zeros_like(f_right)
        for d in range(min(ctx.max_disp, width)):
            # d |a - b| / da = sign(a - b) (0 at a = b, as torch's abs); planes with x - d < 0 are constant zeros.
            contribution = (f_left[..., d:] - f_right[..., : width - d]).sign_().mul_(grad[:, d : d + 1, :, d:])
            grad_left[..., d:] += contribution
            grad_right[..., : width - d] -= contribution
        return grad_left, grad_right, None


def _l1_cost_volume(f_left: Tensor, f_right: Tensor, max_disp: int) -> Tensor:
    """The straightforward L1 cost volume of :func:`build_cost_volume` (no checks, no recomputation)."""
    width = f_left.shape[-1]
    planes = [(f_left - f_right).abs().mean(dim=1)]
    for d in range(1, max_disp):
        if d >= width:
            planes.append(f_left.new_zeros(planes[0].shape))
            continue
        cost = (f_left[..., d:] - f_right[..., :-d]).abs().mean(dim=1)
        planes.append(F.pad(cost, (d, 0)))
    return torch.stack(planes, dim=1)


def soft_argmin(scores: Tensor, *, dim: int = 1, is_cost: bool = False) -> Tensor:
    """Expected bin index under a softmax: ``sum_d d * softmax(s)_d`` (``softmax(-s)`` when ``is_cost``).

    With ``is_cost=False`` the scores are logits (higher = more likely), which is how the MSCRF-style heads use
    it; ``is_cost=True`` reads a cost volume directly (lower cost = more likely). Computed in float32 or above.

    Args:
        scores: (..., D, ...) scores over D bins along ``dim``.

    Returns:
        the scores' shape with ``dim`` of size 1: sub-bin disparities in ``[0, D - 1]``.

    Example:
        >>> logits = torch.log(torch.tensor([0.0, 0.25, 0.75, 0.0]) + 1e-12).view(1, 4, 1, 1)
        >>> round(soft_argmin(logits).item(), 4)
        1.75
    """
    if not isinstance(scores, Tensor) or not scores.is_floating_point():
        raise ValueError(f"scores must be a floating-point tensor, got {getattr(scores, 'dtype', type(scores))}")
    x = scores.float() if scores.dtype in (torch.float16, torch.bfloat16) else scores
    prob = torch.softmax(-x if is_cost else x, dim=dim)
    shape = [1] * x.dim()
    shape[dim] = x.shape[dim]
    values = torch.arange(x.shape[dim], dtype=x.dtype, device=x.device).view(shape)
    return (prob * values).sum(dim=dim, keepdim=True)


def _per_sample(value: float | Tensor, like: Tensor, name: str) -> Tensor | float:
    if isinstance(value, Tensor):
        if value.dim() == 0:
            return value.to(like)
        if value.dim() != 1 or value.shape[0] != like.shape[0]:
            raise ValueError(f"{name} must be a float or a ({like.shape[0]},) tensor, got shape {tuple(value.shape)}")
        return value.to(like).view(-1, *([1] * (like.dim() - 1)))
    if isinstance(value, (int, float)):
        return float(value)
    raise TypeError(f"{name} must be a float or a tensor, got {type(value).__name__}")


def disparity_to_depth(
    disp: Tensor,
    baseline: float | Tensor,
    fx: float | Tensor,
    *,
    min_depth: float | None = 1e-3,
    max_depth: float | None = 80.0,
    eps: float = 1e-6,
) -> Tensor:
    """``depth = baseline * fx / disparity``, clamped to ``[min_depth, max_depth]`` (None: that side unclamped).

    Args:
        disp: (B, ...) disparity in pixels of the image ``fx`` belongs to (fx scaled with any resize).
        baseline: metres; a float or a (B,) tensor. fx: pixels; a float or a (B,) tensor. Both positive.
        eps: disparities below it count as ``eps`` (so 0 gives the far clamp, not inf).

    Example:
        >>> disparity_to_depth(torch.tensor([[10.0, 0.0]]), 0.3, 100.0).tolist()
        [[3.0, 80.0]]
    """
    depth = _per_sample(baseline, disp, "baseline") * _per_sample(fx, disp, "fx") / disp.clamp_min(eps)
    if min_depth is not None or max_depth is not None:
        depth = depth.clamp(min=min_depth, max=max_depth)
    return depth


def depth_to_disparity(depth: Tensor, baseline: float | Tensor, fx: float | Tensor) -> Tensor:
    """``disparity = baseline * fx / depth`` where the depth is valid (finite, > 0), else 0 (= no ground truth).

    Example:
        >>> depth_to_disparity(torch.tensor([[3.0, 0.0]]), 0.3, 100.0).tolist()
        [[10.0, 0.0]]
    """
    valid = torch.isfinite(depth) & (depth > 0)
    bf = _per_sample(baseline, depth, "baseline") * _per_sample(fx, depth, "fx")
    return torch.where(valid, bf / torch.where(valid, depth, torch.ones_like(depth)), torch.zeros_like(depth))
