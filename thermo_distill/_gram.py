"""The Gram engine of the correlation loss (paper Eq. 2): ``||X^T X - Y^T Y||_F^2`` per channel map, with the
unit maps formed in float64, the difference kept exact where the maps nearly agree, no matrix larger than the map,
chunks for large inputs, and a closed-form backward (see :class:`GramDifference`)."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ._numerics import full_precision, pow2_scale, safe_divide, safe_norm

__all__ = ["GramDifference", "gram_difference_autograd", "MAP_DIMS"]

MAP_DIMS = (-2, -1)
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
    inverse = torch.linalg.vector_norm(x, dim=MAP_DIMS, keepdim=True).reciprocal_()
    return inverse.nan_to_num_(nan=math.nan, posinf=0.0)


def _map_dot(a: Tensor, b: Tensor) -> Tensor:
    """``<a, b>`` over the last two dims, ``(..., H, W)`` -> ``(..., 1, 1)``."""
    return (a * b).sum(dim=MAP_DIMS, keepdim=True)


def _float64_sum_and_difference(x: Tensor, y: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """float64 maps ``(N, H, W)``: ``S = X + Y``, ``D = X - Y`` of the unit maps by the exact-difference form after
    power-of-two rescaling, and ``1/|x|``, ``1/|y|`` ``(N, 1, 1)`` (see :class:`GramDifference`)."""
    a_x, a_y = pow2_scale(x, MAP_DIMS), pow2_scale(y, MAP_DIMS)
    x, y = x * a_x, y * a_y
    norm_x = torch.linalg.vector_norm(x, dim=MAP_DIMS, keepdim=True)
    norm_y = torch.linalg.vector_norm(y, dim=MAP_DIMS, keepdim=True)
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


def gram_difference_autograd(x: Tensor, y: Tensor, mode: str, normalize: bool) -> Tensor:
    """``||X^T X - Y^T Y||_F^2`` per map in plain differentiable float64 ops (the S/D form, no matrix larger than
    ``min(R, K)^2``): what :class:`GramDifference` differentiates through when a second derivative is asked for."""
    x, y = x.to(torch.float64), y.to(torch.float64)
    if normalize:
        x = x * pow2_scale(x, MAP_DIMS)  # a locally constant exact factor: no gradient lost
        y = y * pow2_scale(y, MAP_DIMS)
        x = safe_divide(x, safe_norm(x, MAP_DIMS))
        y = safe_divide(y, safe_norm(y, MAP_DIMS))
    s_m, d_m = _as_matrices(x + y, mode), _as_matrices(x - y, mode)
    if s_m.shape[-1] <= s_m.shape[-2]:
        a = torch.matmul(s_m.transpose(-2, -1), d_m)
        return ((a + a.transpose(-2, -1)) / 2).square().sum(dim=(-2, -1))
    p = torch.matmul(s_m, s_m.transpose(-2, -1))
    e = torch.matmul(d_m, d_m.transpose(-2, -1))
    q = torch.matmul(d_m, s_m.transpose(-2, -1))
    return ((p * e).sum(dim=(-2, -1)) + (q * q.transpose(-2, -1)).sum(dim=(-2, -1))) / 2


class GramDifference(torch.autograd.Function):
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
    :func:`gram_difference_autograd` of the same value instead of the closed form, from the saved inputs.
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
            value = m.square().sum(dim=MAP_DIMS)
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
            value = m.square().sum(dim=MAP_DIMS)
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
        twice_value = torch.addcmul(p * e, q, q.transpose(-2, -1)).sum(dim=MAP_DIMS, keepdim=True)
        if mode == "rows":  # S, D kept in the maps' layout: the backward multiplies them from the other side
            s_m, d_m = s, d
        ctx.save_for_backward(x, y, s_m, d_m, p, e, q, inv_x, inv_y, twice_value)
        return twice_value.view(-1) / 2

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[Tensor | None, Tensor | None, None, None]:
        # a backward called inside an autocast region runs in it (CPU: on the caller's thread): without this, bmm
        # would go to bf16/fp16 and the in-place baddbmm_ on its result would refuse the float32 operands
        with full_precision(grad):
            if torch.is_grad_enabled():
                return GramDifference._differentiable_backward(ctx, grad)
            return GramDifference._closed_form_backward(ctx, grad)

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
        value = gram_difference_autograd(x, y, ctx.mode, ctx.normalize)
        grads = iter(torch.autograd.grad(value, need, grad.to(value.dtype), create_graph=True, allow_unused=True))
        out = [next(grads).to(t.dtype) if n else None for t, n in zip((x, y), ctx.needs_input_grad[:2], strict=True)]
        return out[0], out[1], None, None
