"""The first-batches check of the teacher-input declaration: a stateful heuristic with one job, to stop a run whose
declared input (``rgb_input``, ``max_value``, the statistics) the data contradicts before any alignment step is
trained on wrong teacher inputs and confidences, and never to stop a run once a batch has settled its declaration.

Each batch is judged alone (:meth:`RangeCheck.judge`, which reads values and never raises) to one of three
verdicts, and the verdict is applied (:meth:`RangeCheck.apply`), so that a step deciding across processes can sit
between the two:

- ``"settles"``: the values fit the declaration and no common mistake; nothing is inspected afterwards. Integer
  images of any dtype are judged by their values as float ones are, except a dtype whose range is exactly the
  declared one (uint8 with ``max_value=255``), which settles at once (it holds neither [0, 1] nor normalized images);
- ``"contradicts"``: values no resize overshoot explains, 8-bit levels divided by 255 (every value a multiple of
  1/255 in [0, 1], not all integers) under a larger ``max_value`` or declared normalized, or a dtype that cannot
  hold ``max_value``: an error at once, naming the argument that fixes it;
- ``"unsettled"``: the values fit the declaration and a mistake as well (a raw batch under ``NEAR_BLACK`` of
  ``max_value``: a dark frame, or images in [0, 1]; a normalized batch within [-0.25, 1.25]: a grey scene, or raw
  images in [0, 1]). The wrapper withholds that batch's alignment terms (its loss is 0, with a warning), so no step
  trains on a declaration that may be wrong; ``CALLS`` of them in a row at the start are an error.

A ``confidence=`` given on those first calls is compared with [0, 1].

Under a process group every rank takes the same decision, the one a single process would take on the global batch:
the bounds it judges are all-reduced over the ranks (``_distributed.global_bounds``, only on these first calls), and
so is the test for 8-bit levels (``_distributed.on_every_rank``), so either every rank goes on or every rank raises
the same message (a rank raising alone would leave the others waiting in the next collective until its timeout).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import torch
from torch import Tensor

from ._distributed import global_bounds, on_every_rank
from ._runtime import has_data
from ._teacher_input import TeacherInput

__all__ = ["RangeCheck", "Verdict", "CALLS", "NEAR_BLACK", "OUT_OF_RANGE", "LEVELS"]

# The declared input range is compared with at most this many first batches: a batch that settles it ends the
# check at once; only as many consecutive unsettled batches are taken for a wrong declaration.
CALLS = 8
# A raw batch whose brightest value is below this fraction of max_value is near-black: it may be a dark frame, or
# an image in a smaller range than declared (in [0, 1], or already normalized), so it settles nothing.
NEAR_BLACK = 0.03
# Beyond this fraction of the range (below 0, above max_value) no resize overshoot goes: a wrong declaration.
OUT_OF_RANGE = 0.25
# The levels of an 8-bit decoder: images in [0, 1] made from one (torchvision ToTensor, PIL) hold multiples of 1/255.
LEVELS = 255


@dataclass(frozen=True)
class Verdict:
    """One batch judged against the declaration: ``outcome`` (``"settles"``, ``"unsettled"``, ``"contradicts"``),
    ``message`` (the error of a contradiction, or where an unsettled batch lies), the batch's ``bounds``, and for an
    unsettled batch the ``hint``: the mistake it could be, with the argument that fixes it."""

    outcome: str
    message: str = ""
    bounds: tuple[float, float] | None = None
    hint: str = ""


def _bounds(x: Tensor) -> tuple[float, float]:
    """``min(x), max(x)`` over the global batch (every rank's ``x`` under a process group) read to the host
    (float32, float64 for float64 ``x``): every decision below is taken on these, so it is the same on every rank."""
    x = x.detach()
    low, high = (float(v) for v in torch.stack(torch.aminmax(x if x.dtype == torch.float64 else x.float())).tolist())
    return global_bounds(low, high, x)


def _eight_bit_levels(x: Tensor, low: float, high: float) -> bool:
    """Whether float32/float64 ``x`` holds 8-bit levels divided by 255: every value a multiple of 1/255 in [0, 1],
    not all integers (a 0..255 image is integral, and a resized one is off these levels)."""
    if x.dtype not in (torch.float32, torch.float64) or low < 0 or high > 1 or high == 0:
        return False
    x = x.detach()
    levels = x * LEVELS
    # float32 holds k / 255 to ~6e-8; a resized image lands between levels (0.5 of one on average)
    return bool(((levels - levels.round()).abs().amax() <= 1e-3) & ((x - x.round()).abs().amax() > 0))


class RangeCheck:
    """Compares the first batches with ``declared`` (see the module docstring): :meth:`observe` each batch."""

    def __init__(self, declared: TeacherInput) -> None:
        self.declared = declared
        self.calls_left = CALLS
        self.near_black: list[tuple[float, float]] = []

    @property
    def settled(self) -> bool:
        return self.calls_left <= 0

    def observe(self, rgb: Tensor, confidence: Tensor | None, *, inert: bool = False) -> bool:
        """Judge one batch (and a given confidence) while the declaration is unsettled, and apply the verdict.
        ``inert``: nothing of this call depends on the declaration (no statistics for the teacher, no confidence
        from ``rgb``): only the confidence is checked, the batch is neither judged nor withheld.

        Returns:
            Whether this batch's alignment terms may train: True once settled (and where values cannot be read:
            under ``torch.compile``, on meta tensors), False for an unsettled batch (a ``UserWarning`` says why).

        Raises:
            ValueError: the batch contradicts the declaration, or ``CALLS`` batches in a row left it unsettled.
        """
        if self.settled or not has_data(rgb):
            return True
        self.check_confidence(confidence)
        return True if inert else self.apply(self.judge(rgb))

    @staticmethod
    def check_confidence(confidence: Tensor | None) -> None:
        if confidence is not None and isinstance(confidence, Tensor) and confidence.is_floating_point():
            low_c, high_c = _bounds(confidence)
            if low_c < -1e-6 or high_c > 1 + 1e-6:
                raise ValueError(
                    f"confidence must lie in [0, 1] (luminance_confidence's range), got values in [{low_c:.4g}, "
                    f"{high_c:.4g}] on the first call; outside it the weighted loss can go negative"
                )

    # ---------------------------------------------------------------------------------------------------------------
    def judge(self, rgb: Tensor) -> Verdict:
        """The verdict on one batch alone; reads its values (one host read), never raises, changes nothing."""
        if self.declared.rgb_input == "raw":
            return self._judge_raw(rgb)
        return self._judge_normalized(rgb)

    def _judge_raw(self, rgb: Tensor) -> Verdict:
        top = self.declared.max_value
        stated = f"rgb_input='raw' declares raw intensities in [0, {top:g}] (max_value={top:g})"
        if not rgb.is_floating_point():
            dtype_top = 1 if rgb.dtype == torch.bool else torch.iinfo(rgb.dtype).max
            if top < 2 or top > dtype_top:
                return Verdict(
                    "contradicts",
                    f"rgb is {rgb.dtype} (values 0..{dtype_top}), but max_value={top:g}: pass the white level of the "
                    "data (max_value=255 for 8-bit images, 65535 for 16-bit ones)",
                )
            if top == dtype_top:
                return Verdict("settles")  # the dtype's own range: no [0, 1] or normalized image is stored so
        low, high = _bounds(rgb)
        seen = (low, high)
        if low < -OUT_OF_RANGE * top:
            return Verdict(
                "contradicts",
                f"the rgb batch has values down to {low:.4g}, but {stated}: it looks mean/std normalized already. "
                "Pass the raw image (the wrapper normalizes it for the teacher), or declare the normalization: "
                "rgb_input='normalized', teacher_normalization='imagenet' (or its (mean, std))",
                seen,
            )
        if high > (1 + OUT_OF_RANGE) * top:
            kind = f"rgb is {rgb.dtype}; " if not rgb.is_floating_point() else ""
            return Verdict(
                "contradicts",
                f"the rgb batch has values up to {high:.4g}, but {stated}: {kind}pass the white level of the data as "
                "max_value (255 for 8-bit images, 65535 for 16-bit ones, 1.0 for images in [0, 1])",
                seen,
            )
        if high > NEAR_BLACK * top:
            return Verdict("settles", bounds=seen)
        # near-black under max_value: a dark frame, unless the values tell otherwise
        if low < -OUT_OF_RANGE * max(high, top / LEVELS):
            return Verdict(
                "contradicts",
                f"the rgb batch spans [{low:.4g}, {high:.4g}], but {stated}: values below 0 by more than a quarter "
                "of its brightest one (no resize overshoot of a dark image goes that far; a normalized image does "
                "wherever it is darker than the mean). Pass the raw image, or declare the normalization: "
                "rgb_input='normalized', teacher_normalization='imagenet' (or its (mean, std))",
                seen,
            )
        if top > 1 + OUT_OF_RANGE and on_every_rank(_eight_bit_levels(rgb, low, high), rgb):
            return Verdict(
                "contradicts",
                f"the rgb batch holds 8-bit levels divided by 255 (every value a multiple of 1/255 in [0, 1], up to "
                f"{high:.4g}), but {stated}: these are images in [0, 1]; pass max_value=1.0 (or the 0..255 image). "
                "As declared the teacher would see near-black inputs and the confidence would be ~0",
                seen,
            )
        if low < -OUT_OF_RANGE:
            could_be = "images normalized already (pass rgb_input='normalized' with their teacher_normalization)"
        elif high <= 1 + OUT_OF_RANGE and rgb.is_floating_point():
            could_be = "images in [0, 1] (pass max_value=1.0)"
        elif high <= (1 + OUT_OF_RANGE) * LEVELS < top:
            could_be = "8-bit images (pass max_value=255)"
        else:
            could_be = "images in a smaller range than declared (pass their white level as max_value)"
        return Verdict("unsettled", f"under {NEAR_BLACK:.0%} of max_value={top:g}", seen, could_be)

    def _judge_normalized(self, rgb: Tensor) -> Verdict:
        declared = self.declared
        low, high = _bounds(declared.unnormalized(rgb))
        if low < -OUT_OF_RANGE or high > 1 + OUT_OF_RANGE:
            return Verdict(
                "contradicts",
                "rgb_input='normalized' declares rgb normalized with teacher_normalization="
                f"{declared.normalization!r}, but undone with those statistics the rgb batch spans [{low:.4g}, "
                f"{high:.4g}] instead of [0, 1]: pass the raw image with rgb_input='raw' and its max_value, or the "
                "statistics it was normalized with",
                (low, high),
            )
        # the mistake to tell apart: raw images in [0, 1] declared normalized (values within [0, 1] plus overshoot)
        low, high = _bounds(rgb)
        if low < -OUT_OF_RANGE or high > 1 + OUT_OF_RANGE:
            # darker than the mean somewhere, or brighter than any raw [0, 1] image (snow, overexposure)
            return Verdict("settles", bounds=(low, high))
        if on_every_rank(_eight_bit_levels(rgb, low, high), rgb):
            return Verdict(
                "contradicts",
                "rgb_input='normalized' declares rgb normalized with teacher_normalization="
                f"{declared.normalization!r}, but the rgb batch holds 8-bit levels divided by 255 (every value a "
                "multiple of 1/255 in [0, 1]): these are raw images in [0, 1]; pass rgb_input='raw', max_value=1.0",
                (low, high),
            )
        return Verdict(
            "unsettled",
            f"within [{-OUT_OF_RANGE:g}, {1 + OUT_OF_RANGE:g}] (a normalized image goes beyond it wherever it is much "
            "darker or brighter than the mean)",
            (low, high),
            "raw images in [0, 1], not normalized (pass rgb_input='raw', max_value=1.0)",
        )

    def apply(self, verdict: Verdict) -> bool:
        """Act on a verdict: raise a contradiction; settle; or count an unsettled batch (warning that its alignment
        terms are withheld) and raise at the ``CALLS``-th in a row. Returns whether the batch may train."""
        if verdict.outcome == "contradicts":
            raise ValueError(verdict.message)
        if verdict.outcome == "settles":
            self.calls_left = 0
            return True
        assert verdict.outcome == "unsettled", verdict.outcome
        if self.calls_left <= 1:
            # the last call: an error, which leaves the check unsettled (a caller that goes on is judged again)
            seen = ", ".join(f"[{a:.3g}, {b:.3g}]" for a, b in [*self.near_black, verdict.bounds or (0.0, 0.0)])
            raise ValueError(
                f"the first {CALLS} rgb batches all lie {verdict.message} (ranges {seen}): these look like "
                f"{verdict.hint}. As declared the teacher would see wrong inputs and the confidence would be wrong, "
                "so their alignment terms were withheld; if the declaration is right, start with batches that "
                "settle it (brighter ones)"
            )
        self.near_black.append(verdict.bounds or (float("nan"), float("nan")))
        self.calls_left -= 1
        low, high = self.near_black[-1]
        warnings.warn(
            f"hs(rgb): this rgb batch (values in [{low:.3g}, {high:.3g}]) lies {verdict.message}: it fits the "
            f"declaration and also {verdict.hint}. It does not settle the declared input, so its alignment terms "
            f"are withheld (loss 0) until a batch settles it; {self.calls_left} more such batches in a row are an "
            "error",
            stacklevel=6,  # the caller of hs(rgb): apply, observe, forward, Module._call_impl, _wrapped_call_impl
        )
        return False
