"""The capture of both encoders for one wrapper: a student tap and a teacher tap, the one-wrapper-per-student rule,
their release when the wrapper is dropped, their re-creation on a pickled or copied wrapper, and where the
student's maps come from (the hooks' captures, or maps the user passes)."""

from __future__ import annotations

import weakref
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from torch import Tensor, nn

from ._conversion import GridError
from ._discovery import EncoderLayout, declare, discover, option_hint
from ._pairing import pair_layers
from ._runtime import compiled_before
from .features import FeatureTap, live_taps

__all__ = ["PairTaps", "TAP_OPTIONS"]

TAP_OPTIONS = ("blocks", "prefix_tokens", "patch_size", "max_pending", "layout", "strides", "encoder_layout")
# The student taps of live wrappers: a second wrapper on one of their students is refused (both would capture
# every forward). Weak: a tap dropped with its wrapper leaves the set.
_WRAPPER_TAPS: weakref.WeakSet[FeatureTap] = weakref.WeakSet()


def _release(*taps: FeatureTap) -> None:
    for tap in taps:
        tap.remove()


def _options(role: str, options: Mapping[str, Any] | None) -> dict[str, Any]:
    options = dict(options or {})
    unknown = sorted(set(options) - set(TAP_OPTIONS))
    if unknown:
        raise ValueError(f"{role}_options accepts {list(TAP_OPTIONS)}, got unknown key(s) {unknown}")
    return {**options, "options_name": f"{role}_options"}


def _prefixed(role: str, make: Callable[[], Any]) -> Any:
    """``make()`` with its argument errors prefixed by the encoder they are about."""
    try:
        return make()
    except (ValueError, TypeError) as error:
        raise type(error)(f"{role}: {error}") from None


class PairTaps:
    """The student tap (hooks on every forward with grad, or none with ``capture=False``) and the teacher tap (which
    captures only inside :meth:`teacher_maps`) of one wrapper.

    ``teacher_layers`` default to the student's indices when the depths are equal, else to the same relative depth
    (:func:`~thermo_distill.supervision.spaced_layers`). Pickled or copied, the taps are dropped and made anew on the
    restored student and teacher (their hooks in the pickled models became inert); a wrapper dropped without
    ``remove()`` takes its hooks off.
    """

    def __init__(
        self,
        student: nn.Module,
        teacher: nn.Module,
        *,
        layers: Sequence[int] | None,
        teacher_layers: Sequence[int] | None,
        token_norm: bool,
        student_options: Mapping[str, Any] | None,
        teacher_options: Mapping[str, Any] | None,
        capture: bool,
    ) -> None:
        if any(tap in _WRAPPER_TAPS for tap in live_taps(student)):
            raise RuntimeError(
                f"{type(student).__name__} already has a HierarchicalSupervision attached (its hooks would capture "
                "every forward for both wrappers); call remove() on the first wrapper (or use it as a context "
                "manager) before creating another on the same student"
            )
        options = {"student": _options("student", student_options), "teacher": _options("teacher", teacher_options)}
        self.student, self.teacher, self.capture = student, teacher, capture
        student_kwargs = dict(layers=layers, norm=token_norm, grad_only=True, **options["student"])
        student_tap = _prefixed("student", lambda: FeatureTap(student, attach=capture, **student_kwargs))
        try:
            # the teacher's layout is found once: its depth pairs the layers, and the tap takes it as declared
            teacher_layout = _prefixed("teacher", lambda: self._teacher_layout(options["teacher"]))
            paired = pair_layers(student_tap.layers, student_tap.depth, len(teacher_layout.widths), teacher_layers)
            teacher_kwargs = dict(layers=paired, norm=token_norm, enabled=False, **options["teacher"])
            found = {k: v for k, v in teacher_kwargs.items() if k not in TAP_OPTIONS or k == "max_pending"}
            teacher_tap = _prefixed("teacher", lambda: FeatureTap(teacher, **found, encoder_layout=teacher_layout))
        except BaseException:
            student_tap.remove()
            raise
        self._kwargs = (student_kwargs, teacher_kwargs)
        self._attach(student_tap, teacher_tap)

    def _teacher_layout(self, options: dict[str, Any]) -> EncoderLayout:
        single = {k: options.get(k) for k in ("blocks", "prefix_tokens", "patch_size", "layout", "strides")}
        declared = declare(options.get("encoder_layout"), **single)
        return discover(self.teacher, declared, option_hint(options["options_name"]))[0]

    def _attach(self, student_tap: FeatureTap, teacher_tap: FeatureTap) -> None:
        self.student_tap, self.teacher_tap = student_tap, teacher_tap
        _WRAPPER_TAPS.add(student_tap)
        weakref.finalize(self, _release, student_tap, teacher_tap).atexit = False

    @property
    def removed(self) -> bool:
        return self.teacher_tap.removed

    def remove(self) -> None:
        _release(self.student_tap, self.teacher_tap)

    # Pickling / deepcopy: the taps (hooks + captures) are dropped and made anew on the restored student/teacher.
    def __getstate__(self) -> dict:
        state = {k: v for k, v in self.__dict__.items() if k not in ("student_tap", "teacher_tap")}
        return {**state, "attached": not self.removed}

    def __setstate__(self, state: dict) -> None:
        attached = state.pop("attached", True)
        self.__dict__.update(state)
        student_kwargs, teacher_kwargs = self._kwargs
        student_tap = FeatureTap(self.student, attach=self.capture and attached, **student_kwargs)
        teacher_tap = FeatureTap(self.teacher, attach=attached, **teacher_kwargs)
        self._attach(student_tap, teacher_tap)

    # ---------------------------------------------------------------------------------------------------------------
    @property
    def pending(self) -> int:
        return self.student_tap.pending

    def teacher_maps(self, run: Callable[[], Any]) -> list[Tensor]:
        """The teacher tap's maps of ``run()`` (the teacher's forward)."""
        with self.teacher_tap.capturing():
            run()
        return self.teacher_tap.pop()

    def given_teacher_maps(
        self, teacher_maps: Sequence[Any], rgb: Tensor, batch: int, maps_layout: str | None = None
    ) -> list[Tensor]:
        """Teacher maps the user computed (``hs(rgb, teacher_maps=...)``) converted by the teacher tap, on the grid of
        ``rgb``'s size (the teacher's input size; 4-D ones in ``maps_layout``, NCHW by default), detached; their dtype
        and batch checked."""
        if isinstance(teacher_maps, Tensor) or not isinstance(teacher_maps, Sequence):
            raise TypeError(
                f"teacher_maps must be a sequence of tensors, one per entry of hs.teacher_layers "
                f"{list(self.teacher_tap.layers)}, got {type(teacher_maps).__name__}"
            )
        for index, value in enumerate(teacher_maps):
            tensors = value if isinstance(value, (list, tuple)) else [value]
            for t in tensors:
                if isinstance(t, Tensor) and not t.is_floating_point():
                    raise ValueError(
                        f"teacher_maps[{index}] has dtype {t.dtype}; teacher maps must be floating point (the "
                        "teacher's block outputs or features, e.g. torch.float32 or torch.bfloat16)"
                    )
        try:
            maps = self.teacher_tap.maps_from(teacher_maps, image_size=tuple(rgb.shape[-2:]), layout=maps_layout)
        except (ValueError, TypeError) as error:
            raise type(error)(f"teacher_maps: {error}") from None
        for index, m in enumerate(maps):
            if m.shape[0] != batch:
                raise ValueError(
                    f"teacher_maps[{index}] has batch {m.shape[0]} but rgb and the student maps have batch {batch}; "
                    "pass the teacher's outputs on exactly these RGB images, in the same order"
                )
        return [m.detach() for m in maps]

    def student_maps(
        self, student_maps: Sequence[Any] | None, student_size: Any, rgb: Any, maps_layout: str | None = None
    ) -> list[Tensor]:
        """The student's maps: from ``student_maps`` (explicit path; 4-D ones in ``maps_layout``, NCHW by default)
        or the hooks' captures (released here)."""
        tap, pending = self.student_tap, self.student_tap.pending
        if student_maps is not None:
            if pending:
                tap.clear()
                raise ValueError(
                    f"hs(rgb, student_maps=...) got maps while the student hooks also captured {pending} forward(s) "
                    "since the last call; build the wrapper with capture=False for the explicit path (or leave out "
                    "student_maps= to use the captures)"
                )
            from_rgb = student_size is None and isinstance(rgb, Tensor) and rgb.ndim == 4
            if from_rgb:
                student_size = tuple(rgb.shape[-2:])
            try:
                return tap.maps_from(student_maps, image_size=student_size, layout=maps_layout)
            except (ValueError, TypeError) as error:
                if from_rgb and isinstance(error, GridError):
                    # the grid came from rgb's size, which is the student's only when both images have one size
                    raise ValueError(
                        f"student_maps: the tokens do not fit the grid of rgb's size {student_size[0]}x"
                        f"{student_size[1]}, which was used because student_size= was not given: if the student's "
                        "(thermal) image has another size than the RGB one, pass it, hs(rgb, student_maps=..., "
                        f"student_size=(H, W)). Otherwise: {error}"
                    ) from None
                raise type(error)(f"student_maps: {error}") from None
        if not self.capture:
            raise RuntimeError(
                "this HierarchicalSupervision was built with capture=False (no student hooks): pass the student's "
                "maps, hs(rgb, student_maps=[...]), one per entry of hs.layers"
            )
        try:
            return tap.pop()
        except RuntimeError as error:
            if pending == 0:
                hint = ""
                if compiled_before():
                    hint = (
                        ". torch.compile has compiled code in this process: a model compiled and run before this "
                        "wrapper was created keeps its compiled graph, which has no hooks (torch does not guard "
                        "module hooks). Create the wrapper before the first call of the compiled model, or call "
                        "torch.compiler.reset() once after creating it, or pass the maps: hs(rgb, student_maps=...)"
                    )
                raise RuntimeError(
                    "no student forward was captured since the last hs(...) call: run the student (your model) on "
                    "the thermal batch with grad enabled before hs(rgb); forwards under torch.no_grad() or "
                    f"inference_mode are not captured{hint}"
                ) from error
            raise
