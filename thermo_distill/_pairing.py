"""Which blocks are taken (:func:`select_layers`), which teacher layer supervises which student layer, the widths
each must output, the projectors between them, and the pairing of their maps (project, upcast, resize) for the
loss."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["select_layers", "spaced_layers", "pair_layers", "LayerPairing"]


def select_layers(layers: Sequence[int] | None, depth: int, model_name: str) -> tuple[int, ...]:
    """Block indices (negative ones count from the end) as non-negative ones; None: every block."""
    if layers is None:
        return tuple(range(depth))
    if isinstance(layers, (int, str)) or not isinstance(layers, Sequence):
        raise TypeError(f"layers must be a sequence of block indices (e.g. [-1]) or None, got {layers!r}")
    if len(layers) == 0:
        raise ValueError("layers must not be empty (None means every block)")
    out = []
    for index in layers:
        if isinstance(index, bool) or not isinstance(index, int):
            raise TypeError(f"layer indices must be ints, got {index!r}")
        if not -depth <= index < depth:
            raise ValueError(
                f"layer index {index} is out of range for {model_name} with {depth} blocks: valid indices are "
                f"{-depth}..{depth - 1}"
            )
        out.append(index % depth)
    return tuple(out)


def spaced_layers(student_layers: Sequence[int], student_depth: int, teacher_depth: int) -> list[int]:
    """Teacher blocks at the same relative depth as the student blocks: block ``i`` of ``D_s`` (output at depth
    fraction ``(i + 1) / D_s``) maps to teacher block ``round((i + 1) * D_t / D_s) - 1``, so the last maps to the
    last and, for every block of a 12-block student and a 24-block teacher, the teacher blocks are 1, 3, ..., 23.

    Example:
        >>> spaced_layers(range(12), 12, 24)[:3], spaced_layers([11], 12, 24)
        ([1, 3, 5], [23])
    """
    for name, depth in (("student_depth", student_depth), ("teacher_depth", teacher_depth)):
        if isinstance(depth, bool) or not isinstance(depth, int) or depth <= 0:
            raise ValueError(f"{name} must be a positive int, got {depth!r}")
    out = []
    for index in student_layers:
        if not 0 <= index < student_depth:
            raise ValueError(f"student layer {index} is out of range 0..{student_depth - 1}")
        out.append(max(0, min(teacher_depth - 1, math.floor((index + 1) * teacher_depth / student_depth + 0.5) - 1)))
    return out


def pair_layers(
    student_layers: Sequence[int], student_depth: int, teacher_depth: int, teacher_layers: Any
) -> list[int]:
    """The teacher layer of each student layer: ``teacher_layers`` as given (one per student layer), else the same
    indices when the depths are equal, else :func:`spaced_layers`."""
    if teacher_layers is None:
        if teacher_depth == student_depth:
            return list(student_layers)
        return spaced_layers(student_layers, student_depth, teacher_depth)
    if isinstance(teacher_layers, (int, str)) or len(teacher_layers) != len(student_layers):
        raise ValueError(
            f"teacher_layers must give one teacher block per student layer ({len(student_layers)}), "
            f"got {teacher_layers!r}"
        )
    return list(teacher_layers)


def _widths(value: int | Sequence[int] | None, found: Sequence[int | None], count: int, name: str) -> list[int] | None:
    if value is None:
        return None if any(w is None for w in found) else [int(w) for w in found]  # type: ignore[arg-type]
    if isinstance(value, int) and not isinstance(value, bool):
        value = [value] * count
    if len(value) != count or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in value):
        raise ValueError(f"{name} must be a positive int or {count} positive ints (one per layer), got {value!r}")
    return list(value)


class LayerPairing:
    """The paired layers of student and teacher with the widths each layer must output (given, or read from the
    models with where they were read), checked against the maps at every call (a shape check, no data): a width read
    wrongly is an error naming the real widths, never a projector of the wrong shape.

    Args:
        student_tap, teacher_tap: the taps of the paired layers (their ``layers``, and the ``widths`` they read with
            their ``width_sources``, one per layer).
        student_width, teacher_width: the user's widths (an int or one per layer), or None.
    """

    def __init__(
        self,
        student_tap: Any,
        teacher_tap: Any,
        student_width: int | Sequence[int] | None = None,
        teacher_width: int | Sequence[int] | None = None,
    ) -> None:
        self.layers, self.teacher_layers = tuple(student_tap.layers), tuple(teacher_tap.layers)
        taps = {"student": student_tap, "teacher": teacher_tap}
        given = {"student": student_width, "teacher": teacher_width}
        self.expected = {r: _widths(given[r], taps[r].widths, len(self.layers), f"{r}_width") for r in taps}
        self.sources = {r: f"{r}_width" if given[r] is not None else taps[r].width_sources for r in taps}

    def projectors(self, projector: str | Sequence[nn.Module] | None, reference: Tensor | None) -> nn.ModuleList | None:
        """The modules mapping each student layer to its teacher's width: the user's, or for ``"auto"`` a trainable
        1x1 conv per layer whose widths differ (on ``reference``'s device and dtype), or None (widths equal)."""
        count = len(self.layers)
        if projector is not None and not isinstance(projector, str):
            modules = list(projector)
            if len(modules) != count or not all(isinstance(m, nn.Module) for m in modules):
                raise ValueError(f"projector must be 'auto', None or {count} nn.Modules (one per layer)")
            return nn.ModuleList(modules)
        if projector not in ("auto", None):
            raise ValueError(f"projector must be 'auto', None or a sequence of modules, got {projector!r}")
        s_widths, t_widths = self.expected["student"], self.expected["teacher"]
        if s_widths is None or t_widths is None:
            if projector is None:
                return None  # the channel counts are checked at every call
            missing = " and ".join(
                n for n, w in (("student_width", s_widths), ("teacher_width", t_widths)) if w is None
            )
            raise ValueError(
                f"cannot read the channel count of the {missing.replace('_width', '')} model (no embed_dim, "
                f"num_features or config.hidden_size); pass {missing}= so that projector='auto' can build its "
                "projectors now, or projector=None when the widths are equal"
            )
        if s_widths == t_widths:
            return None
        if projector is None:
            raise ValueError(
                f"student widths {s_widths} differ from teacher widths {t_widths}; use projector='auto' (trainable "
                "1x1 convs, student -> teacher width) or pass your own projector modules"
            )
        # Created where the student lives, in its dtype, so that the usual loop needs no extra .to().
        factory = {} if reference is None else {"device": reference.device, "dtype": reference.dtype}
        return nn.ModuleList(
            nn.Identity() if s == t else nn.Conv2d(s, t, kernel_size=1, **factory)
            for s, t in zip(s_widths, t_widths, strict=True)
        )

    def check_widths(self, role: str, maps: Sequence[Tensor]) -> None:
        """The channels of each layer against the widths the projectors were built for."""
        expected = self.expected[role]
        if expected is None:
            return
        found = [int(m.shape[1]) for m in maps]
        if found == list(expected):
            return
        index = next(i for i, (f, e) in enumerate(zip(found, expected, strict=True)) if f != e)
        sources = self.sources[role]
        source = sources if isinstance(sources, str) else (sources[index] or "?")
        blocks = self.layers if role == "student" else self.teacher_layers
        raise ValueError(
            f"layer {index} ({role} block {blocks[index]}) outputs {found[index]} channels, but the wrapper was built "
            f"for {expected[index]} (read from {source}); the {role}'s layers output widths {tuple(found)}: pass "
            f"{role}_width={tuple(found)} (or the right {role}_options={{'blocks': ...}})"
        )

    def pair(
        self, student: Sequence[Tensor], teacher: Sequence[Tensor], projectors: nn.ModuleList | None
    ) -> tuple[list[Tensor], list[Tensor]]:
        """Each student map projected to its teacher's width, each teacher map in float32 at least and resized
        (bilinear; antialiased when it shrinks) to its student's grid: the pairs the loss compares."""
        pairs_s, pairs_t = [], []
        for index, (s, t) in enumerate(zip(student, teacher, strict=True)):
            if projectors is not None:
                s = projectors[index](s)
            if s.shape[1] != t.shape[1]:
                raise ValueError(
                    f"layer {index} (student block {self.layers[index]}, teacher block {self.teacher_layers[index]}): "
                    f"student maps have {s.shape[1]} channels and teacher maps {t.shape[1]}; use projector='auto' "
                    "with student_width/teacher_width, or your own projectors"
                )
            if not t.dtype.is_floating_point or t.element_size() < 4:  # a bf16/fp16 teacher: float32 from here on
                t = t.float()
            if s.shape[-2:] != t.shape[-2:]:
                with torch.no_grad():
                    shrink = t.shape[-2] > s.shape[-2] or t.shape[-1] > s.shape[-1]
                    t = F.interpolate(
                        t, size=tuple(s.shape[-2:]), mode="bilinear", align_corners=False, antialias=shrink
                    )
            pairs_s.append(s)
            pairs_t.append(t)
        return pairs_s, pairs_t
