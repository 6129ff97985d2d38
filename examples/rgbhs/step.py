"""One training step of the application: the step of ``train_ms2.py``'s loop, of ``benchmarks/bench_step.py`` and
of the studies (``benchmarks/proxy_study.py``, ``benchmarks/alignment_control.py``), so that what the benchmark
measures and what the studies train is the loop's step and not a copy of it."""

from __future__ import annotations

import argparse
from collections.abc import Callable, Mapping
from typing import Any

import torch
from torch import Tensor

from rgbhs.build import autocast


def train_step(
    net: Callable[[Mapping[str, Any]], dict[str, Tensor]],
    batch: Mapping[str, Any],
    optimizer: torch.optim.Optimizer,
    args: argparse.Namespace,
    device: torch.device,
    *,
    scaler: torch.amp.GradScaler | None = None,
    before_backward: Callable[[dict[str, Tensor]], None] | None = None,
) -> dict[str, Tensor]:
    """One optimizer step of ``net`` on ``batch``; returns the forward's losses (``"loss"`` is the total, a 0-dim
    tensor). ``net`` is a :class:`rgbhs.build.TrainNet` or any callable from a batch to such a dict of losses (the
    alignment-only step of ``benchmarks/alignment_control.py``).

    In this order:

    1. ``optimizer.zero_grad(set_to_none=True)``: whatever gradients the parameters hold are freed before the
       forward, so that the previous step's (or a caller's own backward's) are neither held through this forward
       on top of its activations nor added to this step's;
    2. ``net(batch)`` under ``rgbhs.build.autocast(args, device)`` (``args.amp``: bf16, fp16 or off), the losses;
    3. ``before_backward(losses)`` when given, while the graph is whole (e.g. per-term gradient norms with
       ``torch.autograd.grad(..., retain_graph=True)``); it must leave ``.grad`` alone;
    4. ``losses["loss"].backward()`` and ``optimizer.step()``; with an fp16 ``scaler`` (a ``GradScaler``) the loss is
       scaled before the backward, ``scaler.step(optimizer)`` unscales (and skips a step of non-finite gradients),
       ``scaler.update()`` adapts the scale;
    5. ``optimizer.zero_grad(set_to_none=True)`` again: the step's own gradients are freed as soon as the optimizer
       has used them.

    Why: a step's peak is in its forward and backward. The loop before called ``zero_grad`` after the forward, so
    the previous step's gradients (one set of the student's and the projectors' parameters) were held through the
    next forward on top of its activations, and the loop's peak exceeded the step's. Freed at 1 and 5, between two
    steps (and through validation and checkpoint saving) only the weights, the optimizer state and the batch are
    held, and the loop's peak is the step's own (what ``bench_step.py`` measures; ``benchmarks/bench_loop_memory.py``
    shows both orders). The numbers are the same: each backward writes its gradients into parameters whose
    ``.grad`` is None, as before; nothing here draws random numbers, so the RNG streams are consumed as before.
    """
    optimizer.zero_grad(set_to_none=True)
    with autocast(args, device):
        losses = net(batch)
    if before_backward is not None:
        before_backward(losses)
    if scaler is not None:
        scaler.scale(losses["loss"]).backward()
        scaler.step(optimizer)
        scaler.update()
    else:
        losses["loss"].backward()
        optimizer.step()
    # set_to_none: the tensors are released, not zeroed in place (a zeroed .grad would keep its memory)
    optimizer.zero_grad(set_to_none=True)
    return losses
