"""Argument checks of the core: stateless functions that raise a ``ValueError`` (``TypeError`` where the kind of
value is wrong) naming the argument, what it must be and what came; and the option sets they check against.

Every public function and module of the core checks its arguments with these, so a message reads the same wherever
the argument is given (kornia's ``core/check.py`` idea).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from typing import Any

from numpy import bool_ as np_bool
from torch import Tensor

__all__ = [
    "CORRELATION_MODES",
    "POOLS",
    "REDUCTIONS",
    "CONTRAST_NORMS",
    "VERIFICATIONS",
    "MIN_TEMPERATURE",
    "check_choice",
    "check_float",
    "check_pair",
    "check_bool",
    "check_weight",
    "check_max_value",
    "check_temperature",
    "check_lambda",
    "check_loss_options",
    "is_int",
    "positive_int",
    "int_pair",
]

CORRELATION_MODES = ("columns", "rows", "positions")
POOLS = ("max", "avg")
REDUCTIONS = ("none", "mean", "sum")
CONTRAST_NORMS = ("max", "batch", "none")
VERIFICATIONS = ("weight", "scale_student", "scale_teacher", None)
# Smallest accepted KL temperature: below it ``features / T`` overflows float32 for ordinary feature values.
MIN_TEMPERATURE = 1e-4


def check_choice(value: object, choices: Sequence[object], name: str) -> None:
    if value not in choices:
        raise ValueError(f"{name} must be one of {list(choices)}, got {value!r}")


def check_float(x: object, name: str) -> None:
    if not isinstance(x, Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if not x.is_floating_point():
        raise ValueError(f"{name} must have a floating point dtype, got {x.dtype}")


def check_pair(student: Tensor, teacher: Tensor, *, min_ndim: int, max_ndim: int | None, layout: str) -> None:
    """Two float tensors of the same non-empty shape with ``min_ndim..max_ndim`` dims (``layout`` names them)."""
    check_float(student, "student")
    check_float(teacher, "teacher")
    for name, x in (("student", student), ("teacher", teacher)):
        if x.ndim < min_ndim or (max_ndim is not None and x.ndim > max_ndim):
            raise ValueError(f"{name} must have shape {layout}, got {x.ndim}-D shape {tuple(x.shape)}")
        if x.numel() == 0:  # B = 0 would give a NaN mean, H = 0 a correlation of 0 and no pooled value
            raise ValueError(f"{name} must be non-empty, shape {layout} with every size >= 1, got {tuple(x.shape)}")
    if student.shape != teacher.shape:
        raise ValueError(
            f"student and teacher must have the same shape {layout}, got student {tuple(student.shape)} "
            f"and teacher {tuple(teacher.shape)}"
        )


def check_bool(value: object, name: str) -> None:
    if not isinstance(value, bool):  # a string such as "no" is truthy: refuse instead of guessing
        raise ValueError(f"{name} must be True or False, got {value!r}")


def check_weight(weight: Tensor | None, batch: int) -> None:
    if weight is None:
        return
    check_float(weight, "weight")
    if weight.shape != (batch,):
        raise ValueError(f"weight must have shape (B,) = ({batch},), got {tuple(weight.shape)}")


def check_max_value(max_value: float) -> None:
    if isinstance(max_value, bool) or not isinstance(max_value, numbers.Real):
        raise ValueError(f"max_value must be a positive finite number, got {max_value!r}")
    if not (max_value > 0 and math.isfinite(max_value)):
        raise ValueError(f"max_value must be a positive finite number, got {max_value}")


def check_temperature(temperature: float) -> float:
    """Validate T (Python or NumPy number) and return it as a float."""
    if isinstance(temperature, bool) or not isinstance(temperature, numbers.Real):
        raise ValueError(f"temperature must be a positive number, got {temperature!r}")
    temperature = float(temperature)
    if not (temperature >= MIN_TEMPERATURE and math.isfinite(temperature)):
        raise ValueError(
            f"temperature must be a positive finite number, got {temperature} (at least {MIN_TEMPERATURE}: "
            "smaller ones overflow the logits features / T in float32)"
        )
    return temperature


def check_lambda(value: float, name: str) -> None:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not value >= 0 or not math.isfinite(value):
        raise ValueError(f"{name} must be a non-negative finite number, got {value!r}")


def check_loss_options(
    verification: str | None, corr_mode: str, temperature: float, lambda_map: float, lambda_cos: float, lambda_kl: float
) -> str | None:
    """Validate the options of ``hierarchical_loss``; returns ``verification`` with ``"none"`` read as None."""
    if verification == "none":
        verification = None
    check_choice(verification, VERIFICATIONS, "verification")
    check_choice(corr_mode, CORRELATION_MODES, "corr_mode")
    check_temperature(temperature)
    for value, name in ((lambda_map, "lambda_map"), (lambda_cos, "lambda_cos"), (lambda_kl, "lambda_kl")):
        check_lambda(value, name)
    if lambda_map == 0 and lambda_cos == 0 and lambda_kl == 0:
        raise ValueError(
            "lambda_map, lambda_cos and lambda_kl are all 0: the alignment loss would be a constant without a "
            "gradient; give at least one a positive weight (or do not use the supervision)"
        )
    return verification


def is_int(value: object) -> bool:
    """A Python or NumPy integer, not a bool."""
    return isinstance(value, numbers.Integral) and not isinstance(value, (bool, np_bool))


def positive_int(value: Any) -> bool:
    """A Python int > 0, not a bool."""
    return isinstance(value, int) and not isinstance(value, bool) and value > 0


def int_pair(value: Any, name: str) -> tuple[int, int]:
    """A positive int or a pair of them, as ``(h, w)``."""
    if isinstance(value, int) and not isinstance(value, bool):
        value = (value, value)
    if isinstance(value, Sequence) and len(value) == 2 and all(positive_int(v) for v in value):
        return int(value[0]), int(value[1])
    raise ValueError(f"{name} must be a positive int or a pair of positive ints, got {value!r}")
