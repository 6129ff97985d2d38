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
from collections.abc import Sequence
from contextlib import contextmanager
from dataclasses import dataclass

import torch
from einops import rearrange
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
# Below this squared norm a map counts as zero: its normalized version is zero instead of 0/0.
_TINY_SQUARED_NORM = 1e-24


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
    if student.shape != teacher.shape:
        raise ValueError(
            f"student and teacher must have the same shape {layout}, got student {tuple(student.shape)} "
            f"and teacher {tuple(teacher.shape)}"
        )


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
    """Disable autocast for ``x``'s device so matmuls and reductions below really run in float32/64."""
    with torch.autocast(device_type=x.device.type, enabled=False):
        yield


def _reduce(per_sample: Tensor, reduction: str, weight: Tensor | None) -> Tensor:
    if weight is not None:
        per_sample = per_sample * weight.to(per_sample.dtype)
    if reduction == "none":
        return per_sample
    if reduction == "sum":
        return per_sample.sum()
    return per_sample.mean()


def _safe_norm(x: Tensor, dims: tuple[int, ...]) -> Tensor:
    """Euclidean norm over ``dims`` (kept), exactly 0 for a zero input and with a zero (not NaN) gradient there."""
    squared = x.square().sum(dim=dims, keepdim=True)
    nonzero = squared > _TINY_SQUARED_NORM
    return torch.where(nonzero, torch.where(nonzero, squared, 1.0).sqrt(), 0.0)


def _safe_divide(num: Tensor, den: Tensor) -> Tensor:
    """``num / den`` where ``den`` > 0, else 0 (the normalized version of a zero map is the zero map)."""
    positive = den > 0
    return torch.where(positive, num / torch.where(positive, den, 1.0), 0.0)


# ----------------------------------------------------------------------------------------------------
# map-level alignment: correlation (Gram) loss, Eq. 2
# ----------------------------------------------------------------------------------------------------
def _inverse(norm: Tensor) -> Tensor:
    """``1 / norm`` where ``norm > 0``, else 0 (the normalized version of a zero map is the zero map)."""
    positive = norm > 0
    return torch.where(positive, 1.0 / torch.where(positive, norm, 1.0), 0.0)


def _map_dot(a: Tensor, b: Tensor) -> Tensor:
    """``<a, b>`` over the last two dims, ``(..., H, W)`` -> ``(..., 1, 1)``."""
    return (a * b).sum(dim=(-2, -1), keepdim=True)


def _sum_and_difference(x: Tensor, y: Tensor, normalize: bool) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``S = X + Y``, ``D = X - Y`` of the (optionally unit-normalized) contiguous maps ``(..., H, W)``, and the
    per-map inverse norms ``1/|x|``, ``1/|y|`` (0 for a zero map; 1 without normalization).

    When the maps nearly agree, forming ``x/|x|`` and ``y/|y|`` and subtracting loses the digits that matter: each
    unit map carries the rounding error of its norm, coherent over the whole map and of the order of D itself at a
    relative difference of 1e-4. So D is built from the exact difference ``x - y`` instead:
    ``D = (x - y)/|x| + y (1/|x| - 1/|y|)`` with ``1/|x| - 1/|y| = -<x - y, x + y> / (|x| |y| (|x| + |y|))``.
    Where a map is zero the coefficients reduce to the plain difference of the unit maps (one of them is zero).
    """
    if not normalize:
        one = torch.ones((), dtype=x.dtype, device=x.device)
        return x + y, x - y, one, one
    inv_x = _inverse(torch.linalg.vector_norm(x, dim=(-2, -1), keepdim=True))
    inv_y = _inverse(torch.linalg.vector_norm(y, dim=(-2, -1), keepdim=True))
    d = x - y
    both = (inv_x > 0) & (inv_y > 0)
    gap_num = -(_map_dot(d, x) + _map_dot(d, y))
    gap = torch.where(both, gap_num * inv_x * inv_y / torch.where(both, 1 / inv_x + 1 / inv_y, 1.0), 0.0)
    # x = 0: D = -y/|y| = (x - y)/|y|;  y = 0: D = x/|x| = (x - y)/|x|;  both 0: D = 0.
    d = d.mul_(torch.where(inv_x > 0, inv_x, inv_y)).addcmul_(y, gap)
    s = torch.addcmul(d, y, 2 * inv_y)  # X + Y = D + 2Y
    return s, d, inv_x, inv_y


def _as_matrices(t: Tensor, mode: str) -> Tensor:
    """The ``R x K`` matrices whose ``K x K`` Gram the mode compares: columns (H, W), rows (W, H), positions (1, HW)."""
    if mode == "rows":
        return t.transpose(-2, -1)
    if mode == "positions":
        return t.flatten(-2).unsqueeze(-2)
    return t


def _eye_like(m: Tensor) -> Tensor:
    return torch.eye(m.shape[-1], dtype=m.dtype, device=m.device)


def _two_products(
    a: Tensor, u: Tensor, b: Tensor, v: Tensor, shift: Tensor | None, scale: Tensor, sign_b: int = 1
) -> Tensor:
    """``(scale * (a + shift I)) @ u + (scale * (b + sign_b * shift I)) @ v`` for batches of small square ``a``, ``b``
    (modified in place) and ``R x K`` matrices ``u``, ``v``, without a map-sized temporary for the sum."""
    if shift is not None:
        a.diagonal(dim1=-2, dim2=-1).add_(shift[..., 0])
        b.diagonal(dim1=-2, dim2=-1).add_(sign_b * shift[..., 0])
    a, b = a.mul_(scale), b.mul_(scale)
    batch = u.shape[:-2]
    out = torch.baddbmm(
        torch.bmm(a.reshape(-1, *a.shape[-2:]), u.reshape(-1, *u.shape[-2:])),
        b.reshape(-1, *b.shape[-2:]),
        v.reshape(-1, *v.shape[-2:]),
    )
    return out.reshape(*batch, *out.shape[-2:])


class _GramDifference(torch.autograd.Function):
    """Per channel map ``||X^T X - Y^T Y||_F^2``, maps ``(B, C, H, W)`` -> ``(B, C)``; X are the ``R x K`` matrices
    of ``mode`` and the Gram matrices ``K x K``.

    With ``S = X + Y`` and ``D = X - Y``: ``M = X^T X - Y^T Y = (S^T D + D^T S)/2``, so every term is proportional
    to D (the expansion into three Gram norms cancels catastrophically when the maps agree). No matrix larger than
    ``min(R, K)^2`` is formed: for ``K > R``, ``||M||^2 = (<P, E> + <Q, Q^T>)/2`` with the ``R x R`` products
    ``P = S S^T``, ``E = D D^T``, ``Q = D S^T``.

    The gradient is the closed form ``dL/dX = 4 X M``, ``dL/dY = -4 Y M``, projected for the normalization
    (``g_x = (g_X - X <X, g_X>)/|x|`` with ``<X, X M> = c_x = <X^T X, M>`` and ``c_y = c_x - L``):

    - ``K <= R``: ``g_x = x (4 g / |x|^2) (M - c_x I)`` and ``g_y = -y (4 g / |y|^2) (M - c_y I)``; saved for it:
      the inputs and the small ``K x K`` matrix M;
    - ``K > R``: ``4 X M = (P + Q) D + (Q^T + E) S``, ``4 Y M = (P - Q) D + (Q^T - E) S``, ``c_x = <P + Q^T, Q + E>/4``;
      saved: S, D (what the naive form saves as the normalized maps) and the ``R x R`` products.
    """

    @staticmethod
    def forward(ctx, x: Tensor, y: Tensor, mode: str, normalize: bool) -> Tensor:
        s, d, inv_x, inv_y = _sum_and_difference(x.contiguous(), y.contiguous(), normalize)
        s_m, d_m = _as_matrices(s, mode), _as_matrices(d, mode)
        rows, cols = s_m.shape[-2], s_m.shape[-1]
        ctx.mode, ctx.small_gram, ctx.input_shape = mode, cols <= rows, x.shape
        if ctx.small_gram:
            a = torch.matmul(s_m.transpose(-2, -1), d_m)  # (K, K)
            m = (a + a.transpose(-2, -1)) / 2
            value = m.square().sum(dim=(-2, -1))
            c_x = c_y = None
            if normalize:
                x_m = _as_matrices(x, mode)
                c_x = (torch.matmul(x_m.transpose(-2, -1), x_m) * m).sum(dim=(-2, -1), keepdim=True) * inv_x.square()
                c_y = c_x - value[..., None, None]
            ctx.save_for_backward(x, y, m, inv_x, inv_y, c_x, c_y)
            return value
        p = torch.matmul(s_m, s_m.transpose(-2, -1))  # (R, R)
        e = torch.matmul(d_m, d_m.transpose(-2, -1))
        q = torch.matmul(d_m, s_m.transpose(-2, -1))
        qt = q.transpose(-2, -1)
        value = ((p * e).sum(dim=(-2, -1)) + (q * qt).sum(dim=(-2, -1))) / 2
        c_x = c_y = None
        if normalize:
            # c_x = <P + Q^T, Q + E>/4 = (<P + E, Q> + <P, E> + <Q^T, Q>)/4, the last two being 2L (E is symmetric)
            c_x = (((p + e) * q).sum(dim=(-2, -1), keepdim=True) + 2 * value[..., None, None]) / 4
            c_y = c_x - value[..., None, None]
        ctx.save_for_backward(s_m, d_m, p, e, q, inv_x, inv_y, c_x, c_y)
        return value

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: Tensor) -> tuple[Tensor | None, Tensor | None, None, None]:
        mode, need_x, need_y = ctx.mode, ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        g = grad[..., None, None]
        g_x = g_y = None
        if ctx.small_gram:
            x, y, m, inv_x, inv_y, c_x, c_y = ctx.saved_tensors
            eye = _eye_like(m)
            if need_x:
                coef = 4 * g * m if c_x is None else (4 * g * inv_x.square()) * (m - c_x * eye)
                g_x = torch.matmul(_as_matrices(x, mode), coef)
            if need_y:
                coef = -4 * g * m if c_y is None else (-4 * g * inv_y.square()) * (m - c_y * eye)
                g_y = torch.matmul(_as_matrices(y, mode), coef)
        else:
            s_m, d_m, p, e, q, inv_x, inv_y, c_x, c_y = ctx.saved_tensors
            qt = q.transpose(-2, -1)
            if need_x:
                # scale * ((P + Q - 2 c_x I) D + (Q^T + E - 2 c_x I) S)
                g_x = _two_products(p + q, d_m, qt + e, s_m, None if c_x is None else -2 * c_x, g * inv_x)
            if need_y:
                # -scale * ((P - Q + 2 c_y I) D + (Q^T - E - 2 c_y I) S)
                g_y = _two_products(p - q, d_m, qt - e, s_m, None if c_y is None else 2 * c_y, -g * inv_y, -1)
        if mode == "rows":
            g_x = None if g_x is None else g_x.transpose(-2, -1)
            g_y = None if g_y is None else g_y.transpose(-2, -1)
        elif mode == "positions":
            g_x = None if g_x is None else g_x.reshape(ctx.input_shape)
            g_y = None if g_y is None else g_y.reshape(ctx.input_shape)
        return g_x, g_y, None, None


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
    _check_choice(reduction, REDUCTIONS, "reduction")
    _check_weight(weight, student.shape[0])
    dtype = _compute_dtype(student, teacher)
    with _full_precision(student):
        per_sample = _GramDifference.apply(student.to(dtype), teacher.to(dtype), mode, normalize).mean(dim=1)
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
    vector has cosine 0 with anything (loss 1), never NaN.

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
        cosine = (_safe_divide(s, _safe_norm(s, dims)) * _safe_divide(t, _safe_norm(t, dims))).sum(dim=-1)
        return _reduce(1.0 - cosine, reduction, weight)


def _check_temperature(temperature: float) -> None:
    if isinstance(temperature, bool) or not isinstance(temperature, (int, float)):
        raise ValueError(f"temperature must be a positive number, got {temperature!r}")
    if not (temperature > 0 and math.isfinite(temperature)):
        raise ValueError(f"temperature must be a positive finite number, got {temperature}")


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
    _check_temperature(temperature)
    _check_choice(pool, POOLS, "pool")
    _check_choice(reduction, REDUCTIONS, "reduction")
    _check_weight(weight, student.shape[0])
    with _full_precision(student):
        s, t = _pooled_pair(student, teacher, pool)
        log_p_student = torch.log_softmax(s / temperature, dim=-1)
        log_p_teacher = torch.log_softmax(t / temperature, dim=-1)
        # exp(log p) * (log p - log q): finite even where p underflows to 0 (0 * finite).
        kl = (log_p_teacher.exp() * (log_p_teacher - log_p_student)).sum(dim=-1)
        if t_squared:
            kl = kl * temperature**2
        return _reduce(kl, reduction, weight)


# ----------------------------------------------------------------------------------------------------
# verification: brightness-contrast confidence, Eq. 8-11
# ----------------------------------------------------------------------------------------------------
def luminance_confidence(rgb: Tensor, *, max_value: float = 255.0, contrast_norm: str = "max") -> Tensor:
    r"""Brightness-contrast confidence of RGB images, paper Eq. 8-11, in [0, 1].

    ``Y = 0.2126 R + 0.7152 G + 0.0722 B`` on ``rgb / max_value``; ``C_BT = mean(Y)``; ``C_CT = std(Y)``
    (population); ``C = (C_BT + C_CT) / 2``. The paper normalizes ``C_CT`` "into [0, 1]" without saying how:

    - ``"max"`` (default): divide by 0.5, the largest standard deviation values in [0, 1] can have; per image, so an
      image's confidence does not depend on the rest of its batch;
    - ``"batch"``: min-max over the batch (a batch whose contrasts are all equal, e.g. B = 1, maps them to 0);
    - ``"none"``: the raw standard deviation (in [0, 0.5]).

    A black image gives 0, a white one 0.5, a half-black half-white one 0.75.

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
    if not (max_value > 0 and math.isfinite(max_value)):
        raise ValueError(f"max_value must be a positive finite number, got {max_value}")
    _check_choice(contrast_norm, CONTRAST_NORMS, "contrast_norm")
    if not _is_compiling() and rgb.numel() > 0:
        low, high = torch.aminmax(rgb.detach())
        if low < 0:
            raise ValueError(
                f"rgb must hold raw intensities in [0, {max_value}], got a minimum of {low.item():.4g}; "
                "undo mean/std normalization first"
            )
        if high > max_value * (1 + 1e-3):
            raise ValueError(
                f"rgb must hold raw intensities in [0, {max_value}], got a maximum of {high.item():.4g}; "
                "pass the right max_value (255 for 8-bit images, 1.0 for images in [0, 1])"
            )
    dtype = torch.float64 if rgb.dtype == torch.float64 else torch.float32
    with _full_precision(rgb):
        unit = rgb.to(dtype) / max_value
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
        return (brightness + contrast) / 2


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
    if len(grid) != 2 or not all(isinstance(g, int) and not isinstance(g, bool) and g > 0 for g in grid):
        raise ValueError(f"grid must be two positive ints (H, W), got {grid!r}")
    if isinstance(prefix_tokens, bool) or not isinstance(prefix_tokens, int) or prefix_tokens < 0:
        raise ValueError(f"prefix_tokens must be a non-negative int, got {prefix_tokens!r}")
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
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value >= 0 or not math.isfinite(value):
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
    return verification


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
        confidence: per-sample RGB confidence :math:`C_{RGB}` (:func:`luminance_confidence`).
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
        confidence = confidence.detach().to(device=device, dtype=dtype)
    mode = verification if confidence is not None else None
    weight = confidence if mode == "weight" else None
    scale = confidence.view(-1, 1, 1, 1) if mode in ("scale_student", "scale_teacher") else None

    zero = torch.zeros((), dtype=dtype, device=device)
    sums = {"map": zero, "cos": zero, "kl": zero}
    per_layer = []
    with _full_precision(student_maps[0]):
        for s, t in zip(student_maps, teacher_maps, strict=True):
            s, t = s.to(dtype), t.to(dtype)
            if mode == "scale_student":
                s = s * scale
            elif mode == "scale_teacher":
                t = t * scale
            layer = {}
            if lambda_map > 0:
                layer["map"] = correlation_loss(s, t, mode=corr_mode, normalize=normalize, reduction="none")
            if lambda_cos > 0 or lambda_kl > 0:
                s_pooled, t_pooled = global_pool(s), global_pool(t)  # Eq. 4, shared by both latent terms
                if lambda_cos > 0:
                    layer["cos"] = pooled_cosine_loss(s_pooled, t_pooled, reduction="none")
                if lambda_kl > 0:
                    layer["kl"] = temperature_kl_loss(s_pooled, t_pooled, temperature=temperature, reduction="none")
            lambdas = {"map": lambda_map, "cos": lambda_cos, "kl": lambda_kl}
            combined = torch.zeros(batch, dtype=dtype, device=device)
            for key, values in layer.items():
                if weight is not None:
                    values = values * weight
                sums[key] = sums[key] + values.sum()
                combined = combined + lambdas[key] * values
            per_layer.append(combined.mean())
    count = batch * len(student_maps)
    per_layer_t = torch.stack(per_layer)
    return SupervisionOutput(
        loss=per_layer_t.mean(),
        map_loss=sums["map"] / count,
        cos_loss=sums["cos"] / count,
        kl_loss=sums["kl"] / count,
        per_layer=per_layer_t,
        confidence=confidence,
    )
