"""The teacher's input, as declared: what ``rgb`` is (raw in ``[0, max_value]``, or normalized beforehand), the
statistics the teacher was trained with, and the two images built from it: the teacher's normalized input and the
unnormalized image the confidence is scored on. Nothing here looks at the data (see ``_range_check`` for that)."""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor

from ._checks import check_max_value

__all__ = ["IMAGENET_MEAN", "IMAGENET_STD", "TeacherInput"]

# What Meta's DINOv3 (LVD-1689M) and DINOv2 ViTs were trained with, per channel (R, G, B) of images in [0, 1].
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
_NORMALIZATIONS = {"imagenet": (IMAGENET_MEAN, IMAGENET_STD)}
RGB_INPUTS = ("raw", "normalized")

Statistics = tuple[tuple[float, ...], tuple[float, ...]]


def _channel_stats(value: Any, name: str) -> tuple[float, float, float]:
    try:
        stats = tuple(float(v) for v in torch.as_tensor(value, dtype=torch.float64).flatten().tolist())
    except (TypeError, ValueError, RuntimeError):
        stats = ()
    if len(stats) != 3 or not all(math.isfinite(v) for v in stats):
        raise ValueError(f"{name} must be 3 finite numbers (R, G, B), got {value!r}")
    return stats  # type: ignore[return-value]


def _normalization(value: Any) -> Statistics | None:
    """``teacher_normalization`` as (mean, std) of images in [0, 1], or None (the teacher gets ``rgb`` as it is)."""
    if value is None or value == "none":
        return None
    if isinstance(value, str):
        if value not in _NORMALIZATIONS:
            raise ValueError(
                f"teacher_normalization must be one of {sorted(_NORMALIZATIONS)}, 'none'/None or a (mean, std) pair "
                f"of images in [0, 1], got {value!r}"
            )
        return _NORMALIZATIONS[value]
    if not isinstance(value, Sequence) or len(value) != 2:
        raise ValueError(f"teacher_normalization must be a name, None or a (mean, std) pair, got {value!r}")
    mean = _channel_stats(value[0], "teacher_normalization mean")
    std = _channel_stats(value[1], "teacher_normalization std")
    if not all(v > 0 for v in std):
        raise ValueError(f"teacher_normalization std must be positive, got {std}")
    if max(*mean, *std) > 1.5:
        raise ValueError(
            f"teacher_normalization statistics are those of images in [0, 1] (ImageNet: mean {IMAGENET_MEAN}, std "
            f"{IMAGENET_STD}), got mean {mean} and std {std}, which look like 0..255 units: divide them by 255 (the "
            "wrapper divides rgb by max_value first)"
        )
    return mean, std


def _suggestion(mean: tuple[float, ...], std: tuple[float, ...]) -> str:
    if all(abs(a - b) < 1e-4 for a, b in zip((*mean, *std), (*IMAGENET_MEAN, *IMAGENET_STD), strict=True)):
        return "'imagenet'"
    return f"({tuple(round(v, 6) for v in mean)}, {tuple(round(v, 6) for v in std)})"


class TeacherInput:
    """The declared teacher input: ``rgb_input`` (``"raw"`` or ``"normalized"``), ``max_value`` (the raw white
    level), ``normalization`` (the ``teacher_normalization`` as given: a name or its (mean, std)) and ``statistics``
    (its (mean, std) of images in [0, 1], or None). See :meth:`from_arguments` for the wrapper's arguments."""

    def __init__(self, rgb_input: str, max_value: float, normalization: Any, statistics: Statistics | None) -> None:
        self.rgb_input, self.max_value = rgb_input, float(max_value)
        self.normalization, self.statistics = normalization, statistics
        # Python floats (exact in float64 too), made into tensors once per device and dtype; not pickled.
        self._cache: dict[tuple[torch.device, torch.dtype], tuple[Tensor, Tensor]] = {}

    @classmethod
    def from_arguments(
        cls, teacher_normalization: Any, rgb_input: str, mean: Any, std: Any, max_value: float
    ) -> TeacherInput:
        """The declaration of ``HierarchicalSupervision``'s arguments, validated. The deprecated
        ``teacher_input_mean/std`` (statistics in raw units of an ``rgb`` normalized beforehand) become
        ``rgb_input="normalized"`` with their statistics in [0, 1] units, with a ``FutureWarning`` saying what to
        write instead (attributed to the wrapper's caller)."""
        if rgb_input not in RGB_INPUTS:
            raise ValueError(f"rgb_input must be one of {list(RGB_INPUTS)}, got {rgb_input!r}")
        check_max_value(max_value)
        if mean is None and std is None:
            stats = _normalization(teacher_normalization)
            if rgb_input == "normalized" and stats is None:
                raise ValueError(
                    "rgb_input='normalized' needs the statistics rgb was normalized with: pass "
                    "teacher_normalization='imagenet' or a (mean, std) pair of images in [0, 1]"
                )
            named = teacher_normalization if isinstance(teacher_normalization, str) else stats
            return cls(rgb_input, max_value, named, stats)
        if teacher_normalization != "imagenet" or rgb_input != "raw":
            raise ValueError(
                "teacher_input_mean/teacher_input_std (deprecated) cannot be combined with teacher_normalization or "
                "rgb_input; write rgb_input='normalized', teacher_normalization=(mean, std) of images in [0, 1]"
            )
        raw_mean = _channel_stats(mean, "teacher_input_mean") if mean is not None else (0.0,) * 3
        raw_std = _channel_stats(std, "teacher_input_std") if std is not None else (1.0,) * 3
        if not all(v > 0 for v in raw_std):
            raise ValueError(f"teacher_input_std must be positive, got {std!r}")
        unit_mean = tuple(v / max_value for v in raw_mean)
        unit_std = tuple(v / max_value for v in raw_std)
        warnings.warn(
            "teacher_input_mean/teacher_input_std are deprecated: for an rgb normalized beforehand write "
            f"rgb_input='normalized', teacher_normalization={_suggestion(unit_mean, unit_std)} (statistics of "
            "images in [0, 1]; max_value is then not needed); or pass the raw image with max_value= and let the "
            "wrapper normalize it (the default, teacher_normalization='imagenet')",
            FutureWarning,
            stacklevel=3,
        )
        if max(*raw_mean, *raw_std) <= 1 and max_value > 1:
            warnings.warn(
                f"teacher_input_mean/std look like statistics of images in [0, 1], but max_value={max_value}: the "
                "undone image would be scored as nearly black (confidence ~0). Pass max_value=1.0 if the raw "
                "images are in [0, 1]",
                stacklevel=3,
            )
        return cls("normalized", max_value, (unit_mean, unit_std), (unit_mean, unit_std))

    @property
    def confidence_white(self) -> float:
        """The white level of :meth:`unnormalized`'s image: ``max_value`` for raw input, 1 for undone normalization."""
        return self.max_value if self.rgb_input == "raw" else 1.0

    def statistics_on(self, device: torch.device, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
        """``statistics`` as (1, 3, 1, 1) tensors on ``device`` in ``dtype`` (made once, then cached)."""
        key = (device, dtype)
        found = self._cache.get(key)
        if found is None:
            assert self.statistics is not None
            mean, std = (torch.tensor(v, dtype=dtype, device=device).view(1, 3, 1, 1) for v in self.statistics)
            found = self._cache[key] = (mean, std)
        return found

    def for_teacher(self, rgb: Tensor, target: torch.dtype | None) -> Tensor:
        """``(rgb / max_value - mean) / std`` for raw input with statistics, else ``rgb``; then in ``target``."""
        x = rgb
        if self.rgb_input == "raw" and self.statistics is not None:
            if rgb.ndim != 4 or rgb.shape[1] != 3:
                raise ValueError(
                    f"rgb must be (B, 3, H, W) for the teacher's normalization (3 channel statistics), got "
                    f"{tuple(rgb.shape)}; pass teacher_normalization=None for other inputs"
                )
            # float32 arithmetic (float64 for a float64 image or teacher), then the teacher's dtype
            dtype = torch.float64 if torch.float64 in (rgb.dtype, target) else torch.float32
            mean, std = self.statistics_on(rgb.device, dtype)
            x = (rgb.to(dtype) / self.max_value - mean) / std
        if target is not None and x.dtype != target:
            x = x.to(target)
        elif not x.is_floating_point():
            x = x.float()
        return x

    def unnormalized(self, rgb: Tensor) -> Tensor:
        """The image the confidence is computed on: ``rgb`` (raw, in ``[0, max_value]``) or ``rgb * std + mean``
        (normalized input, in [0, 1]); detached."""
        if rgb.shape[1] != 3:
            raise ValueError(
                f"rgb has {rgb.shape[1]} channels; the luminance confidence needs 3 (R, G, B). Pass confidence= "
                "or verification=None"
            )
        if self.rgb_input == "raw":
            return rgb.detach()
        raw = rgb.detach()
        raw = raw.double() if raw.dtype == torch.float64 else raw.float()
        mean, std = self.statistics_on(raw.device, raw.dtype)
        return raw * std + mean

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_cache": {}}  # device tensors: made again where the copy runs
