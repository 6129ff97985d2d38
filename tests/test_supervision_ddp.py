"""DDP: the student inside DistributedDataParallel, the teacher never wrapped. Two CPU processes (gloo), each on
half of the batch, must give the loss and the gradients of one process on the whole batch."""

from __future__ import annotations

import os
import sys

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from _ddp_pair import build
from torch import nn
from torch.nn.parallel import DistributedDataParallel

from thermo_distill.supervision import HierarchicalSupervision

WORLD = 2
STEPS = 2

pytestmark = pytest.mark.skipif(
    not dist.is_available() or sys.platform == "win32", reason="needs torch.distributed with gloo"
)


def batch(step: int) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(100 + step)
    thermal = torch.rand(2 * WORLD, 3, 32, 48, generator=gen, dtype=torch.float64)
    rgb = torch.rand(2 * WORLD, 3, 32, 48, generator=gen, dtype=torch.float64) * 255
    return thermal, rgb


def train(student_call, hs_call, student: nn.Module, hs: HierarchicalSupervision, part: slice):
    """The user's loop: a task loss on the prediction plus the alignment loss; SGD over both parameter sets."""
    optimizer = torch.optim.SGD([*student.parameters(), *hs.parameters()], lr=0.1)
    losses = []
    for step in range(STEPS):
        thermal, rgb = batch(step)
        pred = student_call(thermal[part])
        out = hs_call(rgb[part])
        loss = pred.square().mean() + out.loss
        optimizer.zero_grad()
        loss.backward()
        value = out.loss.detach().clone()
        if dist.is_initialized():
            dist.all_reduce(value)
            value /= WORLD
        losses.append(value)
        if step < STEPS - 1:
            optimizer.step()
    grads = {f"student.{n}": p.grad.clone() for n, p in student.named_parameters()}
    grads.update({f"hs.{n}": p.grad.clone() for n, p in hs.named_parameters()})
    return torch.stack(losses), grads


def _worker(rank: int, init_file: str, out_file: str) -> None:
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=WORLD)
    try:
        teacher, student = build()
        ddp = DistributedDataParallel(student)
        hs = HierarchicalSupervision(teacher, ddp)  # the wrapper is unwrapped; calls through it are captured
        assert hs.student is student
        # The projectors (teacher wider than student) are parameters outside the student's DDP: wrap hs too,
        # so that their gradients are averaged as well (the teacher is not a parameter: DDP never sees it).
        hs_ddp = DistributedDataParallel(hs)
        part = slice(2 * rank, 2 * rank + 2)
        losses, grads = train(ddp, hs_ddp, student, hs, part)
        if rank == 0:
            torch.save({"losses": losses, "grads": grads}, out_file)
    finally:
        dist.destroy_process_group()


@pytest.mark.slow  # two spawned gloo processes
def test_two_gloo_processes_equal_one_process_on_the_whole_batch(tmp_path):
    os.environ.setdefault("GLOO_SOCKET_IFNAME", "lo")
    out_file = str(tmp_path / "rank0.pt")
    mp.spawn(_worker, args=(str(tmp_path / "init"), out_file), nprocs=WORLD, join=True)
    result = torch.load(out_file)

    teacher, student = build()
    hs = HierarchicalSupervision(teacher, student)
    losses, grads = train(student, hs, student, hs, slice(None))

    torch.testing.assert_close(result["losses"], losses, rtol=1e-10, atol=1e-12)
    assert result["grads"].keys() == grads.keys() and any(k.startswith("hs.projectors") for k in grads)
    for name, grad in grads.items():
        torch.testing.assert_close(result["grads"][name], grad, rtol=1e-8, atol=1e-11, msg=name)
