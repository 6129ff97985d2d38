"""What the core agrees across the ranks of a process group, and what it reads of FSDP2-sharded modules: every use
of ``torch.distributed`` in the core in one place.

- :func:`global_bounds`: the ``(min, max)`` of a tensor over every rank's part of the batch, so that a decision
  taken on them (the first-batches range check) is the same on every rank, and the one a single process on the
  whole batch would take;
- :func:`on_every_rank`: whether a test holds on every rank's part of the batch (so that it, too, decides alike);
- :func:`global_extremum`: the differentiable min or max of a per-sample statistic over the global batch
  (``contrast_norm="batch"``);
- :func:`is_sharded`: whether a module holds FSDP2 ``DTensor`` parameters (which it can only be called with inside
  its owner's forward, where FSDP2 has gathered them whole).

Without an initialized process group (or with one rank) nothing here communicates. With one, each function is a
collective: every rank of the group must call it, in the same order (as every rank runs the training step).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

__all__ = ["WORLD", "check_group", "group_size", "global_bounds", "on_every_rank", "global_extremum", "is_sharded"]

# The default group argument: the default process group when one is initialized, else no communication.
WORLD = "world"


def _dist() -> Any:
    import torch.distributed as dist

    return dist if dist.is_available() and dist.is_initialized() else None


def _resolve(group: Any) -> Any:
    """``None`` (this process alone), ``WORLD`` (the default group) or a ``ProcessGroup``: the group to reduce over,
    or None when there is nothing to reduce over (no process group, one rank)."""
    if group is None:
        return None
    dist = _dist()
    if dist is None:
        return None
    resolved = dist.group.WORLD if isinstance(group, str) and group == WORLD else group
    return resolved if dist.get_world_size(resolved) > 1 else None


def check_group(group: Any, name: str = "group") -> None:
    """``group`` is None, ``"world"`` or a ``torch.distributed.ProcessGroup``."""
    if group is None or (isinstance(group, str) and group == WORLD):
        return
    import torch.distributed as dist

    if dist.is_available() and isinstance(group, dist.ProcessGroup):
        return
    raise ValueError(
        f"{name} must be 'world' (the default process group when one is initialized), None (this process's batch "
        f"alone) or a torch.distributed.ProcessGroup, got {group!r}"
    )


def group_size(group: Any = WORLD) -> int:
    """Number of ranks a reduction over ``group`` spans (1 without a process group)."""
    resolved = _resolve(group)
    return 1 if resolved is None else _dist().get_world_size(resolved)


def _device_for(like: Tensor, group: Any) -> torch.device:
    """Where the collective's tensor lives: NCCL reduces CUDA tensors only, gloo both."""
    if like.device.type != "cpu":
        return like.device
    dist = _dist()
    if dist.get_backend(group) == "nccl":
        return torch.device("cuda", torch.cuda.current_device())
    return like.device


def global_bounds(low: float, high: float, like: Tensor, group: Any = WORLD) -> tuple[float, float]:
    """``(min over ranks of low, max over ranks of high)``; ``(low, high)`` itself without a process group.

    ``like`` gives the device (and float64 for float64 data) of the two-value all-reduce.
    """
    resolved = _resolve(group)
    if resolved is None:
        return low, high
    dtype = torch.float64 if like.dtype == torch.float64 else torch.float32
    both = torch.tensor([-low, high], dtype=dtype, device=_device_for(like, resolved))
    _dist().all_reduce(both, op=_dist().ReduceOp.MAX, group=resolved)
    negated, top = (float(v) for v in both.tolist())
    return -negated, top


def on_every_rank(flag: bool, like: Tensor, group: Any = WORLD) -> bool:
    """Whether ``flag`` holds on every rank (``flag`` itself without a process group): what a test of every value
    (e.g. "each is an 8-bit level") gives on the global batch. ``like`` gives the device of the all-reduce."""
    resolved = _resolve(group)
    if resolved is None:
        return flag
    value = torch.tensor([1.0 if flag else 0.0], device=_device_for(like, resolved))
    _dist().all_reduce(value, op=_dist().ReduceOp.MIN, group=resolved)
    return bool(value.item() > 0.5)


class _GlobalExtremum(torch.autograd.Function):
    """The min (or max) of ``x`` over every rank's ``x``: forward an all-reduce MIN/MAX; backward the gradient of the
    global value summed over the ranks (every rank's loss used it) and given to the entries that equal it, split
    evenly among ties on every rank, as ``torch.amin`` splits it in one process."""

    @staticmethod
    def forward(ctx: Any, x: Tensor, largest: bool, group: Any) -> Tensor:
        dist = _dist()
        device = _device_for(x, group)
        value = (x.detach().amax() if largest else x.detach().amin()).to(device).clone()
        dist.all_reduce(value, op=dist.ReduceOp.MAX if largest else dist.ReduceOp.MIN, group=group)
        value = value.to(x.device)
        ctx.save_for_backward(x.detach(), value)
        ctx.group = group
        return value

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor, None, None]:
        dist = _dist()
        x, value = ctx.saved_tensors
        ties = x == value
        device = _device_for(x, ctx.group)
        total = torch.stack([grad.detach().to(x.dtype), ties.sum().to(x.dtype)]).to(device)
        dist.all_reduce(total, op=dist.ReduceOp.SUM, group=ctx.group)
        summed, count = total.to(x.device).unbind()
        return torch.where(ties, summed / count, torch.zeros_like(x)), None, None


def global_extremum(x: Tensor, *, largest: bool, group: Any = WORLD) -> Tensor:
    """``x.amax()``/``x.amin()`` over the global batch (every rank's ``x``), differentiable; ``x``'s own without a
    process group. A collective in the forward, and in the backward when ``x`` requires grad."""
    resolved = _resolve(group)
    if resolved is None:
        return x.amax() if largest else x.amin()
    return _GlobalExtremum.apply(x, largest, resolved)


def is_sharded(module: nn.Module) -> bool:
    """Whether ``module`` holds ``DTensor`` parameters (FSDP2 ``fully_shard`` outside its owner's forward)."""
    try:
        from torch.distributed.tensor import DTensor
    except ImportError:  # torch without distributed tensors
        return False
    return any(isinstance(p, DTensor) for p in module.parameters())
