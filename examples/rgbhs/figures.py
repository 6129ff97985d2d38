"""Depth pictures people can read: labelled panels, one colour bar in metres, the error map, a title.

Two figures, both matplotlib (an ``examples`` dependency) with the non-interactive Agg backend:

- :func:`evaluation_figure` (what ``train_ms2.py`` writes during validation and test): 2 x 3 panels, the RGB image
  with its luminance confidence printed on it | the thermal input | the prediction, then predicted against true
  depth per pixel | the AbsRel error map | the ground truth; prediction and ground truth (one above the other)
  share one colour scale and one colour bar in metres; the title names the split, the frame and the AbsRel.
- :func:`prediction_figure` (what ``predict.py`` writes): thermal | depth with a colour bar in metres, and with a
  ground truth also the ground truth and the AbsRel error map.

Depth is drawn on a logarithmic colour scale (near objects bright), so that 2 m and 4 m differ as much as 20 m and
40 m; the colour bar is labelled in metres. The error map is ``|pred - gt| / gt`` on the valid ground-truth pixels
(``1e-3 < gt < 80``, the MS^2 protocol), on a fixed 0-0.5 scale so that pictures compare across images.

Example:
    >>> import tempfile, numpy as np
    >>> gt = np.linspace(2.0, 40.0, 32 * 64).reshape(32, 64)
    >>> path = Path(tempfile.mkdtemp()) / "fig.png"
    >>> info = evaluation_figure(path, thermal=np.random.rand(32, 64), pred=gt * 1.1, gt=gt, rgb=None, confidence=None,
    ...                         split="val", frame="seq/000001")
    >>> round(info["abs_rel"], 3), info["panels"][:3], info["path"].is_file()
    (0.1, ['RGB (teacher input)', 'thermal input', 'prediction'], True)
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

MIN_DEPTH, MAX_DEPTH = 1e-3, 80.0  # the MS^2 protocol's valid ground truth


ERROR_MAX = 0.5  # top of the AbsRel colour scale: fixed, so that the maps of different images compare


_DEPTH_CMAP, _ERROR_CMAP, _MISSING = "magma_r", "inferno", "#5a5a5a"


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=False)  # files only; never opens a window
    import matplotlib.pyplot as plt

    return plt


def _as_2d(x: object, name: str) -> np.ndarray:
    array = np.asarray(x.detach().cpu() if hasattr(x, "detach") else x, dtype=np.float64)
    while array.ndim > 2 and array.shape[0] == 1:  # (1, 1, H, W) and (1, H, W) tensors
        array = array[0]
    if array.ndim != 2:
        raise ValueError(f"{name} must be one (H, W) image (leading singleton axes allowed), got shape {np.shape(x)}")
    return array


def _valid(gt: np.ndarray) -> np.ndarray:
    return np.isfinite(gt) & (gt > MIN_DEPTH) & (gt < MAX_DEPTH)


def abs_rel_map(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """``|pred - gt| / gt`` where the ground truth is valid (``1e-3 < gt < 80``), NaN elsewhere.

    The prediction is clamped to [1e-3, 80] first, as the metrics do. Shapes ``(H, W)``.

    Example:
        >>> error = abs_rel_map(np.array([[2.0, 5.0]]), np.array([[4.0, 0.0]]))
        >>> float(error[0, 0]), bool(np.isnan(error[0, 1]))
        (0.5, True)
    """
    pred, gt = _as_2d(pred, "pred"), _as_2d(gt, "gt")
    if pred.shape != gt.shape:
        raise ValueError(f"pred and gt must have the same shape, got {pred.shape} and {gt.shape}")
    valid = _valid(gt)
    error = np.full(gt.shape, np.nan)
    error[valid] = np.abs(np.clip(pred[valid], MIN_DEPTH, MAX_DEPTH) - gt[valid]) / gt[valid]
    return error


def depth_range(*depths: np.ndarray | None) -> tuple[float, float]:
    """(low, high) metres of one colour scale for all the maps: their valid values' 1st and 99th percentiles."""
    values = [d[_valid(d)] for d in (_as_2d(d, "depth") for d in depths if d is not None)]
    values = np.concatenate(values) if values else np.empty(0)
    if values.size == 0:
        return 1.0, MAX_DEPTH
    low, high = np.percentile(values, [1, 99])
    low = max(float(low), 0.1)
    return low, max(float(high), low * 1.5)


def _depth_panel(ax, depth: np.ndarray, norm, title: str, mask: np.ndarray | None = None):
    plt = _pyplot()
    cmap = plt.get_cmap(_DEPTH_CMAP).with_extremes(bad=_MISSING)
    shown = np.clip(depth, norm.vmin, norm.vmax)  # beyond the scale: its end colour, not a hole
    if mask is not None:
        shown = np.ma.masked_where(~mask, shown)
    image = ax.imshow(shown, cmap=cmap, norm=norm)
    _label(ax, title)
    return image


def _error_panel(ax, error: np.ndarray):
    plt = _pyplot()
    cmap = plt.get_cmap(_ERROR_CMAP).with_extremes(bad=_MISSING)
    image = ax.imshow(np.ma.masked_invalid(error), cmap=cmap, vmin=0.0, vmax=ERROR_MAX)
    _label(ax, "AbsRel error |d - d*| / d* (grey: no ground truth)")
    return image


def _grey_panel(ax, image: np.ndarray, title: str) -> None:
    low, high = np.percentile(image, [1, 99]) if image.size else (0.0, 1.0)
    ax.imshow(image, cmap="gray", vmin=low, vmax=high if high > low else low + 1)
    _label(ax, title)


def _label(ax, title: str) -> None:
    ax.set_title(title, fontsize=9)
    ax.set_xticks([])
    ax.set_yticks([])


def _depth_norm(low: float, high: float):
    from matplotlib.colors import LogNorm

    return LogNorm(vmin=low, vmax=high)


def _metre_ticks(axis) -> None:
    """Log-scale ticks at 1, 2, 5 x 10^k written as plain numbers (``20``, not ``2 x 10^1``)."""
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    axis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
    axis.set_major_formatter(FuncFormatter(lambda value, _: f"{value:g}"))
    axis.set_minor_formatter(NullFormatter())


def _depth_colorbar(fig, image, axes) -> None:
    bar = fig.colorbar(image, ax=axes, fraction=0.04, pad=0.02)
    bar.set_label("depth (m)")
    _metre_ticks(bar.ax.yaxis)


def _save(fig, path: str | os.PathLike[str], abs_rel: float | None, **extra: Any) -> dict[str, Any]:
    """Write atomically (a temporary name, then a rename): a reader never sees half a PNG.

    Returns ``{"abs_rel", "panels" (the titles of the figure's panels, row by row), "path", **extra}``.
    """
    plt = _pyplot()
    panels = [ax.get_title() for ax in fig.axes if ax.get_title()]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.png")
    try:
        fig.savefig(tmp, format="png")
        os.replace(tmp, path)
    finally:
        plt.close(fig)
        tmp.unlink(missing_ok=True)
    return {"abs_rel": abs_rel, "panels": panels, "path": path, **extra}


def _fixed_layout(fig, rows: int) -> None:
    """Margins in inches turned into figure fractions: room for the titles, the scatter's labels and the colour
    bars. A fixed layout, because matplotlib's constrained layout took two thirds of the time of a figure."""
    width, height = fig.get_size_inches()
    fig.subplots_adjust(
        left=0.55 / width,
        right=1 - 0.9 / width,  # the last colour bar and its label
        top=1 - 0.55 / height,
        bottom=(0.5 if rows > 1 else 0.1) / height,
        wspace=0.3,
        hspace=0.35 if rows > 1 else 0.0,
    )


def _figsize(height: int, width: int, rows: int, cols: int, min_panel_width: float = 4.0) -> tuple[float, float]:
    """Inches for ``rows x cols`` panels of the image's aspect, each at least ``min_panel_width`` wide."""
    panel_w = max(min_panel_width, width / 100)
    panel_h = panel_w * height / width
    return cols * panel_w + 1.8, rows * (panel_h + 0.45) + 0.6


def evaluation_figure(
    path: str | os.PathLike[str],
    *,
    thermal: np.ndarray,
    pred: np.ndarray,
    gt: np.ndarray,
    rgb: np.ndarray | None,
    confidence: float | None,
    split: str,
    frame: str,
    dpi: int = 100,
) -> dict[str, Any]:
    """The 2 x 3 validation/test picture.

    Returns:
        ``{"abs_rel": the image's AbsRel (NaN without valid ground truth), "panels": the panel titles, "path",
        "title", "confidence_text": what is printed on the RGB image or None}``.

    Args:
        path: the PNG to write.
        thermal: ``(H, W)`` the network's thermal input (any scale; shown with a 1-99 % grey stretch).
        pred, gt: ``(H, W)`` metres; ``gt`` 0 where missing.
        rgb: ``(H, W, 3)`` 0..255 RGB image of the same frame, or None (the panel then says so).
        confidence: the luminance confidence of ``rgb`` (paper Eq. 8-11), printed on it, or None.
        split, frame: for the title.
        dpi: pixels per inch (each panel is at least 400 px wide at 100).
    """
    plt = _pyplot()
    thermal, pred, gt = _as_2d(thermal, "thermal"), _as_2d(pred, "pred"), _as_2d(gt, "gt")
    if not pred.shape == gt.shape == thermal.shape:
        raise ValueError(f"thermal, pred and gt must have one shape, got {thermal.shape}, {pred.shape}, {gt.shape}")
    error = abs_rel_map(pred, gt)
    abs_rel = float(np.nanmean(error)) if np.isfinite(error).any() else float("nan")
    confidence_text = None
    height, width = gt.shape
    fig, axes = plt.subplots(2, 3, figsize=_figsize(height, width, 2, 3), dpi=dpi)
    _fixed_layout(fig, rows=2)
    if rgb is not None:
        rgb = np.asarray(rgb.detach().cpu() if hasattr(rgb, "detach") else rgb, dtype=np.float64)
        if rgb.ndim != 3 or rgb.shape[-1] != 3:
            raise ValueError(f"rgb must be (H, W, 3) in 0..255, got shape {rgb.shape}")
        axes[0, 0].imshow(np.clip(rgb, 0, 255).astype(np.uint8))
        _label(axes[0, 0], "RGB (teacher input)")
        if confidence is not None:
            confidence_text = f"luminance confidence {float(confidence):.2f}"
            axes[0, 0].text(
                0.02,
                0.95,
                confidence_text,
                transform=axes[0, 0].transAxes,
                va="top",
                fontsize=10,
                color="white",
                bbox={"facecolor": "black", "alpha": 0.6, "pad": 2, "edgecolor": "none"},
            )
    else:
        axes[0, 0].set_facecolor(_MISSING)
        axes[0, 0].text(0.5, 0.5, "no RGB image", ha="center", va="center", transform=axes[0, 0].transAxes)
        _label(axes[0, 0], "RGB (teacher input)")
    _grey_panel(axes[0, 1], thermal, "thermal input")
    # Prediction above ground truth in the last column: one colour bar beside both reads for both.
    norm = _depth_norm(*depth_range(pred, gt))
    image = _depth_panel(axes[0, 2], pred, norm, "prediction")
    _depth_panel(axes[1, 2], gt, norm, "ground truth (grey: missing)", mask=_valid(gt))
    _depth_colorbar(fig, image, [axes[0, 2], axes[1, 2]])
    bar = fig.colorbar(_error_panel(axes[1, 1], error), ax=axes[1, 1], fraction=0.04, pad=0.02)
    bar.set_label("AbsRel")
    scatter = axes[1, 0]
    valid = np.isfinite(error)
    if valid.any():
        step = max(1, int(valid.sum()) // 4000)  # enough points to see the spread; a small file
        g, p = gt[valid][::step], np.clip(pred[valid][::step], MIN_DEPTH, MAX_DEPTH)
        scatter.scatter(g, p, s=2, alpha=0.3, color="tab:blue", rasterized=True)
        low, high = norm.vmin, norm.vmax
        scatter.plot([low, high], [low, high], color="black", lw=1)
        scatter.set_xscale("log")
        scatter.set_yscale("log")
        scatter.set_xlim(low, high)
        scatter.set_ylim(low, high)
        _metre_ticks(scatter.xaxis)
        _metre_ticks(scatter.yaxis)
    scatter.set_xlabel("true depth (m)", fontsize=8)
    scatter.set_ylabel("predicted depth (m)", fontsize=8)
    scatter.set_title("per pixel: predicted vs true", fontsize=9)
    scatter.tick_params(labelsize=7)
    title = f"{split} | frame {frame} | AbsRel {abs_rel:.3f}"
    fig.suptitle(title, fontsize=11)
    return _save(fig, path, abs_rel, title=title, confidence_text=confidence_text)


def prediction_figure(
    path: str | os.PathLike[str],
    *,
    thermal: np.ndarray,
    depth: np.ndarray,
    gt: np.ndarray | None = None,
    title: str = "",
    dpi: int = 100,
) -> dict[str, Any]:
    """thermal | depth (colour bar in metres), and with ``gt``: | ground truth | AbsRel error map.

    Returns ``{"abs_rel", "panels", "path", "title"}``: ``abs_rel`` is the image's AbsRel with a ground truth (NaN
    when none of it is valid), else None. Shapes ``(H, W)``.
    """
    plt = _pyplot()
    thermal, depth = _as_2d(thermal, "thermal"), _as_2d(depth, "depth")
    if gt is not None:
        gt = _as_2d(gt, "gt")
        if gt.shape != depth.shape:
            raise ValueError(f"the ground truth has shape {gt.shape}, the prediction {depth.shape}")
    cols = 2 if gt is None else 4
    height, width = depth.shape
    fig, axes = plt.subplots(1, cols, figsize=_figsize(height, width, 1, cols), dpi=dpi)
    _fixed_layout(fig, rows=1)
    _grey_panel(axes[0], thermal, "thermal input")
    norm = _depth_norm(*depth_range(depth, gt))
    image = _depth_panel(axes[1], depth, norm, "predicted depth")
    abs_rel = None
    if gt is not None:
        _depth_panel(axes[2], gt, norm, "ground truth (grey: missing)", mask=_valid(gt))
        error = abs_rel_map(depth, gt)
        abs_rel = float(np.nanmean(error)) if np.isfinite(error).any() else float("nan")
        bar = fig.colorbar(_error_panel(axes[3], error), ax=axes[3], fraction=0.04, pad=0.02)
        bar.set_label("AbsRel")
        title = f"{title} | AbsRel {abs_rel:.3f}" if title else f"AbsRel {abs_rel:.3f}"
    _depth_colorbar(fig, image, list(axes[1:3]) if gt is not None else axes[1])
    if title:
        fig.suptitle(title, fontsize=11)
    return _save(fig, path, abs_rel, title=title)
