"""The frozen teacher: no gradients, eval mode on every forward, ``torch.no_grad()``, an optional dtype of its own;
what the wrapper's ``.to()``/``.cuda()``/``.half()`` do to it (timm ``DistillationTeacher``'s job); which image
sizes its patch embedding accepts (said before it runs); and giving back what the wrapper changed on ``remove()``."""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor, nn

__all__ = ["FrozenTeacher"]


def _nearest_multiples(size: int, step: int) -> tuple[int, ...]:
    """The multiples of ``step`` just below and above ``size`` (the one below left out when it is 0)."""
    below, above = size // step * step, -(-size // step) * step
    return tuple(v for v in (below, above) if v > 0)


class FrozenTeacher:
    """Freezes ``module`` (``requires_grad_(False)``, eval mode) and casts it to ``dtype`` once (None: its own).

    It is run under ``torch.no_grad()`` (not ``inference_mode``, whose tensors the loss could not save for
    backward), in eval mode whatever the caller's ``train()`` did. Not an ``nn.Module``: the wrapper keeps the teacher
    out of its ``state_dict()`` and ``parameters()``. What freezing changed (each parameter's ``requires_grad``, each
    module's train/eval mode, the dtype of each floating tensor when ``dtype`` cast them) is recorded by name and
    given back by :meth:`release` (the wrapper's ``remove()``).
    """

    def __init__(self, module: nn.Module, dtype: torch.dtype | None) -> None:
        if dtype is not None and not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
            raise ValueError(
                f"teacher_dtype must be a floating torch.dtype (e.g. torch.bfloat16) or None, got {dtype!r}"
            )
        self.module, self.dtype = module, dtype
        # as the user gave it (names, not objects: the records survive pickling and casts)
        self.given: dict[str, Any] | None = {
            "requires_grad": {name: p.requires_grad for name, p in module.named_parameters()},
            "training": {name: m.training for name, m in module.named_modules()},
            "dtypes": {name: t.dtype for name, t in self._floating(module)} if dtype is not None else {},
        }
        module.requires_grad_(False)
        module.eval()
        if dtype is not None:
            module.to(dtype)

    @staticmethod
    def _floating(module: nn.Module) -> list[tuple[str, Tensor]]:
        tensors = [*module.named_parameters(), *module.named_buffers()]
        return [(name, t) for name, t in tensors if t.is_floating_point()]

    def input_dtype(self) -> torch.dtype | None:
        """The dtype the teacher's input is given in: ``dtype``, else that of its first floating parameter."""
        if self.dtype is not None:
            return self.dtype
        return next((p.dtype for p in self.module.parameters() if p.is_floating_point()), None)

    def check_size(self, size: tuple[int, int]) -> None:
        """Refuse an image size the teacher's patch embedding refuses, before it runs, saying which sizes it takes.

        Read from a timm ``PatchEmbed`` (``strict_img_size``: exactly ``img_size``; else, without
        ``dynamic_img_pad``: multiples of ``patch_size``); other teachers are not checked here."""
        embed = getattr(self.module, "patch_embed", None)
        if embed is None or not hasattr(embed, "strict_img_size") or not hasattr(embed, "patch_size"):
            return
        height, width = size
        if getattr(embed, "strict_img_size", False):
            wanted = tuple(embed.img_size)
            if (height, width) != wanted:
                raise ValueError(
                    f"the teacher ({type(self.module).__name__}) takes images of exactly {wanted[0]}x{wanted[1]} "
                    f"(its patch_embed.strict_img_size), got rgb of {height}x{width}: resize the RGB for the teacher, "
                    f"e.g. rgb = torch.nn.functional.interpolate(rgb, size={wanted}, mode='bilinear', "
                    "antialias=True); the thermal image may keep its size (teacher maps are resized to the student "
                    "grid), or build the teacher with dynamic_img_size=True"
                )
            return
        if getattr(embed, "dynamic_img_pad", False):
            return
        ph, pw = (int(v) for v in embed.patch_size)
        if height % ph == 0 and width % pw == 0:
            return
        heights, widths = _nearest_multiples(height, ph), _nearest_multiples(width, pw)
        raise ValueError(
            f"the teacher ({type(self.module).__name__}, patch {ph}x{pw}) takes images whose height is a multiple "
            f"of {ph} and width a multiple of {pw}, got rgb of {height}x{width} (e.g. a /14 student's size): resize "
            f"the RGB for the teacher to one it takes (height {' or '.join(map(str, heights))}, width "
            f"{' or '.join(map(str, widths))}), e.g. rgb = torch.nn.functional.interpolate(rgb, "
            f"size=({heights[-1]}, {widths[-1]}), mode='bilinear', antialias=True); the thermal image may keep its "
            "size (teacher maps are resized to the student grid), or build the teacher with dynamic_img_pad=True"
        )

    def run(self, x: Tensor) -> Any:
        """``module(x)`` in eval mode under ``torch.no_grad()``."""
        self.module.eval()
        with torch.no_grad():
            return self.module(x)

    def apply(self, fn: Callable) -> None:
        """What ``nn.Module._apply`` does to the wrapper (device moves, casts) done to the teacher; ``dtype``, when
        given, stays."""
        self.module._apply(fn)
        if self.dtype is not None and not self.released:
            self.module.to(self.dtype)

    @property
    def released(self) -> bool:
        """Whether :meth:`release` gave the teacher back (the wrapper's ``train()``/``.to()`` then leave it be)."""
        return self.__dict__.get("released_", False)

    def release(self) -> None:
        """Give the teacher back as it was given, once: each parameter's ``requires_grad``, each module's train/eval
        mode, and, when ``dtype`` cast it, each floating tensor's dtype (a ``UserWarning`` when that cast was to a
        narrower dtype: the values are then the rounded ones). Device moves (``hs.to(...)``) stay. A wrapper
        pickled before these records existed gives nothing back."""
        given = self.__dict__.get("given")
        self.released_ = True
        if given is None:
            return
        self.given = None
        module = self.module
        flags = given["requires_grad"]
        for name, p in module.named_parameters():
            p.requires_grad_(flags.get(name, p.requires_grad))
        modes = given["training"]
        for name, m in module.named_modules():
            m.training = modes.get(name, m.training)
        narrowed = set()
        with torch.no_grad():
            for name, t in self._floating(module):
                original = given["dtypes"].get(name)
                if original is None or t.dtype == original:
                    continue
                if torch.finfo(t.dtype).bits <= torch.finfo(original).bits:  # fp32 -> bf16, fp16 <-> bf16: rounded
                    narrowed.add((original, t.dtype))
                t.data = t.data.to(original)
        if narrowed:
            casts = ", ".join(sorted(f"{a} -> {b}" for a, b in narrowed))
            warnings.warn(
                f"hs.remove() gave the teacher its dtype back, but teacher_dtype cast it narrower ({casts}): its "
                "weights now hold the rounded values; load its weights again if you train or evaluate it further",
                stacklevel=3,
            )
