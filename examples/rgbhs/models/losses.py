"""Depth and disparity losses of MSCRF: SILog (mono) and the multi-scale smooth-L1 stereo loss."""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor


def _zero_loss(pred: Tensor, what: str) -> Tensor:
    warnings.warn(f"{what}: no valid ground-truth pixel in the batch; the loss is 0 for this batch", stacklevel=3)
    return pred.sum() * 0.0  # keeps the graph (and DDP's gradient hooks) connected


def silog_loss(
    pred: Tensor,
    gt: Tensor,
    *,
    min_depth: float = 1e-3,
    max_depth: float | None = None,
    variance_focus: float = 0.85,
    eps: float = 1e-6,
) -> Tensor:
    """Scale-invariant log loss of NeWCRF/MSCRF: ``10 * sqrt(mean(d^2) - variance_focus * mean(d)^2)``.

    ``d = log(pred) - log(gt)`` over the batch's valid pixels (``gt > min_depth``, and ``gt < max_depth`` when
    given), in float32 (under autocast too); ``pred`` is floored at ``eps`` before the log, and the square root
    of a rounding-negative variance is taken as 0. A batch without a valid pixel gives a graph-connected 0 and a
    warning (under ``torch.compile``, where the loss is computed as masked sums so that the step stays one graph,
    the 0 without the warning).

    Shape:
        pred, gt: (B, 1, H, W) or (B, H, W), the same shape -> scalar.

    Example:
        >>> gt = torch.full((1, 1, 2, 2), 10.0)
        >>> round(silog_loss(gt * 2.0, gt).item(), 5)  # d = log 2 everywhere: 10 * sqrt(0.15) * log 2
        2.68455
    """
    if not isinstance(pred, Tensor) or not isinstance(gt, Tensor) or pred.shape != gt.shape:
        raise ValueError(
            f"pred and gt must be tensors of the same shape, got {getattr(pred, 'shape', type(pred))} "
            f"and {getattr(gt, 'shape', type(gt))}"
        )
    if not pred.is_floating_point() or not gt.is_floating_point():
        raise ValueError(f"pred and gt must be floating point, got {pred.dtype} and {gt.dtype}")
    pred32, gt32 = pred.float(), gt.float()
    valid = gt32 > min_depth
    if max_depth is not None:
        valid &= gt32 < max_depth
    if torch.compiler.is_compiling():
        # The same equation as masked sums: no host read and no data-dependent shape, so a compiled training step
        # stays one graph (eager keeps the indexed form below, whose rounding the printed results were made with).
        d = torch.where(valid, torch.log(pred32.clamp_min(eps)) - torch.log(torch.where(valid, gt32, 1.0)), 0.0)
        count = valid.sum().clamp_min(1)
        mean, mean_square = d.sum() / count, d.square().sum() / count
    else:
        if not bool(valid.any()):
            return _zero_loss(pred32, "silog_loss")
        d = torch.log(pred32[valid].clamp_min(eps)) - torch.log(gt32[valid])
        mean, mean_square = d.mean(), d.square().mean()
    variance = (mean_square - variance_focus * mean.square()).clamp_min(0.0)
    # sqrt'(0) is infinite: where the variance is exactly 0 the prediction is optimal, so give no gradient.
    return 10.0 * torch.sqrt(torch.where(variance > 0, variance, torch.ones_like(variance))) * (variance > 0)


def stereo_loss(
    disp_preds: Sequence[Tensor],
    gt_disp: Tensor,
    *,
    weights: Sequence[float] = (0.5, 0.5, 0.7, 1.0),
    max_disp: float = 192.0,
) -> Tensor:
    """MSCRF multi-scale disparity loss ``sum_i w_i * smooth_l1(pred_i[valid], gt[valid])``, ``0 < gt < max_disp``.

    Each prediction of another size is resized bilinearly to the ground truth and multiplied by the width ratio.
    The smooth-L1 (beta 1) is averaged over all valid pixels of the batch, in float32. A batch without a valid
    pixel gives a graph-connected 0 and a warning (under ``torch.compile``, masked sums: one graph, no warning).

    Args:
        disp_preds: one disparity per weight, coarse to fine (``out["disparities"]``), (B, 1, h, w) or (B, h, w).
        gt_disp: (B, 1, H, W) or (B, H, W) ground-truth disparity, 0 where unknown (:func:`depth_to_disparity`).

    Example:
        >>> gt = torch.full((1, 1, 4, 4), 10.0)
        >>> round(stereo_loss([gt + 2.0] * 4, gt).item(), 4)  # (2 - 0.5) * (0.5 + 0.5 + 0.7 + 1.0)
        4.05
    """
    if len(disp_preds) != len(weights):
        raise ValueError(f"expected {len(weights)} disparity maps (one per weight), got {len(disp_preds)}")
    if not isinstance(gt_disp, Tensor) or gt_disp.dim() not in (3, 4):
        raise ValueError(f"gt_disp must be (B, 1, H, W) or (B, H, W), got {getattr(gt_disp, 'shape', gt_disp)}")
    gt = (gt_disp if gt_disp.dim() == 4 else gt_disp.unsqueeze(1)).float()
    valid = (gt > 0) & (gt < max_disp)
    compiling = torch.compiler.is_compiling()  # masked sums instead of indexing, as in silog_loss
    if not compiling and not bool(valid.any()):
        return _zero_loss(torch.stack([p.float().sum() for p in disp_preds]), "stereo_loss")
    count = valid.sum().clamp_min(1) if compiling else None
    total = gt.new_zeros(())
    for pred, weight in zip(disp_preds, weights, strict=True):
        pred = (pred if pred.dim() == 4 else pred.unsqueeze(1)).float()
        if pred.shape[0] != gt.shape[0] or pred.shape[1] != 1:
            raise ValueError(f"each disparity must be (B, 1, h, w) with B={gt.shape[0]}, got {tuple(pred.shape)}")
        if pred.shape[-2:] != gt.shape[-2:]:
            factor = gt.shape[-1] / pred.shape[-1]
            pred = F.interpolate(pred, size=gt.shape[-2:], mode="bilinear", align_corners=False) * factor
        if compiling:
            per_pixel = F.smooth_l1_loss(pred, gt, reduction="none", beta=1.0)
            total = total + weight * torch.where(valid, per_pixel, 0.0).sum() / count
        else:
            total = total + weight * F.smooth_l1_loss(pred[valid], gt[valid], beta=1.0)
    return total


def mono_stereo_loss(
    outputs: Mapping[str, Any],
    gt_disp: Tensor,
    *,
    mono_weight: float = 0.5,
    stereo_weight: float = 1.0,
    weights: Sequence[float] = (0.5, 0.5, 0.7, 1.0),
    max_disp: float = 192.0,
) -> dict[str, Tensor]:
    """MSCRF's stereo training loss ``mono_weight * mono + stereo_weight * stereo`` (0.5 and 1.0).

    Both terms are :func:`stereo_loss` on disparity: ``outputs["disparities"]`` (stereo path) and
    ``outputs["mono_disparities"]`` (left-left path, so the forward needs ``with_mono=True``).

    Returns:
        ``{"loss": total, "stereo": stereo term, "mono": mono term}`` (tensors; ``loss`` is differentiable).

    Example:
        >>> gt = torch.full((1, 1, 4, 4), 10.0)
        >>> out = {"disparities": [gt] * 4, "mono_disparities": [gt + 2.0] * 4}
        >>> round(mono_stereo_loss(out, gt)["loss"].item(), 4)  # 0.5 * 4.05 + 0
        2.025
    """
    if "disparities" not in outputs:
        raise ValueError(f"outputs must hold 'disparities' (an MSCRFStereo forward), got keys {sorted(outputs)}")
    stereo = stereo_loss(outputs["disparities"], gt_disp, weights=weights, max_disp=max_disp)
    if mono_weight == 0:
        mono = stereo.new_zeros(())
    elif "mono_disparities" not in outputs:
        raise ValueError(
            "outputs lack 'mono_disparities': run the stereo forward with with_mono=True, or mono_weight=0"
        )
    else:
        mono = stereo_loss(outputs["mono_disparities"], gt_disp, weights=weights, max_disp=max_disp)
    return {"loss": mono_weight * mono + stereo_weight * stereo, "stereo": stereo, "mono": mono}
