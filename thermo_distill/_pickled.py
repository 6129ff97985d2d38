"""Wrappers pickled by thermo_distill before the split into components (fc1e028 and earlier): their state, made
into the components' (the taps are re-created on the restored student and teacher, as for a new pickle)."""

from __future__ import annotations

from typing import Any

from ._pairing import LayerPairing
from ._range_check import RangeCheck
from ._taps import PairTaps
from ._teacher import FrozenTeacher
from ._teacher_input import TeacherInput

__all__ = ["components_of_fc1e028_state"]


def components_of_fc1e028_state(state: dict[str, Any]) -> dict[str, Any]:
    """The state of a wrapper of today for the ``__dict__`` of a wrapper pickled by the code before the split."""
    state = dict(state)
    student, teacher = state.pop("_student"), state.pop("_teacher")
    student_kwargs, teacher_kwargs = state.pop("_tap_kwargs")
    attached = state.pop("_attached", True)
    declared = TeacherInput(
        state.pop("rgb_input"), state.pop("max_value"), state.pop("teacher_normalization"),
        state.pop("teacher_statistics"),
    )  # fmt: skip
    frozen = FrozenTeacher.__new__(FrozenTeacher)  # already frozen and cast when it was pickled
    frozen.module, frozen.dtype = teacher, state.pop("teacher_dtype")
    taps = PairTaps.__new__(PairTaps)
    taps.__setstate__(
        {
            "student": student,
            "teacher": teacher,
            "capture": state["capture"],
            "_kwargs": (student_kwargs, teacher_kwargs),
            "attached": attached,
        }
    )
    expected = state.pop("_expected_widths", None)
    pairing = LayerPairing.__new__(LayerPairing)
    pairing.layers, pairing.teacher_layers = taps.student_tap.layers, taps.teacher_tap.layers
    # custom projectors were pickled without expected widths (that code then failed at its first call): none checked
    expected = expected or {"student": None, "teacher": None, "sources": {"student": None, "teacher": None}}
    pairing.expected = {role: expected[role] for role in ("student", "teacher")}
    pairing.sources = dict(expected["sources"])
    checks = RangeCheck(declared)
    checks.calls_left, checks.near_black = state.pop("_range_checks_left"), list(state.pop("_near_black_seen"))
    for stale in ("_student_tap", "_teacher_tap", "_statistics_cache"):
        state.pop(stale, None)
    state.update(_input=declared, _range=checks, _frozen=frozen, _taps=taps, _pairing=pairing)
    return state
