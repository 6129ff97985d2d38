"""Verification: the brightness-contrast confidence of the RGB image (paper Eq. 8-11)."""

from __future__ import annotations

from torch import Tensor, nn

from . import functional as F
from ._checks import CONTRAST_NORMS, check_choice, check_max_value

__all__ = ["LuminanceConfidence"]


class LuminanceConfidence(nn.Module):
    """Scores RGB image quality in [0, 1]: ``(mean(Y) + std(Y) / 0.5) / 2`` on the BT.709 luminance, paper Eq. 8-11.

    See :func:`thermo_distill.functional.luminance_confidence` for ``contrast_norm``.

    Args:
        max_value: white level of the input (255 for 8-bit images, 1.0 for [0, 1] images).
        contrast_norm: ``"max"`` | ``"batch"`` | ``"none"``.

    Shape:
        - rgb: :math:`(B, 3, H, W)` raw intensities (not mean/std normalized).
        - output: :math:`(B,)`.

    Example:
        >>> LuminanceConfidence()(torch.zeros(2, 3, 8, 8))
        tensor([0., 0.])
    """

    def __init__(self, max_value: float = 255.0, contrast_norm: str = "max") -> None:
        super().__init__()
        check_choice(contrast_norm, CONTRAST_NORMS, "contrast_norm")
        check_max_value(max_value)
        self.max_value, self.contrast_norm = float(max_value), contrast_norm

    def forward(self, rgb: Tensor) -> Tensor:
        return F.luminance_confidence(rgb, max_value=self.max_value, contrast_norm=self.contrast_norm)

    def extra_repr(self) -> str:
        return f"max_value={self.max_value}, contrast_norm={self.contrast_norm!r}"
