"""``nn.Module`` wrappers of the functional alignment losses (kornia style: the module stores options, the function
computes)."""

from __future__ import annotations

from torch import Tensor, nn

from . import functional as F
from ._checks import CORRELATION_MODES, POOLS, REDUCTIONS, check_bool, check_choice, check_temperature

__all__ = ["CorrelationLoss", "PooledCosineLoss", "TemperatureKLLoss"]


class CorrelationLoss(nn.Module):
    """Map-level correlation (Gram) loss, paper Eq. 2; see :func:`thermo_distill.functional.correlation_loss`.

    Shape:
        - student, teacher: :math:`(B, C, H, W)`; weight: :math:`(B,)`.
        - output: :math:`(B,)` for ``reduction="none"``, else a scalar.

    Example:
        >>> loss = CorrelationLoss(mode="rows")
        >>> s, t = torch.randn(2, 8, 4, 6, requires_grad=True), torch.randn(2, 8, 4, 6)
        >>> loss(s, t).backward()
    """

    def __init__(self, *, mode: str = "columns", normalize: bool = True, reduction: str = "mean") -> None:
        super().__init__()
        check_choice(mode, CORRELATION_MODES, "mode")
        check_bool(normalize, "normalize")
        check_choice(reduction, REDUCTIONS, "reduction")
        self.mode, self.normalize, self.reduction = mode, normalize, reduction

    def forward(self, student: Tensor, teacher: Tensor, weight: Tensor | None = None) -> Tensor:
        return F.correlation_loss(
            student,
            teacher,
            mode=self.mode,
            normalize=self.normalize,
            reduction=self.reduction,
            weight=weight,
        )

    def extra_repr(self) -> str:
        return f"mode={self.mode!r}, normalize={self.normalize}, reduction={self.reduction!r}"


class PooledCosineLoss(nn.Module):
    """Latent-level cosine loss on globally pooled features, paper Eq. 4-5; see
    :func:`thermo_distill.functional.pooled_cosine_loss`.

    Shape:
        - student, teacher: :math:`(B, C, *)`; weight: :math:`(B,)`.
        - output: :math:`(B,)` for ``reduction="none"``, else a scalar.

    Example:
        >>> PooledCosineLoss()(torch.randn(2, 8, 4, 6), torch.randn(2, 8, 4, 6)).shape
        torch.Size([])
    """

    def __init__(self, *, pool: str = "max", reduction: str = "mean") -> None:
        super().__init__()
        check_choice(pool, POOLS, "pool")
        check_choice(reduction, REDUCTIONS, "reduction")
        self.pool, self.reduction = pool, reduction

    def forward(self, student: Tensor, teacher: Tensor, weight: Tensor | None = None) -> Tensor:
        return F.pooled_cosine_loss(student, teacher, pool=self.pool, reduction=self.reduction, weight=weight)

    def extra_repr(self) -> str:
        return f"pool={self.pool!r}, reduction={self.reduction!r}"


class TemperatureKLLoss(nn.Module):
    """Latent-level KL loss with temperature, paper Eq. 6; see :func:`thermo_distill.functional.temperature_kl_loss`.

    Shape:
        - student, teacher: :math:`(B, C, *)`; weight: :math:`(B,)`.
        - output: :math:`(B,)` for ``reduction="none"``, else a scalar.

    Example:
        >>> TemperatureKLLoss(temperature=2.0)(torch.randn(2, 8, 4, 6), torch.randn(2, 8, 4, 6)).shape
        torch.Size([])
    """

    def __init__(
        self,
        *,
        temperature: float = 1.0,
        pool: str = "max",
        reduction: str = "mean",
        t_squared: bool = False,
    ) -> None:
        super().__init__()
        temperature = check_temperature(temperature)
        check_bool(t_squared, "t_squared")
        check_choice(pool, POOLS, "pool")
        check_choice(reduction, REDUCTIONS, "reduction")
        self.temperature, self.pool, self.reduction, self.t_squared = temperature, pool, reduction, t_squared

    def forward(self, student: Tensor, teacher: Tensor, weight: Tensor | None = None) -> Tensor:
        return F.temperature_kl_loss(
            student,
            teacher,
            temperature=self.temperature,
            pool=self.pool,
            reduction=self.reduction,
            weight=weight,
            t_squared=self.t_squared,
        )

    def extra_repr(self) -> str:
        return (
            f"temperature={self.temperature}, pool={self.pool!r}, reduction={self.reduction!r}, "
            f"t_squared={self.t_squared}"
        )
