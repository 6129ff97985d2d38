"""Pure tensor functions of RGB-HS: the alignment losses, the verification confidence and token helpers.

Every function here is stateless and differentiable. Equation numbers refer to the Method section of the
paper (RGB-HS, "Repurposing RGB-based Foundation Model for Depth Estimation on Thermal Images Using
Hierarchical Supervision"); ``docs/method.md`` maps each equation to the arguments that compute it.

Numerics. The losses compute in float32 (float64 when an input is float64) with autocast disabled, so fp16/bf16
inputs and ``torch.autocast`` regions give float32 results; norms and divisions are guarded so that all-zero maps
and black images give finite values and finite gradients.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from contextlib import contextmanager
from dataclasses import dataclass

import torch
from einops import rearrange
from numpy import bool_ as np_bool
from torch import Tensor

__all__ = [
    "SupervisionOutput",
    "correlation_loss",
    "pooled_cosine_loss",
    "temperature_kl_loss",
    "luminance_confidence",
    "tokens_to_map",
    "global_pool",
    "hierarchical_loss",
]

CORRELATION_MODES = ("columns", "rows", "positions")
POOLS = ("max", "avg")
REDUCTIONS = ("none", "mean", "sum")
CONTRAST_NORMS = ("max", "batch", "none")
VERIFICATIONS = ("weight", "scale_student", "scale_teacher", None)

# Luminance weights of ITU-R BT.709 (paper Eq. 8).
_LUMA = (0.2126, 0.7152, 0.0722)
# Largest population standard deviation of values in [0, 1] (half the pixels 0, half 1): C_CT / 0.5 lies in [0, 1].
_MAX_STD_UNIT_INTERVAL = 0.5
# Smallest accepted KL temperature: below it ``features / T`` overflows float32 for ordinary feature values.
MIN_TEMPERATURE = 1e-4
# luminance_confidence: an integer image (uint8, 16-bit counts) cannot be in [0, 1]; a white level below this for an
# integer dtype is a configuration error (judged from the dtype, never from the values).
_MIN_INTEGER_WHITE = 2.0


# ----------------------------------------------------------------------------------------------------
# validation and numerics helpers
# ----------------------------------------------------------------------------------------------------
def _is_compiling() -> bool:
    compiler = getattr(torch, "compiler", None)
    if compiler is not None and hasattr(compiler, "is_compiling"):
        return bool(compiler.is_compiling())
    return bool(torch._dynamo.is_compiling())  # torch < 2.3


def _check_choice(value: object, choices: Sequence[object], name: str) -> None:
    if value not in choices:
        raise ValueError(f"{name} must be one of {list(choices)}, got {value!r}")


def _check_float(x: object, name: str) -> None:
    if not isinstance(x, Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if not x.is_floating_point():
        raise ValueError(f"{name} must have a floating point dtype, got {x.dtype}")


def _check_pair(student: Tensor, teacher: Tensor, *, min_ndim: int, max_ndim: int | None, layout: str) -> None:
    _check_float(student, "student")
    _check_float(teacher, "teacher")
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


def _check_bool(value: object, name: str) -> None:
    if not isinstance(value, bool):  # a string such as "no" is truthy: refuse instead of guessing
        raise ValueError(f"{name} must be True or False, got {value!r}")


def _check_weight(weight: Tensor | None, batch: int) -> None:
    if weight is None:
        return
    _check_float(weight, "weight")
    if weight.shape != (batch,):
        raise ValueError(f"weight must have shape (B,) = ({batch},), got {tuple(weight.shape)}")


def _compute_dtype(*tensors: Tensor) -> torch.dtype:
    return torch.float64 if any(t.dtype == torch.float64 for t in tensors) else torch.float32


@contextmanager
def _full_precision(x: Tensor):
    """Disable autocast for ``x``'s device so matmuls and reductions below really run in float32/64 (a device
    without autocast, e.g. ``meta`` for shape inference, has nothing to disable)."""
    available = getattr(torch.amp, "is_autocast_available", None)
    if available is not None and not available(x.device.type):
        yield
        return
    with torch.autocast(device_type=x.device.type, enabled=False):
        yield


def _has_data(x: Tensor) -> bool:
    """Whether data-dependent checks can run: not while compiling, not on a meta tensor."""
    return not _is_compiling() and x.device.type != "meta"


def _reduce(per_sample: Tensor, reduction: str, weight: Tensor | None) -> Tensor:
    if weight is not None:
        per_sample = per_sample * weight.to(per_sample.dtype)
    if reduction == "none":
        return per_sample
    if reduction == "sum":
        return per_sample.sum()
    return per_sample.mean()


def _pow2_scale(x: Tensor, dims: tuple[int, ...]) -> Tensor:
    """The power of two ``2^-e`` (kept dims) that brings ``max|x|`` over ``dims`` into [0.5, 1); 1 for a zero or
    non-finite ``x`` (so NaN/Inf stay). Multiplying by it is exact, and after it squares can neither overflow nor
    underflow: the scale-invariant losses stay scale invariant over the whole float range."""
    x = x.detach()
    amax = torch.maximum(x.amax(dim=dims, keepdim=True), -x.amin(dim=dims, keepdim=True)).to(torch.float64)
    ok = (amax > 0) & torch.isfinite(amax)
    # subnormals go below the smallest normal exponent: clamp so that 2^-e itself is finite in x's dtype
    bound = 1000 if x.dtype == torch.float64 else 126
    exponent = (torch.floor(torch.log2(torch.where(ok, amax, 1.0))) + 1).clamp(-bound, bound)
    return torch.where(ok, torch.exp2(-exponent), 1.0).to(x.dtype)


def _safe_norm(x: Tensor, dims: tuple[int, ...]) -> Tensor:
    """Euclidean norm over ``dims`` (kept), exactly 0 for a zero input and with a zero (not NaN) gradient there;
    NaN for a NaN input. Rescale ``x`` by :func:`_pow2_scale` first where the squares could over/underflow."""
    squared = x.square().sum(dim=dims, keepdim=True)
    nonzero = squared != 0
    return torch.where(nonzero, torch.where(nonzero, squared, 1.0).sqrt(), 0.0)


def _safe_divide(num: Tensor, den: Tensor) -> Tensor:
    """``num / den`` where ``den`` != 0, else 0 (the normalized version of a zero map is the zero map); a NaN
    ``den`` gives NaN."""
    nonzero = den != 0
    return torch.where(nonzero, num / torch.where(nonzero, den, 1.0), 0.0)


# ----------------------------------------------------------------------------------------------------
# map-level alignment: correlation (Gram) loss, Eq. 2
# ----------------------------------------------------------------------------------------------------
_MAP_DIMS = (-2, -1)
# float32 maps are normalized in float64 in one pass up to this many elements a call (the float64 work holds about
# 20 bytes an element at once: 160 MiB here); larger inputs go in chunks of it. The paper's ViT-B layer at batch 6,
# (6, 768, 16, 40), has 2.9M elements: one pass, no Python loop.
_CHUNK_ELEMENTS = 1 << 23


def _inverse(norm: Tensor) -> Tensor:
    """``1 / norm`` where ``norm > 0``, else 0 (the normalized version of a zero map is the zero map)."""
    positive = norm > 0
    return torch.where(positive, 1.0 / torch.where(positive, norm, 1.0), 0.0)


def _inverse_norm(x: Tensor) -> Tensor:
    """``1/|x|`` over the last two dims (kept), computed in place on the norm: 0 for a zero map (whose unit map is
    the zero map), 0 for an infinite one (its unit map is then NaN where x is infinite), NaN for a NaN map."""
    inverse = torch.linalg.vector_norm(x, dim=_MAP_DIMS, keepdim=True).reciprocal_()
    return inverse.nan_to_num_(nan=math.nan, posinf=0.0)


def _map_dot(a: Tensor, b: Tensor) -> Tensor:
    """``<a, b>`` over the last two dims, ``(..., H, W)`` -> ``(..., 1, 1)``."""
    return (a * b).sum(dim=_MAP_DIMS, keepdim=True)


def _float64_sum_and_difference(x: Tensor, y: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """float64 maps ``(N, H, W)``: ``S = X + Y``, ``D = X - Y`` of the unit maps by the exact-difference form after
    power-of-two rescaling, and ``1/|x|``, ``1/|y|`` ``(N, 1, 1)`` (see :class:`_GramDifference`)."""
    a_x, a_y = _pow2_scale(x, _MAP_DIMS), _pow2_scale(y, _MAP_DIMS)
    x, y = x * a_x, y * a_y
    norm_x = torch.linalg.vector_norm(x, dim=_MAP_DIMS, keepdim=True)
    norm_y = torch.linalg.vector_norm(y, dim=_MAP_DIMS, keepdim=True)
    both = (norm_x > 0) & (norm_y > 0) & torch.isfinite(norm_x) & torch.isfinite(norm_y)
    align = torch.exp2(torch.where(both, torch.round(torch.log2(torch.where(both, norm_x / norm_y, 1.0))), 0.0))
    y.mul_(align)
    a_y, norm_y = a_y * align, norm_y * align
    inv_x, inv_y = _inverse(norm_x), _inverse(norm_y)
    d = x - y
    gap_num = -(_map_dot(d, x) + _map_dot(d, y))
    gap = torch.where(both, gap_num * inv_x * inv_y / torch.where(both, norm_x + norm_y, 1.0), 0.0)
    # x = 0: D = -y/|y| = (x - y)/|y|;  y = 0: D = x/|x| = (x - y)/|x|;  both 0: D = 0.
    d = d.mul_(torch.where(inv_x > 0, inv_x, inv_y)).addcmul_(y, gap)
    s = torch.addcmul(d, y, 2 * inv_y)  # X + Y = D + 2Y
    return s, d, a_x * inv_x, a_y * inv_y


def _float32_sum_and_difference(x: Tensor, y: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """float32 maps ``(N, H, W)``: ``S = X + Y``, ``D = X - Y`` of the unit maps, formed in float64 and rounded
    once to float32, and ``1/|x|``, ``1/|y|`` ``(N, 1, 1)`` float64. Holds two float64 maps and the float32 S
    at once (20 bytes an element)."""
    x64, y64 = x.to(torch.float64), y.to(torch.float64)
    inv_x, inv_y = _inverse_norm(x64), _inverse_norm(y64)
    y64.mul_(inv_y)
    # unit maps scaled before adding (not by addcmul, which may fuse the product and the sum): equal maps give
    # D = 2X - 2Y = 0 exactly
    s = x64.mul_(inv_x).add_(y64).to(torch.float32)  # S = X + Y
    x64.sub_(y64, alpha=2)  # S - 2Y = D: float64 keeps the digits that cancel
    del y64
    return s, x64.to(torch.float32), inv_x, inv_y


def _float32_unit_gram(x: Tensor, mode: str) -> tuple[Tensor, Tensor]:
    """float32 maps ``(N, H, W)``: the ``K x K`` Gram ``X_m^T X_m`` of the unit map in float64 and ``1/|x|``
    ``(N, 1, 1)`` float64 (one float64 map at a time)."""
    x64 = x.to(torch.float64)
    inverse = _inverse_norm(x64)
    x_m = _as_matrices(x64, mode)
    gram = torch.bmm(x_m.transpose(-2, -1), x_m)
    return gram.mul_(inverse.square()), inverse


def _float32_gram_difference(x: Tensor, y: Tensor, mode: str) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """float32 maps ``(N, H, W)`` whose Gram is no larger than the map (``K <= R``): ``M = X^T X - Y^T Y`` from
    the two float64 Gram matrices (what cancels is 1e-16 of the unit scale: at a relative difference of 1e-4
    between the maps M keeps ~12 digits), ``<X^T X, M>`` and ``1/|x|``, ``1/|y|``."""
    gram_x, inv_x = _float32_unit_gram(x, mode)
    gram_y, inv_y = _float32_unit_gram(y, mode)
    m = gram_x - gram_y
    return m, _map_dot(gram_x, m), inv_x, inv_y


def _in_chunks(fn, x: Tensor, y: Tensor, *args: object) -> tuple[Tensor, ...]:
    """``fn(x, y, *args)`` for maps ``(N, H, W)``, in one call up to ``_CHUNK_ELEMENTS`` elements, else on chunks
    of maps whose results are copied into outputs allocated once (concatenated along the first dim)."""
    n, per_map = x.shape[0], x.shape[-2] * x.shape[-1]
    step = max(1, _CHUNK_ELEMENTS // per_map)
    if n <= step:
        return fn(x, y, *args)
    outputs: list[Tensor] = []
    for i in range(0, n, step):
        part = fn(x[i : i + step], y[i : i + step], *args)
        if not outputs:
            outputs = [p.new_empty((n, *p.shape[1:])) for p in part]
        for out, p in zip(outputs, part, strict=True):
            out[i : i + step].copy_(p)
    return tuple(outputs)


def _as_matrices(t: Tensor, mode: str) -> Tensor:
    """The ``R x K`` matrices whose ``K x K`` Gram the mode compares: columns (H, W), rows (W, H), positions (1, HW)."""
    if mode == "rows":
        return t.transpose(-2, -1)
    if mode == "positions":
        return t.flatten(-2).unsqueeze(-2)
    return t


def _two_products(a: Tensor, u: Tensor, b: Tensor, v: Tensor, transposed: bool) -> Tensor:
    """``a @ u + b @ v`` for ``(N, R, R)`` ``a``, ``b`` and ``(N, R, K)`` ``u``, ``v`` without a map-sized
    temporary for the sum; ``transposed``: ``u``, ``v`` are given as ``(N, K, R)`` and the result is transposed
    back, ``u @ a^T + v @ b^T`` (the layout of the input maps in ``rows`` mode: no copy to match it)."""
    if transposed:
        return torch.bmm(u, a.transpose(-2, -1)).baddbmm_(v, b.transpose(-2, -1))
    return torch.bmm(a, u).baddbmm_(b, v)


def _gram_difference_autograd(x: Tensor, y: Tensor, mode: str, normalize: bool) -> Tensor:
    """``||X^T X - Y^T Y||_F^2`` per map in plain differentiable float64 ops (the S/D form, no matrix larger than
    ``min(R, K)^2``): what :class:`_GramDifference` differentiates through when a second derivative is asked for."""
    x, y = x.to(torch.float64), y.to(torch.float64)
    if normalize:
        x = x * _pow2_scale(x, _MAP_DIMS)  # a locally constant exact factor: no gradient lost
        y = y * _pow2_scale(y, _MAP_DIMS)
        x = _safe_divide(x, _safe_norm(x, _MAP_DIMS))
        y = _safe_divide(y, _safe_norm(y, _MAP_DIMS))
    s_m, d_m = _as_matrices(x + y, mode), _as_matrices(x - y, mode)
    if s_m.shape[-1] <= s_m.shape[-2]:
        a = torch.matmul(s_m.transpose(-2, -1), d_m)
        return ((a + a.transpose(-2, -1)) / 2).square().sum(dim=(-2, -1))
    p = torch.matmul(s_m, s_m.transpose(-2, -1))
    e = torch.matmul(d_m, d_m.transpose(-2, -1))
    q = torch.matmul(d_m, s_m.transpose(-2, -1))
    return ((p * e).sum(dim=(-2, -1)) + (q * q.transpose(-2, -1)).sum(dim=(-2, -1))) / 2


class _GramDifference(torch.autograd.Function):
    """Per map ``||X^T X - Y^T Y||_F^2``, maps ``(N, H, W)`` -> ``(N,)``; X are the ``R x K`` matrices of ``mode``
    (:func:`_as_matrices`) and the Gram matrices ``K x K``; with ``normalize``, X and Y are the unit maps
    ``x/|x|``, ``y/|y|`` (a zero map's is zero).

    Precision. Forming the unit maps in float32 and subtracting loses the digits that matter when the maps nearly
    agree: each unit map carries the rounding of its norm, coherent over the map and of the order of the difference
    itself at a relative difference of 1e-4; at a scale gap (teacher = 100 x student) the exact-difference form
    ``D = (x - y)/|x| + y (1/|x| - 1/|y|)`` cancels too. So float32 maps are normalized in float64 (float32 values
    squared in float64 neither overflow nor underflow, whatever the scale ratio of the two maps), in one pass
    (in chunks only above ``_CHUNK_ELEMENTS``), by one of two forms:

    - ``K <= R`` (the Gram no larger than the map): ``M = X^T X - Y^T Y`` from the two float64 Gram matrices, one
      float64 map at a time (:func:`_float32_gram_difference`); saved: the inputs and the small ``K x K`` M (float32);
    - ``K > R``: ``S = X + Y`` and ``D = X - Y`` formed in float64 and rounded once to float32
      (:func:`_float32_sum_and_difference`); no matrix larger than ``min(R, K)^2`` is formed:
      ``||M||^2 = (<P, E> + <Q, Q^T>)/2`` with the ``R x R`` products ``P = S S^T``, ``E = D D^T``, ``Q = D S^T``
      (``M = (S^T D + D^T S)/2``, every term proportional to D); saved: S, D and the ``R x R`` products.

    float64 maps keep the exact-difference form, with ``1/|x| - 1/|y| = -<x - y, x + y> / (|x| |y| (|x| + |y|))``,
    after scaling each map by a power of two (exact) that brings its max-abs near 1 (no over/underflow) and y by
    the power of two that brings its norm within a factor sqrt(2) of x's (what cancels is then at most ~0.4 of the
    unit scale), and go through S and D in both cases (:func:`_float64_sum_and_difference`). Without
    normalization, S and D are formed in the inputs' dtype. NaN/Inf in a map make its value non-finite.

    The gradient is the closed form ``dL/dX = 4 X M``, ``dL/dY = -4 Y M``, projected for the normalization
    (``g_x = (g_X - X <X, g_X>)/|x|`` with ``<X, X M> = c_x = <X^T X, M>`` and ``c_y = c_x - L``):

    - ``K <= R``: ``g_x = (x_m C) / |x|`` with ``C = 4 g (M - c_x I) / |x|`` (of the order of ``1/|x|``, so that
      neither factor over/underflows whatever the scale of x), and ``g_y`` alike with ``-M + c_y I``;
    - ``K > R``: ``4 X M = (P + Q) D + (Q^T + E) S``, ``4 Y M = (P - Q) D + (Q^T - E) S``, ``c_x = <P + Q^T, Q + E>/4``.

    Double backward (``create_graph=True``, e.g. a gradient penalty) differentiates the plain-op form
    :func:`_gram_difference_autograd` of the same value instead of the closed form, from the saved inputs.
    """

    @staticmethod
    def forward(ctx, x: Tensor, y: Tensor, mode: str, normalize: bool) -> Tensor:
        rows, cols = (x.shape[-2], x.shape[-1]) if mode == "columns" else (x.shape[-1], x.shape[-2])
        if mode == "positions":
            rows, cols = 1, x.shape[-2] * x.shape[-1]
        ctx.mode, ctx.normalize, ctx.small_gram, ctx.input_shape = mode, normalize, cols <= rows, x.shape
        float32_units = normalize and x.dtype != torch.float64  # unit maps formed in float64
        if ctx.small_gram and float32_units:
            m, c_x, inv_x, inv_y = _in_chunks(_float32_gram_difference, x, y, mode)
            value = m.square().sum(dim=_MAP_DIMS)
            # M in float32 for the backward (what the float32 S/D form saved; ~1e-7 of the gradient)
            ctx.save_for_backward(x, y, m.to(x.dtype), inv_x, inv_y, c_x, c_x - value[..., None, None])
            return value.to(x.dtype)
        if float32_units:
            s, d, inv_x, inv_y = _in_chunks(_float32_sum_and_difference, x, y)
        elif normalize:
            s, d, inv_x, inv_y = _float64_sum_and_difference(x, y)
        else:
            s, d, inv_x, inv_y = x + y, x - y, None, None
        s_m, d_m = _as_matrices(s, mode), _as_matrices(d, mode)
        if ctx.small_gram:
            a = torch.bmm(s_m.transpose(-2, -1), d_m)  # (K, K)
            m = (a + a.transpose(-2, -1)) / 2
            value = m.square().sum(dim=_MAP_DIMS)
            c_x = c_y = None
            if normalize:  # float64 maps: <X^T X, M> with the unit map X = (S + D)/2
                unit = (s_m + d_m) / 2
                c_x = _map_dot(torch.bmm(unit.transpose(-2, -1), unit), m)
                c_y = c_x - value[..., None, None]
            ctx.save_for_backward(x, y, m, inv_x, inv_y, c_x, c_y)
            return value
        s_t = s_m.transpose(-2, -1)
        p, e, q = torch.bmm(s_m, s_t), torch.bmm(d_m, d_m.transpose(-2, -1)), torch.bmm(d_m, s_t)  # (R, R)
        # <P, E> + <Q, Q^T> = 2L
        twice_value = torch.addcmul(p * e, q, q.transpose(-2, -1)).sum(dim=_MAP_DIMS, keepdim=True)
        if mode == "rows":  # S, D kept in the maps' layout: the backward multiplies them from the other side
            s_m, d_m = s, d
        ctx.save_for_backward(x, y, s_m, d_m, p, e, q, inv_x, inv_y, twice_value)
        return twice_value.view(-1) / 2

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[Tensor | None, Tensor | None, None, None]:
        # a backward called inside an autocast region runs in it (CPU: on the caller's thread): without this, bmm
        # would go to bf16/fp16 and the in-place baddbmm_ on its result would refuse the float32 operands
        with _full_precision(grad):
            if torch.is_grad_enabled():
                return _GramDifference._differentiable_backward(ctx, grad)
            return _GramDifference._closed_form_backward(ctx, grad)

    @staticmethod
    def _closed_form_backward(ctx, grad: Tensor) -> tuple[Tensor | None, Tensor | None, None, None]:
        mode, need_x, need_y = ctx.mode, ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        g = grad.view(-1, 1, 1)
        g_x = g_y = None
        transposed = mode == "rows"  # the maps are the transposed matrices: multiply from the other side, no copies
        if ctx.small_gram:
            x, y, m, inv_x, inv_y, c_x, c_y = ctx.saved_tensors

            def times(t: Tensor, coef: Tensor) -> Tensor:  # t_m @ coef in t's layout (coef is symmetric)
                return torch.bmm(coef, t) if transposed else torch.bmm(_as_matrices(t, mode), coef)

            if inv_x is None:  # as printed: 4 g x_m M, -4 g y_m M
                g_m = (4 * g) * m
                g_x = times(x, g_m) if need_x else None
                g_y = times(y, g_m.neg_()) if need_y else None
            else:
                # x_m (4 g / |x|^2)(M - c_x I) = (x_m C) / |x| with C = 4 g (M - c_x I) / |x| ~ 1/|x|: neither C
                # nor x_m C over/underflows whatever the scale of x
                eye = torch.eye(m.shape[-1], dtype=m.dtype, device=m.device)
                if need_x:
                    coef = ((4 * g) * inv_x) * (m - c_x * eye)
                    g_x = times(x, coef.to(x.dtype)).mul_(inv_x.to(x.dtype))
                if need_y:
                    coef = ((-4 * g) * inv_y) * (m - c_y * eye)
                    g_y = times(y, coef.to(y.dtype)).mul_(inv_y.to(y.dtype))
        else:
            _, _, s, d, p, e, q, inv_x, inv_y, twice_value = ctx.saved_tensors
            qt = q.transpose(-2, -1)
            # <P + Q^T, Q + E> = <P + E, Q> + <P, E> + <Q^T, Q> = <P + E, Q> + 2L (E is symmetric): c_x = that / 4,
            # c_y = c_x - L; the diagonal shifts below are -2 c_x and 2 c_y
            base = None if inv_x is None else _map_dot(p + e, q)
            if need_x:
                # scale * ((P + Q - 2 c_x I) D + (Q^T + E - 2 c_x I) S), scale = g / |x| (float64, then float32)
                a, b = p + q, qt + e
                if base is not None:
                    shift = (base + twice_value).mul_(-0.5)[..., 0]
                    a.diagonal(dim1=-2, dim2=-1).add_(shift)
                    b.diagonal(dim1=-2, dim2=-1).add_(shift)
                scale = g if inv_x is None else (g * inv_x).to(s.dtype)
                g_x = _two_products(a.mul_(scale), d, b.mul_(scale), s, transposed)
            if need_y:
                # -scale * ((P - Q + 2 c_y I) D + (Q^T - E - 2 c_y I) S)
                a, b = p - q, qt - e
                if base is not None:
                    shift = (base - twice_value).mul_(0.5)[..., 0]
                    a.diagonal(dim1=-2, dim2=-1).add_(shift)
                    b.diagonal(dim1=-2, dim2=-1).sub_(shift)
                scale = -g if inv_y is None else (-g * inv_y).to(s.dtype)
                g_y = _two_products(a.mul_(scale), d, b.mul_(scale), s, transposed)
        if mode == "positions":
            g_x = None if g_x is None else g_x.reshape(ctx.input_shape)
            g_y = None if g_y is None else g_y.reshape(ctx.input_shape)
        return g_x, g_y, None, None

    @staticmethod
    def _differentiable_backward(ctx, grad: Tensor) -> tuple[Tensor | None, Tensor | None, None, None]:
        x, y = ctx.saved_tensors[:2]
        need = [t for t, n in zip((x, y), ctx.needs_input_grad[:2], strict=True) if n]
        value = _gram_difference_autograd(x, y, ctx.mode, ctx.normalize)
        grads = iter(torch.autograd.grad(value, need, grad.to(value.dtype), create_graph=True, allow_unused=True))
        out = [next(grads).to(t.dtype) if n else None for t, n in zip((x, y), ctx.needs_input_grad[:2], strict=True)]
        return out[0], out[1], None, None


def correlation_loss(
    student: Tensor,
    teacher: Tensor,
    *,
    mode: str = "columns",
    normalize: bool = True,
    reduction: str = "mean",
    weight: Tensor | None = None,
) -> Tensor:
    r"""Map-level correlation (Gram) loss, paper Eq. 2.

    Per sample: :math:`\frac{1}{C}\sum_c \| G(s_c) - G(t_c) \|_F^2` where ``s_c``, ``t_c`` are the channel-``c``
    maps of student and teacher and, by ``mode``:

    - ``"columns"``: ``s_c`` is the ``H x W`` map and ``G = s_c^T s_c`` (``W x W``), Eq. 2 read literally;
    - ``"rows"``: ``G = s_c s_c^T`` (``H x H``);
    - ``"positions"``: ``s_c`` flattened to a ``1 x HW`` row and ``G = s_c^T s_c`` (``HW x HW``, the affinity of every
      pair of positions), computed in closed form with O(C*HW) memory.

    ``normalize=True`` divides each channel map by its Frobenius norm first (scale invariant, each term in [0, 4]);
    ``normalize=False`` is the equation as printed. The result does not depend on which input is the student
    (the loss is symmetric); gradients flow to both (detach the teacher, or give it no grad, to train the student only).

    float32 results are within ~1e-7 relative of the float64 equation whatever the scale ratio of the two maps
    (tested from 1e-6 to 1e6) and over the whole float32 range (no over/underflow); only an exactly zero map is the
    zero special case; NaN/Inf in a sample's maps give a non-finite value. Double backward is supported.

    Args:
        student: thermal feature maps.
        teacher: RGB feature maps, same shape.
        mode: ``"columns"``, ``"rows"`` or ``"positions"``.
        normalize: divide each channel map by its Frobenius norm before the Gram.
        reduction: ``"none"`` | ``"mean"`` | ``"sum"`` over the batch.
        weight: optional per-sample weight, multiplied before the reduction (``"mean"`` stays ``1/B``).

    Shape:
        - student, teacher: :math:`(B, C, H, W)`; weight: :math:`(B,)`.
        - output: :math:`(B,)` for ``"none"``, else a scalar; float32 (float64 for float64 inputs).

    Example:
        >>> s, t = torch.randn(2, 8, 4, 6), torch.randn(2, 8, 4, 6)
        >>> correlation_loss(s, t).shape
        torch.Size([])
        >>> correlation_loss(s, s, reduction="none")
        tensor([0., 0.])
    """
    _check_pair(student, teacher, min_ndim=4, max_ndim=4, layout="(B, C, H, W)")
    _check_choice(mode, CORRELATION_MODES, "mode")
    _check_bool(normalize, "normalize")
    _check_choice(reduction, REDUCTIONS, "reduction")
    _check_weight(weight, student.shape[0])
    dtype = _compute_dtype(student, teacher)
    batch, channels, height, width = student.shape
    with _full_precision(student):
        maps = (student.to(dtype).reshape(-1, height, width), teacher.to(dtype).reshape(-1, height, width))
        per_sample = _GramDifference.apply(*maps, mode, normalize).view(batch, channels).mean(dim=1)
        return _reduce(per_sample, reduction, weight)


# ----------------------------------------------------------------------------------------------------
# latent-level alignment: pooled cosine (Eq. 4-5) and temperature KL (Eq. 6)
# ----------------------------------------------------------------------------------------------------
def global_pool(x: Tensor, pool: str = "max") -> Tensor:
    """Global pooling over every dim after the channel dim, paper Eq. 4 (``"max"``) or its average variant.

    Shape:
        - x: :math:`(B, C, *)`; a :math:`(B, C)` input is returned as it is (already pooled).
        - output: :math:`(B, C)`.

    Example:
        >>> global_pool(torch.arange(8.0).view(1, 2, 2, 2))
        tensor([[3., 7.]])
    """
    _check_choice(pool, POOLS, "pool")
    if x.ndim < 2:
        raise ValueError(f"x must have shape (B, C, *spatial), got {x.ndim}-D shape {tuple(x.shape)}")
    if x.ndim == 2:
        return x
    flat = x.flatten(2)
    # max(dim) rather than amax: its backward scatters into one position per channel (ties: the first), several
    # times faster than amax's, which spreads the gradient over all tied positions with map-sized masks.
    return flat.max(dim=-1).values if pool == "max" else flat.mean(dim=-1)


def _pooled_pair(student: Tensor, teacher: Tensor, pool: str) -> tuple[Tensor, Tensor]:
    dtype = _compute_dtype(student, teacher)
    return global_pool(student.to(dtype), pool), global_pool(teacher.to(dtype), pool)


def pooled_cosine_loss(
    student: Tensor,
    teacher: Tensor,
    *,
    pool: str = "max",
    reduction: str = "mean",
    weight: Tensor | None = None,
) -> Tensor:
    r"""Latent-level cosine loss, paper Eq. 4-5: :math:`1 - \cos(\bar f_{THR}, \bar f_{RGB})` per sample.

    The maps are globally pooled over every dim after C (``pool="max"`` as the paper, or ``"avg"``). A zero pooled
    vector (exactly zero) has cosine 0 with anything (loss 1); any other vector is rescaled by a power of two
    before squaring, so the loss is scale invariant over the whole float range. NaN/Inf inputs give NaN.

    Args:
        student: thermal features.
        teacher: RGB features, same shape.
        pool: ``"max"`` or ``"avg"``.
        reduction: ``"none"`` | ``"mean"`` | ``"sum"`` over the batch.
        weight: optional per-sample weight.

    Shape:
        - student, teacher: :math:`(B, C, *)`; weight: :math:`(B,)`.
        - output: :math:`(B,)` for ``"none"``, else a scalar.

    Example:
        >>> s = torch.randn(2, 8, 4, 6)
        >>> pooled_cosine_loss(s, 3.0 * s, reduction="none").abs().max() < 1e-6
        tensor(True)
    """
    _check_pair(student, teacher, min_ndim=2, max_ndim=None, layout="(B, C, *spatial)")
    _check_choice(pool, POOLS, "pool")
    _check_choice(reduction, REDUCTIONS, "reduction")
    _check_weight(weight, student.shape[0])
    with _full_precision(student):
        s, t = _pooled_pair(student, teacher, pool)
        dims = (-1,)
        # rescale by a power of two near the max-abs before squaring: the cosine of 1e-25- or 1e18-sized vectors
        s, t = s * _pow2_scale(s, dims), t * _pow2_scale(t, dims)
        cosine = (_safe_divide(s, _safe_norm(s, dims)) * _safe_divide(t, _safe_norm(t, dims))).sum(dim=-1)
        # 1 - cos is in [0, 2]; rounding can give -1.2e-7 for parallel vectors (clamp keeps NaN)
        return _reduce((1.0 - cosine).clamp(0.0, 2.0), reduction, weight)


def _check_temperature(temperature: float) -> float:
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


def temperature_kl_loss(
    student: Tensor,
    teacher: Tensor,
    *,
    temperature: float = 1.0,
    pool: str = "max",
    reduction: str = "mean",
    weight: Tensor | None = None,
    t_squared: bool = False,
) -> Tensor:
    r"""Latent-level KL loss, paper Eq. 6: :math:`KL(\mathrm{softmax}(\bar t/T) \,\|\, \mathrm{softmax}(\bar s/T))`.

    The teacher's distribution is the target (first argument of KL, as printed); the softmax runs over channels of
    the globally pooled features. ``t_squared=True`` multiplies by :math:`T^2` (Hinton et al.), which keeps the
    gradient scale independent of T; the paper does not say, so the default is the equation as printed.

    Args:
        student: thermal features.
        teacher: RGB features, same shape.
        temperature: T > 0.
        pool: ``"max"`` or ``"avg"``.
        reduction: ``"none"`` | ``"mean"`` | ``"sum"`` over the batch.
        weight: optional per-sample weight.
        t_squared: multiply the divergence by ``T**2``.

    Shape:
        - student, teacher: :math:`(B, C, *)`; weight: :math:`(B,)`.
        - output: :math:`(B,)` for ``"none"``, else a scalar.

    Example:
        >>> s = torch.randn(2, 8, 4, 6)
        >>> temperature_kl_loss(s, s, temperature=2.0, reduction="none")
        tensor([0., 0.])
    """
    _check_pair(student, teacher, min_ndim=2, max_ndim=None, layout="(B, C, *spatial)")
    temperature = _check_temperature(temperature)
    _check_bool(t_squared, "t_squared")
    _check_choice(pool, POOLS, "pool")
    _check_choice(reduction, REDUCTIONS, "reduction")
    _check_weight(weight, student.shape[0])
    with _full_precision(student):
        s, t = _pooled_pair(student, teacher, pool)
        log_p_student = torch.log_softmax(s / temperature, dim=-1)
        log_p_teacher = torch.log_softmax(t / temperature, dim=-1)
        # exp(log p) * (log p - log q): finite even where p underflows to 0 (0 * finite).
        kl = (log_p_teacher.exp() * (log_p_teacher - log_p_student)).sum(dim=-1)
        kl = kl.clamp_min(0.0)  # KL >= 0; rounding can give -9.5e-8 for equal inputs (clamp keeps NaN)
        if t_squared:
            kl = kl * temperature**2
        return _reduce(kl, reduction, weight)


# ----------------------------------------------------------------------------------------------------
# verification: brightness-contrast confidence, Eq. 8-11
# ----------------------------------------------------------------------------------------------------
def _check_max_value(max_value: float) -> None:
    if isinstance(max_value, bool) or not isinstance(max_value, numbers.Real):
        raise ValueError(f"max_value must be a positive finite number, got {max_value!r}")
    if not (max_value > 0 and math.isfinite(max_value)):
        raise ValueError(f"max_value must be a positive finite number, got {max_value}")


def luminance_confidence(rgb: Tensor, *, max_value: float = 255.0, contrast_norm: str = "max") -> Tensor:
    r"""Brightness-contrast confidence of RGB images, paper Eq. 8-11, in [0, 1].

    ``Y = 0.2126 R + 0.7152 G + 0.0722 B`` on ``rgb / max_value``; ``C_BT = mean(Y)``; ``C_CT = std(Y)``
    (population); ``C = (C_BT + C_CT) / 2``. The paper normalizes ``C_CT`` "into [0, 1]" without saying how:

    - ``"max"`` (default): divide by 0.5, the largest standard deviation values in [0, 1] can have; per image, so an
      image's confidence does not depend on the rest of its batch;
    - ``"batch"``: min-max over the batch (a batch whose contrasts are all equal, e.g. B = 1, maps them to 0);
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
    _check_max_value(max_value)
    _check_choice(contrast_norm, CONTRAST_NORMS, "contrast_norm")
    if rgb.numel() == 0:
        raise ValueError(f"rgb must be non-empty, got shape {tuple(rgb.shape)}")
    if not rgb.is_floating_point() and max_value < _MIN_INTEGER_WHITE:
        raise ValueError(
            f"rgb has the integer dtype {rgb.dtype}, whose images are not in [0, 1], but max_value={max_value}; pass "
            "the white level of the data (255 for uint8 images)"
        )
    dtype = torch.float64 if rgb.dtype == torch.float64 else torch.float32
    with _full_precision(rgb):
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
            low_c, high_c = contrast.min(), contrast.max()
            contrast = _safe_divide(contrast - low_c, high_c - low_c)
        return ((brightness + contrast) / 2).clamp(0.0, 1.0)  # [0, 1] also after rounding


# ----------------------------------------------------------------------------------------------------
# tokens -> maps
# ----------------------------------------------------------------------------------------------------
def tokens_to_map(tokens: Tensor, grid: tuple[int, int], *, prefix_tokens: int = 0) -> Tensor:
    """Drop the ``prefix_tokens`` (class and register tokens) and reshape patch tokens to maps, paper Eq. 1.

    Shape:
        - tokens: :math:`(B, P + H W, C)` with ``P = prefix_tokens`` and ``(H, W) = grid`` (row-major patches).
        - output: :math:`(B, C, H, W)`.

    Example:
        >>> tokens_to_map(torch.randn(2, 5 + 4 * 6, 32), (4, 6), prefix_tokens=5).shape
        torch.Size([2, 32, 4, 6])
    """
    if not isinstance(tokens, Tensor) or tokens.ndim != 3:
        shape = tuple(tokens.shape) if isinstance(tokens, Tensor) else type(tokens).__name__
        raise ValueError(f"tokens must have shape (B, P + H*W, C), got {shape}")

    def is_int(v: object) -> bool:  # Python or NumPy integers, not bools
        return isinstance(v, numbers.Integral) and not isinstance(v, (bool, np_bool))

    if len(grid) != 2 or not all(is_int(g) and g > 0 for g in grid):
        raise ValueError(f"grid must be two positive ints (H, W), got {grid!r}")
    if not is_int(prefix_tokens) or prefix_tokens < 0:
        raise ValueError(f"prefix_tokens must be a non-negative int, got {prefix_tokens!r}")
    grid, prefix_tokens = (int(grid[0]), int(grid[1])), int(prefix_tokens)
    height, width = grid
    expected = prefix_tokens + height * width
    if tokens.shape[1] != expected:
        raise ValueError(
            f"tokens has {tokens.shape[1]} tokens, expected prefix_tokens + H*W = {prefix_tokens} + "
            f"{height}*{width} = {expected} for grid {grid}"
        )
    return rearrange(tokens[:, prefix_tokens:], "b (h w) c -> b c h w", h=height, w=width)


# ----------------------------------------------------------------------------------------------------
# the combined objective, Eq. 3, 7, 12
# ----------------------------------------------------------------------------------------------------
@dataclass
class SupervisionOutput:
    """What :func:`hierarchical_loss` and ``HierarchicalSupervision`` return.

    Attributes:
        loss: scalar, differentiable: ``lambda_map * map_loss + lambda_cos * cos_loss + lambda_kl * kl_loss``,
            the alignment part of paper Eq. 12 (add it to the depth loss).
        map_loss: scalar, ``1/(N L) sum_n sum_l w_n L_corr^(n, l)`` (without its lambda; ``w_n`` = confidence under
            ``verification="weight"``, else 1). 0 when ``lambda_map == 0`` (not computed).
        cos_loss: scalar, the same average of ``L_cos`` (0 when ``lambda_cos == 0``).
        kl_loss: scalar, the same average of ``L_KL`` (0 when ``lambda_kl == 0``).
        per_layer: :math:`(L,)`, each layer's lambda-weighted term averaged over the batch;
            ``loss == per_layer.mean()``.
        confidence: :math:`(B,)` confidence used for verification, or None.
    """

    loss: Tensor
    map_loss: Tensor
    cos_loss: Tensor
    kl_loss: Tensor
    per_layer: Tensor
    confidence: Tensor | None = None

    def as_dict(self) -> dict[str, float]:
        """Plain floats for logging: loss, the three terms, ``layer_<i>`` and the mean confidence if any."""
        out = {
            "loss": float(self.loss.detach()),
            "map_loss": float(self.map_loss.detach()),
            "cos_loss": float(self.cos_loss.detach()),
            "kl_loss": float(self.kl_loss.detach()),
        }
        out.update({f"layer_{i}": float(v) for i, v in enumerate(self.per_layer.detach().tolist())})
        if self.confidence is not None:
            out["confidence"] = float(self.confidence.detach().float().mean())
        return out


def _check_lambda(value: float, name: str) -> None:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not value >= 0 or not math.isfinite(value):
        raise ValueError(f"{name} must be a non-negative finite number, got {value!r}")


def _check_loss_options(
    verification: str | None, corr_mode: str, temperature: float, lambda_map: float, lambda_cos: float, lambda_kl: float
) -> str | None:
    """Validate the options of :func:`hierarchical_loss`; returns ``verification`` with ``"none"`` read as None."""
    if verification == "none":
        verification = None
    _check_choice(verification, VERIFICATIONS, "verification")
    _check_choice(corr_mode, CORRELATION_MODES, "corr_mode")
    _check_temperature(temperature)
    for value, name in ((lambda_map, "lambda_map"), (lambda_cos, "lambda_cos"), (lambda_kl, "lambda_kl")):
        _check_lambda(value, name)
    if lambda_map == 0 and lambda_cos == 0 and lambda_kl == 0:
        raise ValueError(
            "lambda_map, lambda_cos and lambda_kl are all 0: the alignment loss would be a constant without a "
            "gradient; give at least one a positive weight (or do not use the supervision)"
        )
    return verification


def _latent_terms(
    pooled: list[tuple[Tensor, Tensor]], lambda_cos: float, lambda_kl: float, temperature: float
) -> list[tuple[str, float, Tensor]]:
    """The ``(L, B)`` cosine and KL terms (those with a positive lambda) of L pooled ``(B, C_l)`` pairs: one call
    of each loss for all layers of the same C (every layer of a ViT: one call in all), rows back in layer order."""
    groups: dict[int, list[int]] = {}
    for index, (s, _) in enumerate(pooled):
        groups.setdefault(s.shape[1], []).append(index)
    losses = []
    if lambda_cos > 0:
        losses.append(("cos", lambda_cos, lambda s, t: pooled_cosine_loss(s, t, reduction="none")))
    if lambda_kl > 0:
        losses.append(
            ("kl", lambda_kl, lambda s, t: temperature_kl_loss(s, t, temperature=temperature, reduction="none"))
        )
    batch, order = pooled[0][0].shape[0], [i for indices in groups.values() for i in indices]
    stacked = [
        (torch.cat([pooled[i][0] for i in indices]), torch.cat([pooled[i][1] for i in indices]))
        for indices in groups.values()
    ]
    terms = []
    for key, lam, loss in losses:
        values = torch.cat([loss(s, t) for s, t in stacked]).view(len(pooled), batch)
        if order != sorted(order):  # layers of different widths interleaved: put the rows back in layer order
            values = values[torch.tensor(order, device=values.device).argsort()]
        terms.append((key, lam, values))
    return terms


def hierarchical_loss(
    student_maps: Sequence[Tensor],
    teacher_maps: Sequence[Tensor],
    *,
    lambda_map: float = 0.5,
    lambda_cos: float = 1.0,
    lambda_kl: float = 0.1,
    temperature: float = 1.0,
    corr_mode: str = "columns",
    normalize: bool = True,
    confidence: Tensor | None = None,
    verification: str | None = "weight",
) -> SupervisionOutput:
    r"""The alignment objective of RGB-HS over L layers and N samples, paper Eq. 3, 7 and 12.

    .. math::
        \frac{1}{N L} \sum_{n=1}^{N} \sum_{l=1}^{L} w_n \big[\lambda^l L_{corr} + \lambda^g_1 L_{cos}
        + \lambda^g_2 L_{KL}\big]^{(n, l)}

    Verification (Eq. 11 and the sentence after it) by ``verification``:

    - ``"weight"`` (default): ``w_n = C_n``, sample n's terms are weighted by its RGB confidence;
    - ``"scale_student"``: the Method's literal ``F_THR <- C * F_THR`` before the losses (``w_n = 1``); note that
      with ``normalize=True`` the correlation and cosine terms are scale invariant, so only the KL term sees C;
    - ``"scale_teacher"``: the abstract's "weighting tokens from the RGB branch", ``F_RGB <- C * F_RGB``;
    - ``None`` (or ``"none"``): no verification. Without a ``confidence`` no verification is applied either.

    Args:
        student_maps: L thermal feature maps.
        teacher_maps: L RGB feature maps, each the shape of its student map (project and resize beforehand).
        lambda_map: :math:`\lambda^l` (Eq. 3).
        lambda_cos: :math:`\lambda^g_1` (Eq. 7).
        lambda_kl: :math:`\lambda^g_2` (Eq. 7).
        temperature: T of Eq. 6.
        corr_mode: ``mode`` of :func:`correlation_loss`.
        normalize: ``normalize`` of :func:`correlation_loss`.
        confidence: per-sample RGB confidence :math:`C_{RGB}` in [0, 1] (:func:`luminance_confidence`'s range).
            Its values are not inspected (no host synchronization; no batch can stop a training run): values
            outside [0, 1] are clamped to it (NaN stays NaN), and the clamped confidence is what ``weight``/``scale``
            use and what the output's ``confidence`` holds. ``HierarchicalSupervision`` compares a ``confidence=``
            of its first calls with [0, 1] and names a wrong one.
        verification: ``"weight"`` | ``"scale_student"`` | ``"scale_teacher"`` | None.

    Shape:
        - student_maps[l], teacher_maps[l]: :math:`(N, C_l, H_l, W_l)`; confidence: :math:`(N,)`.

    Returns:
        :class:`SupervisionOutput`.

    Example:
        >>> s = [torch.randn(2, 16, 4, 6, requires_grad=True) for _ in range(3)]
        >>> t = [torch.randn(2, 16, 4, 6) for _ in range(3)]
        >>> out = hierarchical_loss(s, t, confidence=torch.tensor([0.9, 0.2]))
        >>> out.loss.backward(); out.per_layer.shape
        torch.Size([3])
    """
    verification = _check_loss_options(verification, corr_mode, temperature, lambda_map, lambda_cos, lambda_kl)
    temperature = float(temperature)
    _check_bool(normalize, "normalize")
    if isinstance(student_maps, Tensor) or isinstance(teacher_maps, Tensor):
        raise ValueError("student_maps and teacher_maps must be sequences of (B, C, H, W) tensors, one per layer")
    student_maps, teacher_maps = list(student_maps), list(teacher_maps)
    if not student_maps or len(student_maps) != len(teacher_maps):
        raise ValueError(
            f"expected the same non-zero number of student and teacher maps, got {len(student_maps)} student "
            f"and {len(teacher_maps)} teacher maps"
        )
    for index, (s, t) in enumerate(zip(student_maps, teacher_maps, strict=True)):
        try:
            _check_pair(s, t, min_ndim=4, max_ndim=4, layout="(B, C, H, W)")
        except ValueError as error:
            raise ValueError(f"layer {index}: {error}") from None
        if s.shape[0] != student_maps[0].shape[0]:
            raise ValueError(
                f"every layer must have the same batch size, layer 0 has {student_maps[0].shape[0]} and "
                f"layer {index} has {s.shape[0]}"
            )
    batch = student_maps[0].shape[0]
    dtype = _compute_dtype(*student_maps, *teacher_maps)
    device = student_maps[0].device

    if confidence is not None:
        _check_float(confidence, "confidence")
        if confidence.shape != (batch,):
            raise ValueError(f"confidence must have shape (B,) = ({batch},), got {tuple(confidence.shape)}")
        # clamped, never inspected: a check of the values would be a host sync on every call and would let one
        # batch stop a run; outside [0, 1] the weighted loss could go negative (NaN stays NaN and propagates)
        confidence = confidence.detach().to(device=device, dtype=dtype).clamp(0.0, 1.0)
    mode = verification if confidence is not None else None
    weight = confidence if mode == "weight" else None
    scale = confidence.view(-1, 1, 1, 1) if mode in ("scale_student", "scale_teacher") else None

    correlations, pooled = [], []
    with _full_precision(student_maps[0]):
        for s, t in zip(student_maps, teacher_maps, strict=True):
            s, t = s.to(dtype), t.to(dtype)
            if mode == "scale_student":
                s = s * scale
            elif mode == "scale_teacher":
                t = t * scale
            if lambda_map > 0:
                correlations.append(correlation_loss(s, t, mode=corr_mode, normalize=normalize, reduction="none"))
            if lambda_cos > 0 or lambda_kl > 0:
                pooled.append((global_pool(s), global_pool(t)))  # Eq. 4, shared by both latent terms
        # (L, B) per term and lambda; the latent terms of all layers in one call (they are per-row functions)
        terms = []
        if correlations:
            terms.append(("map", lambda_map, torch.stack(correlations)))
        if pooled:
            terms += _latent_terms(pooled, lambda_cos, lambda_kl, temperature)
        count = batch * len(student_maps)
        sums, combined = {}, None
        for key, lam, values in terms:
            if weight is not None:
                values = values * weight
            sums[key] = values.sum() / count
            combined = lam * values if combined is None else combined.add(values, alpha=lam)
        per_layer_t = combined.mean(dim=1)
    zero = torch.zeros((), dtype=dtype, device=device)
    return SupervisionOutput(
        loss=per_layer_t.mean(),
        map_loss=sums.get("map", zero),
        cos_loss=sums.get("cos", zero),
        kl_loss=sums.get("kl", zero),
        per_layer=per_layer_t,
        confidence=confidence,
    )
