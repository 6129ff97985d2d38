"""Depth and stereo-disparity metrics under the MS^2 evaluation protocol.

Depth (``depth_metrics``), per image, then averaged over the images:

- valid pixels: ``min_depth < gt < max_depth`` (and ``gt`` finite); no crop;
- the prediction is resized bilinearly (``align_corners=False``) to the ground-truth size if they differ;
- optional per-image median scaling ``p *= median(gt_valid) / median(p_valid)``, applied **before** the clamp,
  in the order of the MSCRF / Monodepth test code (mask, scale, clamp);
- the prediction is clamped to ``[min_depth, max_depth]``;
- ``abs_rel = mean(|g - p| / g)``, ``sq_rel = mean((g - p)^2 / g)``, ``rmse = sqrt(mean((g - p)^2))``,
  ``rmse_log = sqrt(mean((log g - log p)^2))``, ``delta_k = mean(max(g / p, p / g) < 1.25^k)``.

Disparity (``disparity_metrics``), per image over ``0 < gt < max_disp``, then averaged over the images, as the
MSCRF stereo test: ``epe = mean|p - g|``, ``d1 = mean(|p - g| > 3 and |p - g| > 0.05 |g|)``,
``bad{1,2,3} = mean(|p - g| > {1,2,3})``. The rates are fractions in [0, 1], not percentages. A prediction
of a different size is resized bilinearly and its values multiplied by ``W_gt / W_pred`` (disparity is in
pixels).

Everything is computed in float64. The functional forms return plain Python floats. An image without a
single valid pixel is skipped (it counts neither in the sums nor in the number of images); a batch in which
no image has a valid pixel raises ``ValueError`` in the functional form, while the accumulators skip it and
count it in ``num_skipped`` (``compute()`` raises if no image at all was counted). NaN predictions propagate
to NaN metrics.

Median: the exact median (the mean of the two middle values for an even count, as ``numpy.median``). The
MSCRF code uses ``torch.median``, the lower of the two; they differ by at most the gap between two
neighbouring values.

Example:
    >>> import torch
    >>> from thermo_distill.metrics import DepthMetricAccumulator, depth_metrics
    >>> gt = torch.full((2, 1, 4, 4), 10.0)
    >>> m = depth_metrics(gt * 1.1, gt)
    >>> round(m["abs_rel"], 6), m["delta1"]
    (0.1, 1.0)
    >>> acc = DepthMetricAccumulator()
    >>> acc.update(gt * 1.1, gt)
    >>> acc.sync().compute()["abs_rel"] == m["abs_rel"]
    True
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import torch
import torch.nn.functional as F

__all__ = [
    "DEPTH_METRIC_KEYS",
    "DISPARITY_METRIC_KEYS",
    "DepthMetricAccumulator",
    "DisparityMetricAccumulator",
    "MetricAccumulator",
    "depth_metrics",
    "disparity_metrics",
]

DEPTH_METRIC_KEYS: tuple[str, ...] = ("abs_rel", "sq_rel", "rmse", "rmse_log", "delta1", "delta2", "delta3")
DISPARITY_METRIC_KEYS: tuple[str, ...] = ("epe", "d1", "bad1", "bad2", "bad3")


# ------------------------------------------------------------------------------------------------
# input handling
# ------------------------------------------------------------------------------------------------
def _as_b1hw(x: Any, name: str) -> torch.Tensor:
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor of shape (B, 1, H, W) or (B, H, W), got {type(x).__name__}")
    if not x.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got dtype {x.dtype}")
    if x.dim() == 3:
        x = x.unsqueeze(1)
    elif x.dim() != 4 or x.shape[1] != 1:
        raise ValueError(f"{name} must have shape (B, 1, H, W) or (B, H, W), got {tuple(x.shape)}")
    if x.shape[0] == 0 or x.shape[-1] == 0 or x.shape[-2] == 0:
        raise ValueError(f"{name} must be non-empty, got shape {tuple(x.shape)}")
    return x


def _prepare(pred: Any, gt: Any, *, scale_values: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """Both as float64 (B, H, W) on gt's device; pred resized to gt's size (values scaled for disparity)."""
    pred = _as_b1hw(pred, "pred")
    gt = _as_b1hw(gt, "gt")
    if pred.shape[0] != gt.shape[0]:
        raise ValueError(
            f"pred and gt must have the same batch size, got pred {tuple(pred.shape)} and gt {tuple(gt.shape)}"
        )
    pred = pred.detach().to(device=gt.device, dtype=torch.float64)
    gt = gt.detach().to(torch.float64)
    if pred.shape[-2:] != gt.shape[-2:]:
        width_ratio = gt.shape[-1] / pred.shape[-1]
        pred = F.interpolate(pred, size=gt.shape[-2:], mode="bilinear", align_corners=False)
        if scale_values:
            pred = pred * width_ratio
    return pred[:, 0], gt[:, 0]


def _median(x: torch.Tensor) -> torch.Tensor:
    n = x.numel()
    low = torch.kthvalue(x, (n + 1) // 2).values
    if n % 2 == 1:
        return low
    return 0.5 * (low + torch.kthvalue(x, n // 2 + 1).values)


# ------------------------------------------------------------------------------------------------
# per-image metric rows: (N_valid_images, K) float64, one row per image that has at least one valid pixel
# ------------------------------------------------------------------------------------------------
def _rate(hit: torch.Tensor, err: torch.Tensor) -> torch.Tensor:
    """The fraction of pixels where ``hit``; NaN if any ``err`` is NaN (a comparison with NaN is False, so a NaN
    prediction would otherwise count as correct for "> N px" and as wrong for delta, silently)."""
    return torch.where(err.isnan().any(), torch.nan, hit.double().mean())


def _check_range(low: float, high: float, low_name: str, high_name: str) -> None:
    if not (0.0 <= low < high):
        raise ValueError(f"expected 0 <= {low_name} < {high_name}, got {low_name}={low}, {high_name}={high}")


def _depth_rows(
    pred: torch.Tensor,
    gt: torch.Tensor,
    *,
    min_depth: float = 1e-3,
    max_depth: float = 80.0,
    median_scaling: bool = False,
) -> torch.Tensor:
    _check_range(min_depth, max_depth, "min_depth", "max_depth")
    if min_depth <= 0.0:
        raise ValueError(f"min_depth must be > 0 (the prediction is clamped to it before a log), got {min_depth}")
    pred, gt = _prepare(pred, gt, scale_values=False)
    valid = (gt > min_depth) & (gt < max_depth) & torch.isfinite(gt)
    rows = []
    for i in range(gt.shape[0]):
        g = gt[i][valid[i]]
        if g.numel() == 0:
            continue  # skipped: documented, counted by the accumulators
        p = pred[i][valid[i]]
        if median_scaling:
            median_pred = _median(p)
            if not bool(median_pred > 0):
                raise ValueError(
                    f"median scaling needs a positive median prediction over the valid pixels, got "
                    f"{float(median_pred)} for image {i} of the batch"
                )
            p = p * (_median(g) / median_pred)
        p = p.clamp(min_depth, max_depth)
        diff = g - p
        ratio = torch.maximum(g / p, p / g)
        rows.append(
            torch.stack(
                [
                    (diff.abs() / g).mean(),
                    (diff.square() / g).mean(),
                    diff.square().mean().sqrt(),
                    (g.log() - p.log()).square().mean().sqrt(),
                    _rate(ratio < 1.25, ratio),
                    _rate(ratio < 1.25**2, ratio),
                    _rate(ratio < 1.25**3, ratio),
                ]
            )
        )
    if not rows:
        return gt.new_zeros((0, len(DEPTH_METRIC_KEYS)))
    return torch.stack(rows)


def _disparity_rows(pred: torch.Tensor, gt: torch.Tensor, *, max_disp: float = 192.0) -> torch.Tensor:
    if not max_disp > 0:
        raise ValueError(f"max_disp must be > 0, got {max_disp}")
    pred, gt = _prepare(pred, gt, scale_values=True)
    valid = (gt > 0) & (gt < max_disp) & torch.isfinite(gt)
    rows = []
    for i in range(gt.shape[0]):
        g = gt[i][valid[i]]
        if g.numel() == 0:
            continue
        err = (pred[i][valid[i]] - g).abs()
        rows.append(
            torch.stack(
                [
                    err.mean(),
                    _rate((err > 3.0) & (err > 0.05 * g.abs()), err),
                    _rate(err > 1.0, err),
                    _rate(err > 2.0, err),
                    _rate(err > 3.0, err),
                ]
            )
        )
    if not rows:
        return gt.new_zeros((0, len(DISPARITY_METRIC_KEYS)))
    return torch.stack(rows)


def _average(rows: torch.Tensor, keys: Sequence[str], what: str) -> dict[str, float]:
    if rows.shape[0] == 0:
        raise ValueError(f"no image in the batch has a valid ground-truth pixel ({what})")
    mean = rows.mean(0).tolist()
    return dict(zip(keys, mean, strict=True))


# ------------------------------------------------------------------------------------------------
# functional API
# ------------------------------------------------------------------------------------------------
def depth_metrics(
    pred: torch.Tensor,
    gt: torch.Tensor,
    *,
    min_depth: float = 1e-3,
    max_depth: float = 80.0,
    median_scaling: bool = False,
) -> dict[str, float]:
    """Depth metrics of the MS^2 protocol, per image and averaged over the batch's images.

    Args:
        pred: predicted depth in metres, (B, 1, h, w) or (B, h, w), floating point; resized bilinearly to the
            ground truth's size when it differs.
        gt: ground-truth depth in metres, (B, 1, H, W) or (B, H, W), floating point; pixels outside
            ``(min_depth, max_depth)`` (0 = no measurement) are ignored.
        min_depth, max_depth: the valid range of ``gt`` and the clamp range of ``pred``.
        median_scaling: multiply each image's valid prediction by ``median(gt) / median(pred)`` before the
            clamp.

    Returns:
        ``{"abs_rel", "sq_rel", "rmse", "rmse_log", "delta1", "delta2", "delta3"}`` -> Python float, the mean
        over the images that have at least one valid pixel (the others are skipped).

    Raises:
        ValueError: bad shapes or dtypes, a bad range, no valid pixel in any image, or a non-positive median
            prediction under median scaling.

    Example:
        >>> gt = torch.tensor([[[[2.0, 4.0], [0.0, 8.0]]]])  # the 0 is "no measurement"
        >>> round(depth_metrics(gt / 2, gt)["abs_rel"], 6)
        0.5
    """
    rows = _depth_rows(pred, gt, min_depth=min_depth, max_depth=max_depth, median_scaling=median_scaling)
    return _average(rows, DEPTH_METRIC_KEYS, f"{min_depth} < gt < {max_depth}")


def disparity_metrics(pred_disp: torch.Tensor, gt_disp: torch.Tensor, *, max_disp: float = 192.0) -> dict[str, float]:
    """Stereo disparity metrics (MSCRF stereo test), per image and averaged over the batch's images.

    Args:
        pred_disp: predicted disparity in pixels, (B, 1, h, w) or (B, h, w), floating point. A different size
            is resized bilinearly and multiplied by ``W / w``.
        gt_disp: ground-truth disparity in pixels, (B, 1, H, W) or (B, H, W); valid where
            ``0 < gt < max_disp``.
        max_disp: upper bound of the valid ground truth.

    Returns:
        ``{"epe", "d1", "bad1", "bad2", "bad3"}`` -> Python float: end-point error in pixels, and the
        fractions of valid pixels with error > 3 px and > 5 % of the ground truth (D1), > 1, > 2 and > 3 px.

    Example:
        >>> gt = torch.full((1, 1, 2, 2), 50.0)
        >>> disparity_metrics(gt + 2.0, gt)["epe"], disparity_metrics(gt + 2.0, gt)["bad1"]
        (2.0, 1.0)
    """
    rows = _disparity_rows(pred_disp, gt_disp, max_disp=max_disp)
    return _average(rows, DISPARITY_METRIC_KEYS, f"0 < gt < {max_disp}")


# ------------------------------------------------------------------------------------------------
# accumulators
# ------------------------------------------------------------------------------------------------
_KINDS: dict[str, tuple[Callable[..., torch.Tensor], tuple[str, ...]]] = {
    "depth": (_depth_rows, DEPTH_METRIC_KEYS),
    "disparity": (_disparity_rows, DISPARITY_METRIC_KEYS),
}


class MetricAccumulator:
    """Accumulates per-image metrics over many batches (and DDP ranks); ``compute()`` averages over images.

    One mechanism for both kinds: ``kind="depth"`` uses the rules of :func:`depth_metrics` (options
    ``min_depth``, ``max_depth``, ``median_scaling``), ``kind="disparity"`` those of :func:`disparity_metrics`
    (option ``max_disp``). State: the float64 sum of each metric over the counted images, the number of
    counted images, and ``num_skipped`` (images without a valid pixel), all on the CPU.

    ``sync()`` all-reduces (sum) that state over the default process group when ``torch.distributed`` is
    initialized, and is a no-op otherwise. It is idempotent: the local state is kept, the reduced state is
    used by ``compute()`` until the next ``update()`` or ``reset()``. Every rank must call it (a collective).

    Example:
        >>> acc = MetricAccumulator("disparity", max_disp=192.0)
        >>> gt = torch.full((3, 1, 2, 2), 10.0)
        >>> acc.update(gt + 1.0, gt)
        >>> acc.num_images, acc.compute()["epe"]
        (3, 1.0)
    """

    def __init__(self, kind: str = "depth", **options: Any) -> None:
        if kind not in _KINDS:
            raise ValueError(f"kind must be one of {sorted(_KINDS)}, got {kind!r}")
        self.kind = kind
        self._rows_fn, self.keys = _KINDS[kind]
        allowed = {"depth": {"min_depth", "max_depth", "median_scaling"}, "disparity": {"max_disp"}}[kind]
        unknown = set(options) - allowed
        if unknown:
            raise ValueError(
                f"unknown option(s) {sorted(unknown)} for kind={kind!r}; expected a subset of {sorted(allowed)}"
            )
        self.options = dict(options)
        self._check_options()
        self.reset()

    def _check_options(self) -> None:
        """Fail at construction on options that every ``update()`` would refuse (e.g. ``min_depth=-1``)."""
        o = self.options
        if self.kind == "depth":
            low, high = o.get("min_depth", 1e-3), o.get("max_depth", 80.0)
            for name, value in (("min_depth", low), ("max_depth", high)):
                if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                    raise ValueError(f"{name} must be a finite number, got {value!r}")
            _check_range(low, high, "min_depth", "max_depth")
            if low <= 0.0:
                raise ValueError(f"min_depth must be > 0 (the prediction is clamped to it before a log), got {low}")
            if not isinstance(o.get("median_scaling", False), bool):
                raise ValueError(f"median_scaling must be True or False, got {o['median_scaling']!r}")
        else:
            value = o.get("max_disp", 192.0)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (0 < value < math.inf):
                raise ValueError(f"max_disp must be a positive finite number, got {value!r}")

    def reset(self) -> None:
        """Forget everything accumulated (locally and from the last ``sync()``)."""
        self._sums = torch.zeros(len(self.keys), dtype=torch.float64)
        self._count = 0
        self._skipped = 0
        self._synced: tuple[torch.Tensor, int, int] | None = None

    def update(self, pred: torch.Tensor, gt: torch.Tensor) -> None:
        """Add a batch (``pred``, ``gt`` as in the functional form); images with no valid pixel are skipped."""
        rows = self._rows_fn(pred, gt, **self.options).cpu()
        self._sums += rows.sum(0)
        self._count += rows.shape[0]
        self._skipped += pred.shape[0] - rows.shape[0]
        self._synced = None

    @property
    def num_images(self) -> int:
        """Images counted so far (after ``sync()``: over all ranks)."""
        return self._state()[1]

    @property
    def num_skipped(self) -> int:
        """Images skipped because they had no valid ground-truth pixel (after ``sync()``: over all ranks)."""
        return self._state()[2]

    def _state(self) -> tuple[torch.Tensor, int, int]:
        return self._synced if self._synced is not None else (self._sums, self._count, self._skipped)

    def sync(self) -> MetricAccumulator:
        """Sum the state over all DDP ranks (a collective; no-op without a process group). Returns self."""
        import torch.distributed as dist

        if not (dist.is_available() and dist.is_initialized()):
            return self
        device = torch.device("cpu")
        if dist.get_backend() == "nccl":
            device = torch.device("cuda", torch.cuda.current_device())
        packed = torch.cat(
            [self._sums, torch.tensor([float(self._count), float(self._skipped)], dtype=torch.float64)]
        ).to(device)
        dist.all_reduce(packed, op=dist.ReduceOp.SUM)
        packed = packed.cpu()
        k = len(self.keys)
        self._synced = (packed[:k].clone(), int(round(packed[k].item())), int(round(packed[k + 1].item())))
        return self

    def compute(self) -> dict[str, float]:
        """Mean of each metric over the counted images, as Python floats.

        Raises:
            RuntimeError: no image has been counted (nothing updated, or every image lacked valid pixels).
        """
        sums, count, skipped = self._state()
        if count == 0:
            raise RuntimeError(
                f"no image with a valid ground-truth pixel has been accumulated ({skipped} skipped); "
                "call update() first"
            )
        return dict(zip(self.keys, (sums / count).tolist(), strict=True))


class DepthMetricAccumulator(MetricAccumulator):
    """``MetricAccumulator("depth", ...)``: options ``min_depth=1e-3, max_depth=80.0, median_scaling=False``.

    Example:
        >>> acc = DepthMetricAccumulator(median_scaling=True)
        >>> gt = torch.full((1, 1, 2, 2), 5.0)
        >>> acc.update(gt * 3.0, gt)
        >>> acc.compute()["abs_rel"]
        0.0
    """

    def __init__(self, *, min_depth: float = 1e-3, max_depth: float = 80.0, median_scaling: bool = False) -> None:
        super().__init__("depth", min_depth=min_depth, max_depth=max_depth, median_scaling=median_scaling)


class DisparityMetricAccumulator(MetricAccumulator):
    """``MetricAccumulator("disparity", max_disp=...)``.

    Example:
        >>> acc = DisparityMetricAccumulator()
        >>> gt = torch.full((1, 1, 2, 2), 20.0)
        >>> acc.update(gt + 4.0, gt)
        >>> acc.compute()["d1"]
        1.0
    """

    def __init__(self, *, max_disp: float = 192.0) -> None:
        super().__init__("disparity", max_disp=max_disp)
