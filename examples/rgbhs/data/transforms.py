"""The MS^2 preprocessing as functions: resizes, the MSCRF thermal normalization (percentile clip and min-max),
the ImageNet RGB normalization, the augmentation's thermal adjustment, and their batched device versions."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from thermo_distill import IMAGENET_MEAN, IMAGENET_STD
from thermo_distill.functional import luminance_confidence

THERMAL_MAX = 2**14  # the sensor's counts are treated as 14-bit


THERMAL_MEAN, THERMAL_STD = 0.45, 0.225  # MSCRF normalization of the [0, 1] thermal image


# IMAGENET_MEAN / IMAGENET_STD (imported from thermo_distill): what the DINOv3 teacher was trained with


_LUMA = (0.2126, 0.7152, 0.0722)  # Eq. 8's weights of R, G, B


LUMA_OF_NORMALIZED = tuple(w * s for w, s in zip(_LUMA, IMAGENET_STD, strict=True))


LUMA_OF_MEAN = sum(w * m for w, m in zip(_LUMA, IMAGENET_MEAN, strict=True))


def check_size(size: Sequence[int], name: str = "size") -> tuple[int, int]:
    if len(size) != 2 or not all(isinstance(s, (int, np.integer)) and s > 0 for s in size):
        raise ValueError(f"{name} must be two positive ints (H, W), got {size!r}")
    return int(size[0]), int(size[1])


def resize_bilinear(image: Tensor, size: Sequence[int], *, antialias: bool = False) -> Tensor:
    """Bilinear resize of ``(C, H, W)`` with pixel-centre alignment (``align_corners=False``, as cv2.INTER_LINEAR).

    Returns the input unchanged when it already has ``size``.
    """
    size = check_size(size)
    if tuple(image.shape[-2:]) == size:
        return image
    return F.interpolate(image[None], size=size, mode="bilinear", align_corners=False, antialias=antialias)[0]


def resize_nearest(image: Tensor, size: Sequence[int]) -> Tensor:
    """Nearest-neighbour resize of ``(C, H, W)`` with pixel-centre alignment (values are only ever copied).

    Output pixel ``i`` takes input pixel ``floor((i + 0.5) * in / out)`` (``mode="nearest-exact"``).
    """
    size = check_size(size)
    if tuple(image.shape[-2:]) == size:
        return image
    return F.interpolate(image[None], size=size, mode="nearest-exact")[0]


def adjust_thermal(raw: Tensor, brightness: float, contrast: float, *, max_value: float = THERMAL_MAX) -> Tensor:
    """Photometric augmentation on raw thermal counts: ``clip((x - mean) * contrast + mean + brightness)``.

    The contrast is taken about the image mean so the counts stay in the sensor's range; the result is clipped to
    ``[0, max_value]``. Note that the percentile min-max of ``normalize_thermal`` undoes any positive affine change
    of the counts (apart from the clip), as it does in MSCRF.

    Shape:
        raw: ``(C, H, W)`` float counts; output the same.
    """
    mean = raw.mean(dim=(-2, -1), keepdim=True)
    return ((raw - mean) * contrast + mean + brightness).clamp(0.0, max_value)


def normalize_thermal(raw: Tensor, *, max_value: float = THERMAL_MAX) -> Tensor:
    """MSCRF normalization of one (already resized) raw thermal image, repeated to 3 channels.

    ``x / max_value`` -> clip to the image's own 1st and 99th percentile (linear interpolation, as numpy) ->
    min-max to [0, 1] -> ``(x - 0.45) / 0.225``. A flat image (1st == 99th percentile) maps to 0 before the mean/std
    step instead of dividing by zero.

    Shape:
        raw: ``(1, H, W)`` or ``(H, W)`` float counts; output ``(3, H, W)`` float32.

    Example:
        >>> out = normalize_thermal(torch.linspace(3000, 6000, 200).reshape(1, 10, 20))
        >>> out.shape, round(out.min().item(), 4), round(out.max().item(), 4)
        (torch.Size([3, 10, 20]), -2.0, 2.4444)
    """
    if raw.ndim == 2:
        raw = raw[None]
    if raw.ndim != 3 or raw.shape[0] != 1:
        raise ValueError(f"raw thermal must have shape (1, H, W) or (H, W), got {tuple(raw.shape)}")
    x = raw.to(torch.float64) / max_value
    low, high = torch.quantile(x.reshape(-1), torch.tensor([0.01, 0.99], dtype=torch.float64))
    x = x.clamp(low, high)
    low, high = x.min(), x.max()
    x = (x - low) / (high - low) if high > low else torch.zeros_like(x)
    return ((x - THERMAL_MEAN) / THERMAL_STD).to(torch.float32).expand(3, -1, -1).contiguous()


def normalize_rgb(rgb: Tensor) -> Tensor:
    """``(3, H, W)`` RGB in [0, 255] -> ``/ 255`` -> ImageNet mean/std, float32 (the DINOv3 teacher's input)."""
    mean = torch.tensor(IMAGENET_MEAN, dtype=torch.float64).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=torch.float64).view(3, 1, 1)
    return ((rgb.to(torch.float64) / 255.0 - mean) / std).to(torch.float32)


def normalize_thermal_batch(raw: Tensor) -> Tensor:
    """``normalize_thermal`` of a batch, on any device: ``(B, 1, H, W)`` float counts -> ``(B, 3, H, W)`` float32.

    Each image is clipped to its own 1st and 99th percentile (linear interpolation, as numpy), min-maxed to [0, 1]
    and mean/std normalized (the division by ``2**14`` is left out: the min-max undoes it). A flat image maps to 0
    before the mean/std step. The 3 channels are a stride-0 view of one.

    Example:
        >>> raw = torch.linspace(3000, 6000, 200).reshape(1, 1, 10, 20)
        >>> torch.allclose(normalize_thermal_batch(raw)[0], normalize_thermal(raw[0]), atol=1e-5)
        True
    """
    if raw.ndim != 4 or raw.shape[1] != 1 or not raw.is_floating_point():
        raise ValueError(
            f"raw thermal must be a float tensor of shape (B, 1, H, W), got {raw.dtype} {tuple(raw.shape)}"
        )
    x = raw.float()
    flat = x.flatten(1)
    n = flat.shape[1]
    ordered = flat.sort(dim=1).values
    bounds = []
    for q in (0.01, 0.99):  # numpy's "linear" method: the value at the fractional position q * (n - 1)
        position = q * (n - 1)
        below = int(position)
        above = min(below + 1, n - 1)
        a, b = ordered[:, below], ordered[:, above]
        bounds.append(a + (b - a) * (position - below))
    low, high = (bound.view(-1, 1, 1, 1) for bound in bounds)
    span = high - low
    scale = torch.where(span > 0, 1.0 / (THERMAL_STD * torch.where(span > 0, span, 1.0)), 0.0)
    out = (torch.minimum(torch.maximum(x, low), high) - low) * scale - THERMAL_MEAN / THERMAL_STD
    return out.expand(-1, 3, -1, -1)


def preprocess_batch(batch: Mapping[str, Any]) -> dict[str, Any]:
    """Finish a batch of ``MS2Dataset(..., preprocess="device")`` on its device: the same keys and values as the
    worker-side preprocessing (``preprocess="worker"``).

    Thermal ``(B, 1, H, W)`` float counts -> ``normalize_thermal_batch``; RGB ``(B, 3, H, W)`` uint8 -> ImageNet
    mean/std float32, and ``confidence`` (``confidence_right``) = ``luminance_confidence`` of the uint8 image. Other
    keys are passed through. Call it after moving the batch to the device (the uint8 images are 4x smaller to move).

    Example:
        >>> batch = {"thermal": torch.rand(2, 1, 8, 12) * 1000, "rgb": torch.zeros(2, 3, 8, 12, dtype=torch.uint8)}
        >>> out = preprocess_batch(batch)
        >>> out["thermal"].shape, out["rgb"].dtype, out["confidence"].tolist()
        (torch.Size([2, 3, 8, 12]), torch.float32, [0.0, 0.0])
    """
    out = dict(batch)
    for key in ("thermal", "thermal_right"):
        if key not in batch:
            continue
        raw = batch[key]
        if raw.ndim != 4 or raw.shape[1] != 1 or not raw.is_floating_point():
            raise ValueError(
                f"preprocess_batch: {key} must be float (B, 1, H, W) counts (a preprocess='device' batch), "
                f"got {raw.dtype} {tuple(raw.shape)}"
            )
        out[key] = normalize_thermal_batch(raw)
    for key in ("rgb", "rgb_right"):
        if key not in batch:
            continue
        image = batch[key]
        if image.dtype != torch.uint8 or image.ndim != 4 or image.shape[1] != 3:
            raise ValueError(
                f"preprocess_batch: {key} must be uint8 (B, 3, H, W) (a preprocess='device' batch), "
                f"got {image.dtype} {tuple(image.shape)}"
            )
        out["confidence" + key.removeprefix("rgb")] = luminance_confidence(image, max_value=255.0)
        mean = torch.tensor(IMAGENET_MEAN, device=image.device).view(1, 3, 1, 1)
        std = torch.tensor(IMAGENET_STD, device=image.device).view(1, 3, 1, 1)
        out[key] = (image.float() / 255.0 - mean) / std
    return out


class Draw(NamedTuple):
    """One item's augmentation: every image is resized to ``grid`` and cropped at ``(top, left)`` to ``img_size``
    (mirrored when ``flip``); brightness and contrast act on the thermal counts."""

    grid: tuple[int, int]
    top: int
    left: int
    flip: bool
    brightness: float
    contrast: float


def preprocess_thermal(raw: np.ndarray, size: Sequence[int]) -> Tensor:
    """One raw thermal image -> the network input, exactly as ``MS2Dataset`` reads an evaluation frame.

    Raw counts ``(H, W)`` (any integer or float dtype) are resized bilinearly (half-pixel) to ``size`` and normalized
    as ``normalize_thermal`` (the image's own 1st-99th percentile clip, min-max, mean/std), in float32. Integer counts
    at the network size take the exact histogram path; everything else is shifted by its minimum first (exact, and it
    keeps float32's resolution of the counts). ``examples/predict.py`` calls this function, so a user's images are
    preprocessed as in training.

    Shape:
        raw: ``(H, W)``; output ``(3, *size)`` float32 (the 3 channels are a stride-0 view of one).

    Example:
        >>> x = preprocess_thermal(np.arange(200, dtype=np.uint16).reshape(10, 20) + 3000, (10, 20))
        >>> x.shape, x.dtype, round(x.min().item(), 4), round(x.max().item(), 4)
        (torch.Size([3, 10, 20]), torch.float32, -2.0, 2.4444)
    """
    size = check_size(size)
    raw = np.asarray(raw)
    if raw.ndim != 2 or not (np.issubdtype(raw.dtype, np.integer) or np.issubdtype(raw.dtype, np.floating)):
        raise ValueError(f"raw thermal must be a 2-D array of counts, got {raw.dtype} of shape {raw.shape}")
    if raw.shape == size and np.issubdtype(raw.dtype, np.unsignedinteger):  # the counts themselves: integers
        return torch.from_numpy(_normalize_counts_np(raw))[None].expand(3, -1, -1)
    x = raw.astype(np.float32)
    x -= np.float32(raw.min())
    return torch.from_numpy(normalize_thermal_np(resize_linear(x, size)))[None].expand(3, -1, -1)


def resize_linear(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Half-pixel bilinear (as ``resize_bilinear``), float32 weights in OpenCV; no copy at the same size."""
    if image.shape[:2] == size:
        return image
    return cv2.resize(image, (size[1], size[0]), interpolation=cv2.INTER_LINEAR)


def crop(image: np.ndarray, draw: Draw, size: tuple[int, int]) -> np.ndarray:
    """The ``size`` window of a ``draw.grid`` image, in its last two axes (a view). A flip of the grid image
    followed by the crop at ``left`` is the mirrored crop at ``grid_w - left - W``, flipped: the resize commutes
    with the flip."""
    H, W = size
    if image.shape[-2:] == size:
        return image[..., ::-1] if draw.flip else image
    rows = slice(draw.top, draw.top + H)
    if draw.flip:
        start = draw.grid[1] - draw.left - W
        return image[..., rows, start : start + W][..., ::-1]
    return image[..., rows, draw.left : draw.left + W]


def nearest(depth: np.ndarray, draw: Draw, size: tuple[int, int]) -> np.ndarray:
    """Nearest-neighbour resample (as ``resize_nearest``: input index ``floor((i + 0.5) * in / out)``) of the crop
    window of the grid, by index arrays: only the kept pixels are gathered, and values are only ever copied. A flip
    mirrors the input first, as the previous reader did (mirroring the output instead differs at exact ties)."""
    H, W = size
    height, width = depth.shape
    if depth.shape == size == draw.grid and not draw.flip:
        return depth
    rows = np.arange(draw.top, draw.top + H)
    cols = np.arange(draw.left, draw.left + W)
    src_rows = np.minimum(((rows + 0.5) * (height / draw.grid[0])).astype(np.int64), height - 1)
    src_cols = np.minimum(((cols + 0.5) * (width / draw.grid[1])).astype(np.int64), width - 1)
    if draw.flip:
        src_cols = width - 1 - src_cols
    return depth.take(src_rows, axis=0).take(src_cols, axis=1)


def _order_statistics(flat: np.ndarray, ranks: Sequence[int], bins: int = 4096) -> list[float]:
    """The ``ranks``-th smallest values (0-based) of a 1-D float array, exactly, by a histogram select: the values
    are binned monotonically (one pass each for min, max, binning and counting), the bin holding each rank is found
    from the cumulative counts, and only that bin's values are partitioned. 3-10x faster than ``np.partition`` on a
    256 x 640 image, whose introselect moves the whole array several times."""
    low, high = float(flat.min()), float(flat.max())
    if not high > low:
        return [low] * len(ranks)
    index = flat - np.float32(low)
    index *= np.float32((bins - 1) / (high - low))
    if flat.size < 2**24 and bins <= 2**16:  # OpenCV's histogram counts in float32: exact below 2**24
        index = index.astype(np.uint16)  # truncation of values >= 0: floor, monotone in the value
        counts = cv2.calcHist([index.reshape(1, -1)], [0], None, [bins], [0, bins]).reshape(-1).astype(np.int64)
    else:
        index = index.astype(np.intp)
        counts = np.bincount(index, minlength=bins)
    cumulative = np.cumsum(counts)
    members: dict[int, np.ndarray] = {}
    values = []
    for rank in ranks:
        b = int(np.searchsorted(cumulative, rank, side="right"))
        if b not in members:
            members[b] = flat[index == b]
        offset = rank - (int(cumulative[b - 1]) if b else 0)
        values.append(float(np.partition(members[b], offset)[offset]))
    return values


def normalize_thermal_np(x: np.ndarray) -> np.ndarray:
    """``normalize_thermal`` of one ``(H, W)`` float32 image (any shift of the counts), one channel, float32.

    The percentiles are interpolated linearly between order statistics, as numpy's default method, found by a
    histogram select (``_order_statistics``) instead of a sort; the clip, min-max and mean/std are one fused
    multiply-add (after the clip the minimum and maximum are the percentiles themselves).
    """
    flat = x.reshape(-1)
    n = flat.size
    positions = (0.01 * (n - 1), 0.99 * (n - 1))
    ranks = sorted({r for p in positions for r in (int(p), min(int(p) + 1, n - 1))})
    value = dict(zip(ranks, _order_statistics(flat, ranks), strict=True))
    low, high = (value[int(p)] + (value[min(int(p) + 1, n - 1)] - value[int(p)]) * (p - int(p)) for p in positions)
    if not high > low:
        return np.full(x.shape, -THERMAL_MEAN / THERMAL_STD, dtype=np.float32)
    out = np.clip(x, np.float32(low), np.float32(high))
    out -= np.float32(low)
    out *= np.float32(1.0 / (THERMAL_STD * (high - low)))
    out -= np.float32(THERMAL_MEAN / THERMAL_STD)
    return out


def _normalize_counts_np(raw: np.ndarray) -> np.ndarray:
    """``normalize_thermal_np`` of integer counts (an image not resampled), exactly, by a histogram and a lookup
    table: the order statistics come from the cumulative counts, and the normalized value of every count in
    ``[0, max]`` is computed once, in float64, then gathered (one pass over the image instead of five)."""
    cumulative = np.cumsum(np.bincount(raw.reshape(-1)))
    n = raw.size

    def order_statistic(rank: int) -> float:
        return float(np.searchsorted(cumulative, rank, side="right"))

    bounds = []
    for p in (0.01 * (n - 1), 0.99 * (n - 1)):
        a, b = order_statistic(int(p)), order_statistic(min(int(p) + 1, n - 1))
        bounds.append(a + (b - a) * (p - int(p)))
    low, high = bounds
    if not high > low:
        return np.full(raw.shape, -THERMAL_MEAN / THERMAL_STD, dtype=np.float32)
    counts = np.arange(cumulative.size, dtype=np.float64)
    table = ((np.clip(counts, low, high) - low) / (high - low) - THERMAL_MEAN) / THERMAL_STD
    return table.astype(np.float32).take(raw)
