"""Pure tensor functions of RGB-HS: the alignment losses, the verification confidence and token helpers.

(``luminance_confidence`` is defined beside its module in :mod:`thermo_distill.verification`.)

Every function here is stateless and differentiable. Equation numbers refer to the Method section of the
paper (RGB-HS, "Repurposing RGB-based Foundation Model for Depth Estimation on Thermal Images Using
Hierarchical Supervision"); ``docs/method.md`` maps each equation to the arguments that compute it.

Numerics. The losses compute in float32 (float64 when an input is float64) with autocast disabled, so fp16/bf16
inputs and ``torch.autocast`` regions give float32 results; norms and divisions are guarded so that all-zero maps
and black images give finite values and finite gradients.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from einops import rearrange
from torch import Tensor

# The option sets and bounds the functions accept, public here (MIN_TEMPERATURE, CORRELATION_MODES...).
from ._checks import CONTRAST_NORMS as CONTRAST_NORMS
from ._checks import CORRELATION_MODES as CORRELATION_MODES
from ._checks import MIN_TEMPERATURE as MIN_TEMPERATURE
from ._checks import POOLS as POOLS
from ._checks import REDUCTIONS as REDUCTIONS
from ._checks import VERIFICATIONS as VERIFICATIONS
from ._checks import (
    check_bool,
    check_choice,
    check_float,
    check_loss_options,
    check_pair,
    check_temperature,
    check_weight,
    is_int,
)
from ._gram import GramDifference
from ._numerics import compute_dtype, full_precision, pow2_scale, reduce, safe_divide, safe_norm
from .verification import luminance_confidence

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


# ----------------------------------------------------------------------------------------------------
# map-level alignment: correlation (Gram) loss, Eq. 2 (the engine: _gram.py)
# ----------------------------------------------------------------------------------------------------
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
    check_pair(student, teacher, min_ndim=4, max_ndim=4, layout="(B, C, H, W)")
    check_choice(mode, CORRELATION_MODES, "mode")
    check_bool(normalize, "normalize")
    check_choice(reduction, REDUCTIONS, "reduction")
    check_weight(weight, student.shape[0])
    dtype = compute_dtype(student, teacher)
    batch, channels, height, width = student.shape
    with full_precision(student):
        maps = (student.to(dtype).reshape(-1, height, width), teacher.to(dtype).reshape(-1, height, width))
        per_sample = GramDifference.apply(*maps, mode, normalize).view(batch, channels).mean(dim=1)
        return reduce(per_sample, reduction, weight)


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
    check_choice(pool, POOLS, "pool")
    if x.ndim < 2:
        raise ValueError(f"x must have shape (B, C, *spatial), got {x.ndim}-D shape {tuple(x.shape)}")
    if x.ndim == 2:
        return x
    flat = x.flatten(2)
    # max(dim) rather than amax: its backward scatters into one position per channel (ties: the first), several
    # times faster than amax's, which spreads the gradient over all tied positions with map-sized masks.
    return flat.max(dim=-1).values if pool == "max" else flat.mean(dim=-1)


def _pooled_pair(student: Tensor, teacher: Tensor, pool: str) -> tuple[Tensor, Tensor]:
    dtype = compute_dtype(student, teacher)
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
    check_pair(student, teacher, min_ndim=2, max_ndim=None, layout="(B, C, *spatial)")
    check_choice(pool, POOLS, "pool")
    check_choice(reduction, REDUCTIONS, "reduction")
    check_weight(weight, student.shape[0])
    with full_precision(student):
        s, t = _pooled_pair(student, teacher, pool)
        dims = (-1,)
        # rescale by a power of two near the max-abs before squaring: the cosine of 1e-25- or 1e18-sized vectors
        s, t = s * pow2_scale(s, dims), t * pow2_scale(t, dims)
        cosine = (safe_divide(s, safe_norm(s, dims)) * safe_divide(t, safe_norm(t, dims))).sum(dim=-1)
        # 1 - cos is in [0, 2]; rounding can give -1.2e-7 for parallel vectors (clamp keeps NaN)
        return reduce((1.0 - cosine).clamp(0.0, 2.0), reduction, weight)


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
    check_pair(student, teacher, min_ndim=2, max_ndim=None, layout="(B, C, *spatial)")
    temperature = check_temperature(temperature)
    check_bool(t_squared, "t_squared")
    check_choice(pool, POOLS, "pool")
    check_choice(reduction, REDUCTIONS, "reduction")
    check_weight(weight, student.shape[0])
    with full_precision(student):
        s, t = _pooled_pair(student, teacher, pool)
        log_p_student = torch.log_softmax(s / temperature, dim=-1)
        log_p_teacher = torch.log_softmax(t / temperature, dim=-1)
        # exp(log p) * (log p - log q): finite even where p underflows to 0 (0 * finite).
        kl = (log_p_teacher.exp() * (log_p_teacher - log_p_student)).sum(dim=-1)
        kl = kl.clamp_min(0.0)  # KL >= 0; rounding can give -9.5e-8 for equal inputs (clamp keeps NaN)
        if t_squared:
            kl = kl * temperature**2
        return reduce(kl, reduction, weight)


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
    verification = check_loss_options(verification, corr_mode, temperature, lambda_map, lambda_cos, lambda_kl)
    temperature = float(temperature)
    check_bool(normalize, "normalize")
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
            check_pair(s, t, min_ndim=4, max_ndim=4, layout="(B, C, H, W)")
        except ValueError as error:
            raise ValueError(f"layer {index}: {error}") from None
        if s.shape[0] != student_maps[0].shape[0]:
            raise ValueError(
                f"every layer must have the same batch size, layer 0 has {student_maps[0].shape[0]} and "
                f"layer {index} has {s.shape[0]}"
            )
    batch = student_maps[0].shape[0]
    dtype = compute_dtype(*student_maps, *teacher_maps)
    device = student_maps[0].device

    if confidence is not None:
        check_float(confidence, "confidence")
        if confidence.shape != (batch,):
            raise ValueError(f"confidence must have shape (B,) = ({batch},), got {tuple(confidence.shape)}")
        # clamped, never inspected: a check of the values would be a host sync on every call and would let one
        # batch stop a run; outside [0, 1] the weighted loss could go negative (NaN stays NaN and propagates)
        confidence = confidence.detach().to(device=device, dtype=dtype).clamp(0.0, 1.0)
    mode = verification if confidence is not None else None
    weight = confidence if mode == "weight" else None
    scale = confidence.view(-1, 1, 1, 1) if mode in ("scale_student", "scale_teacher") else None

    correlations, pooled = [], []
    with full_precision(student_maps[0]):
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
