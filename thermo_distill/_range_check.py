"""The first-batches check of the teacher-input declaration: a stateful heuristic with one job, to stop a run whose
declared input (``rgb_input``, ``max_value``, the statistics) the data contradicts, before it trains on wrong
teacher inputs and confidences, and never to stop a correctly declared run on a batch mid-training.

The rules: a batch clearly in range settles the declaration for good (nothing is inspected afterwards); values no
resize overshoot explains are an error at once, naming the argument that fixes it; a near-black batch settles
nothing, and only ``CALLS`` of them in a row at the start are taken for a wrong declaration. A ``confidence=``
given on those first calls is compared with [0, 1].

Under a process group every rank takes the same decision, the one a single process would take on the global batch:
the bounds it judges are all-reduced over the ranks (``_distributed.global_bounds``, only on these first calls), so
either every rank goes on or every rank raises the same message (a rank raising alone would leave the others waiting
in the next collective until its timeout).
"""

from __future__ import annotations

import torch
from torch import Tensor

from ._distributed import global_bounds
from ._runtime import has_data
from ._teacher_input import TeacherInput

__all__ = ["RangeCheck", "CALLS", "NEAR_BLACK", "OUT_OF_RANGE"]

# The declared input range is compared with at most this many first batches: a batch that is clearly in range
# settles it at once; only as many consecutive near-black batches are taken for a wrong declaration.
CALLS = 8
# A raw batch whose brightest value is below this fraction of max_value is near-black: it may be a dark frame, or
# an image in a smaller range than declared (in [0, 1], or already normalized), so it settles nothing.
NEAR_BLACK = 0.03
# Beyond this fraction of the range (below 0, above max_value) no resize overshoot goes: a wrong declaration.
OUT_OF_RANGE = 0.25


def _bounds(x: Tensor) -> tuple[float, float]:
    """``min(x), max(x)`` over the global batch (every rank's ``x`` under a process group) read to the host
    (float32, float64 for float64 ``x``): every decision below is taken on these, so it is the same on every rank."""
    x = x.detach()
    low, high = (float(v) for v in torch.stack(torch.aminmax(x if x.dtype == torch.float64 else x.float())).tolist())
    return global_bounds(low, high, x)


class RangeCheck:
    """Compares the first batches with ``declared`` (see the module docstring); :meth:`observe` each batch."""

    def __init__(self, declared: TeacherInput) -> None:
        self.declared = declared
        self.calls_left = CALLS
        self.near_black: list[tuple[float, float]] = []

    @property
    def settled(self) -> bool:
        return self.calls_left <= 0

    def observe(self, rgb: Tensor, confidence: Tensor | None) -> None:
        """Judge one batch (and a given confidence) while the declaration is unsettled; raises ``ValueError``."""
        if self.settled or not has_data(rgb):
            return
        if confidence is not None and isinstance(confidence, Tensor) and confidence.is_floating_point():
            low_c, high_c = _bounds(confidence)
            if low_c < -1e-6 or high_c > 1 + 1e-6:
                raise ValueError(
                    f"confidence must lie in [0, 1] (luminance_confidence's range), got values in [{low_c:.4g}, "
                    f"{high_c:.4g}] on the first call; outside it the weighted loss can go negative"
                )
        declared = self.declared
        if declared.rgb_input == "raw" and not rgb.is_floating_point():
            # Integer images: the dtype says the range, the values need not be looked at.
            if declared.max_value < 2 or (rgb.dtype == torch.uint8 and declared.max_value > 255):
                raise ValueError(
                    f"rgb is {rgb.dtype}, but max_value={declared.max_value:g}: pass the white level of the data "
                    "(max_value=255 for uint8 images)"
                )
            self.calls_left = 0
            return
        if declared.rgb_input == "raw":
            low, high = _bounds(rgb)
            top = declared.max_value
            stated = f"rgb_input='raw' declares raw intensities in [0, {top:g}] (max_value={top:g})"
            if low < -OUT_OF_RANGE * top:
                raise ValueError(
                    f"the rgb batch has values down to {low:.4g}, but {stated}: it looks mean/std normalized "
                    "already. Pass the raw image (the wrapper normalizes it for the teacher), or declare the "
                    "normalization: rgb_input='normalized', teacher_normalization='imagenet' (or its (mean, std))"
                )
            if high > (1 + OUT_OF_RANGE) * top:
                raise ValueError(
                    f"the rgb batch has values up to {high:.4g}, but {stated}: pass the white level of the data "
                    "as max_value (255 for 8-bit images, 65535 for 16-bit ones, 1.0 for images in [0, 1])"
                )
            if high > NEAR_BLACK * top:
                self.calls_left = 0  # in range: settled
                return
            unit_hint = (
                "images in [0, 1] (pass max_value=1.0)"
                if low >= -OUT_OF_RANGE
                else "images normalized already (pass rgb_input='normalized' with their teacher_normalization)"
            )
        else:
            low, high = _bounds(declared.unnormalized(rgb))
            if low < -OUT_OF_RANGE or high > 1 + OUT_OF_RANGE:
                raise ValueError(
                    "rgb_input='normalized' declares rgb normalized with teacher_normalization="
                    f"{declared.normalization!r}, but undone with those statistics the rgb batch spans "
                    f"[{low:.4g}, {high:.4g}] instead of [0, 1]: pass the raw image with rgb_input='raw' and its "
                    "max_value, or the statistics it was normalized with"
                )
            if _bounds(rgb)[0] < 0:
                self.calls_left = 0  # darker than the mean somewhere, as normalized images are: settled
                return
            unit_hint = "raw images in [0, 1], not normalized (pass rgb_input='raw', max_value=1.0)"
        self.near_black.append((low, high))
        self.calls_left -= 1
        if self.calls_left == 0:
            seen = ", ".join(f"[{a:.3g}, {b:.3g}]" for a, b in self.near_black)
            what = (
                f"under {NEAR_BLACK:.0%} of max_value={declared.max_value:g}"
                if declared.rgb_input == "raw"
                else "without a value below 0 (a normalized image is negative wherever it is darker than the mean)"
            )
            raise ValueError(
                f"the first {CALLS} rgb batches all lie {what} (ranges {seen}): these look like "
                f"{unit_hint}. As declared, the teacher would see wrong inputs and the confidence would be wrong"
            )
