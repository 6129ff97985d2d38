"""Verification: the brightness-contrast confidence of the RGB image (paper Eq. 8-11), as a function
(:func:`luminance_confidence`, also ``thermo_distill.functional.luminance_confidence``) and a module."""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from ._checks import CONTRAST_NORMS, check_choice, check_max_value
from ._distributed import WORLD, check_group, global_extremum
from ._numerics import full_precision, safe_divide

__all__ = ["LuminanceConfidence", "luminance_confidence"]

# Luminance weights of ITU-R BT.709 (paper Eq. 8).
_LUMA = (0.2126, 0.7152, 0.0722)
# Largest population standard deviation of values in [0, 1] (half the pixels 0, half 1): C_CT / 0.5 lies in [0, 1].
_MAX_STD_UNIT_INTERVAL = 0.5
# luminance_confidence: an integer image (uint8, 16-bit counts) cannot be in [0, 1]; a white level below this for an
# integer dtype is a configuration error (judged from the dtype, never from the values).
_MIN_INTEGER_WHITE = 2.0


def luminance_confidence(
    rgb: Tensor, *, max_value: float = 255.0, contrast_norm: str = "max", group: Any = WORLD
) -> Tensor:
    r"""Brightness-contrast confidence of RGB images, paper Eq. 8-11, in [0, 1].

    ``Y = 0.2126 R + 0.7152 G + 0.0722 B`` on ``rgb / max_value``; ``C_BT = mean(Y)``; ``C_CT = std(Y)``
    (population); ``C = (C_BT + C_CT) / 2``. The paper normalizes ``C_CT`` "into [0, 1]" without saying how:

    - ``"max"`` (default): divide by 0.5, the largest standard deviation values in [0, 1] can have; per image, so an
      image's confidence does not depend on the rest of its batch;
    - ``"batch"``: min-max over the batch (a batch whose contrasts are all equal, e.g. B = 1, maps them to 0).
      Under an initialized process group the batch is the *global* one (every rank's images): the min and max are
      all-reduced over ``group``, so a rank's confidences are those one process would give on the whole batch
      (gradients, for an ``rgb`` that requires them, reach the rank holding the extremum). Every rank of the group
      must then call it (as every rank runs the training step); ``group=None`` scores this process's batch alone;
        - ``"none"``: the raw standard deviation (in [0, 0.5]).

    A black image gives 0, a white one 0.5, a half-black half-white one 0.75.

    The values are never inspected (no host synchronization, and no batch can stop a training run): values outside
    ``[0, max_value]``, such as the overshoot of a bicubic or antialiased resize (slightly below 0 or above 255),
    are clipped to it, and a dark batch simply scores low. Misuse is judged from the configuration only: an integer
    dtype with ``max_value < 2`` is refused. Images in [0, 1] scored with ``max_value=255`` come out as ~0.002 (the
    distillation then is as good as off): pass the white level of your data. ``HierarchicalSupervision`` checks the
    range of its first batches against the declared one.

    Args:
        rgb: images with values in ``[0, max_value]`` (not mean/std normalized); integer dtypes are accepted.
        max_value: the white level (255 for 8-bit images, 1 for images already in [0, 1]).
        contrast_norm: ``"max"`` | ``"batch"`` | ``"none"``.
        group: what ``"batch"`` spans: ``"world"`` (default: the default process group when one is initialized,
            else this batch), a ``torch.distributed.ProcessGroup``, or ``None`` (this process's batch alone).

    Shape:
        - rgb: :math:`(B, 3, H, W)`.
        - output: :math:`(B,)`, float32 (float64 for float64 input).

    Example:
        >>> black, white = torch.zeros(1, 3, 4, 4), torch.full((1, 3, 4, 4), 255.0)
        >>> luminance_confidence(torch.cat([black, white]))
        tensor([0.0000, 0.5000])
    """
    if not isinstance(rgb, Tensor):
        raise ValueError(f"rgb must be a torch.Tensor, got {type(rgb).__name__}")
    if rgb.dtype == torch.bool or rgb.is_complex():
        raise ValueError(f"rgb must have a real floating point or integer dtype, got {rgb.dtype}")
    if rgb.ndim != 4 or rgb.shape[1] != 3:
        raise ValueError(f"rgb must have shape (B, 3, H, W), got {tuple(rgb.shape)}")
    check_max_value(max_value)
    check_choice(contrast_norm, CONTRAST_NORMS, "contrast_norm")
    check_group(group)
    if rgb.numel() == 0:
        raise ValueError(f"rgb must be non-empty, got shape {tuple(rgb.shape)}")
    if not rgb.is_floating_point() and max_value < _MIN_INTEGER_WHITE:
        raise ValueError(
            f"rgb has the integer dtype {rgb.dtype}, whose images are not in [0, 1], but max_value={max_value}; pass "
            "the white level of the data (255 for uint8 images)"
        )
    dtype = torch.float64 if rgb.dtype == torch.float64 else torch.float32
    with full_precision(rgb):
        unit = (rgb.to(dtype) / max_value).clamp(0.0, 1.0)  # resize overshoot: clipped (NaN stays NaN)
        weights = torch.tensor(_LUMA, dtype=dtype, device=rgb.device).view(1, 3, 1, 1)
        luminance = (unit * weights).sum(dim=1).flatten(1)  # (B, HW)
        brightness = luminance.mean(dim=1)
        variance = (luminance - brightness[:, None]).square().mean(dim=1)
        positive = variance > 0
        contrast = torch.where(positive, torch.where(positive, variance, 1.0).sqrt(), 0.0)
        if contrast_norm == "max":
            contrast = contrast / _MAX_STD_UNIT_INTERVAL
        elif contrast_norm == "batch":
            # over the global batch under a process group: per rank, the min-max would depend on the split
            low_c = global_extremum(contrast, largest=False, group=group)
            high_c = global_extremum(contrast, largest=True, group=group)
            contrast = safe_divide(contrast - low_c, high_c - low_c)
        return ((brightness + contrast) / 2).clamp(0.0, 1.0)  # [0, 1] also after rounding


class LuminanceConfidence(nn.Module):
    """Scores RGB image quality in [0, 1]: ``(mean(Y) + std(Y) / 0.5) / 2`` on the BT.709 luminance, paper Eq. 8-11.

    See :func:`thermo_distill.functional.luminance_confidence` for ``contrast_norm``.

    Args:
        max_value: white level of the input (255 for 8-bit images, 1.0 for [0, 1] images).
        contrast_norm: ``"max"`` | ``"batch"`` | ``"none"``.
        group: what ``"batch"`` spans under a process group (``"world"``, a ``ProcessGroup`` or ``None``), as
            :func:`luminance_confidence`'s.

    Shape:
        - rgb: :math:`(B, 3, H, W)` raw intensities (not mean/std normalized).
        - output: :math:`(B,)`.

    Example:
        >>> LuminanceConfidence()(torch.zeros(2, 3, 8, 8))
        tensor([0., 0.])
    """

    def __init__(self, max_value: float = 255.0, contrast_norm: str = "max", *, group: Any = WORLD) -> None:
        super().__init__()
        check_choice(contrast_norm, CONTRAST_NORMS, "contrast_norm")
        check_max_value(max_value)
        check_group(group)
        self.max_value, self.contrast_norm, self.group = float(max_value), contrast_norm, group

    def forward(self, rgb: Tensor) -> Tensor:
        # modules pickled before ``group`` existed: the default
        group = self.__dict__.get("group", WORLD)
        return luminance_confidence(rgb, max_value=self.max_value, contrast_norm=self.contrast_norm, group=group)

    def extra_repr(self) -> str:
        return f"max_value={self.max_value}, contrast_norm={self.contrast_norm!r}"
