"""An inductor-compiled student inside HierarchicalSupervision, on the CPU (issue 20 item 3): the eager loss and
gradients within 1e-4, no recompilation after warm-up across batches of one shape (checked with dynamo's own
``error_on_recompile``, which the test shows raising on a new shape), and ``hs.remove()`` after compiling.

Inductor generates and builds C++ for the forward and backward graphs: about 15 s on a loaded 2-core machine for this
tiny model (a 1-block timm ViT takes about 45 s), so the student is a minimal ViT-shaped encoder.
"""

from __future__ import annotations

import copy

import pytest
import torch
from torch import nn

from thermo_distill import HierarchicalSupervision
from thermo_distill.features import live_taps

pytestmark = pytest.mark.usefixtures("one_thread")


class TinyViT(nn.Module):
    """A patch embedding and two pre-norm MLP blocks on (B, N, C) tokens: what the hooks see in a ViT, no more."""

    def __init__(self, dim: int, depth: int = 2) -> None:
        super().__init__()
        self.embed_dim, self.num_prefix_tokens = dim, 0
        self.patch_embed = nn.Conv2d(3, dim, 8, stride=8)
        self.patch_embed.patch_size = (8, 8)
        self.blocks = nn.ModuleList(
            nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, 2 * dim), nn.GELU(), nn.Linear(2 * dim, dim))
            for _ in range(depth)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.patch_embed(x).flatten(2).transpose(1, 2)
        for block in self.blocks:
            x = x + block(x)
        return x


def _batches(count: int, size=(16, 32), seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    return [
        (torch.rand(2, 3, *size, generator=gen), torch.rand(2, 3, *size, generator=gen) * 255) for _ in range(count)
    ]


def _step(hs: HierarchicalSupervision, run, thermal: torch.Tensor, rgb: torch.Tensor):
    for p in (*hs.student.parameters(), *hs.parameters()):
        p.grad = None
    task = run(thermal).square().mean()  # a stand-in task loss on the encoder output
    out = hs(rgb)
    (task + out.loss).backward()
    grads = [p.grad.clone() for p in (*hs.student.parameters(), *hs.parameters())]
    return (task + out.loss).detach(), out, grads


@pytest.mark.slow  # inductor builds C++ for the forward and backward: ~20-30 s of CPU on 2 cores
def test_inductor_compiled_student_matches_eager_without_recompiles():
    dynamo = pytest.importorskip("torch._dynamo")
    torch.manual_seed(0)
    student, teacher = TinyViT(8), TinyViT(12)  # widths differ: projectors (eager, in hs) too
    reference_student = copy.deepcopy(student)
    hs = HierarchicalSupervision(teacher, student)  # hooks first, then compile (the documented order)
    reference = HierarchicalSupervision(teacher, reference_student)
    reference.projectors.load_state_dict(hs.projectors.state_dict())
    compiled = torch.compile(student)  # inductor, the default backend
    batches = _batches(4)
    dynamo.reset()
    frames_before = dynamo.utils.counters["frames"]["ok"]
    for index, (thermal, rgb) in enumerate(batches):
        if index == 1:  # after warm-up: a recompilation would raise
            graphs = dynamo.utils.counters["stats"]["unique_graphs"]
            guard = dynamo.config.patch(error_on_recompile=True)
            guard.__enter__()
        total, out, grads = _step(hs, compiled, thermal, rgb)
        ref_total, ref_out, ref_grads = _step(reference, reference_student, thermal, rgb)
        torch.testing.assert_close(total, ref_total, rtol=1e-4, atol=1e-6)
        for name in ("loss", "map_loss", "cos_loss", "kl_loss", "per_layer", "confidence"):
            torch.testing.assert_close(getattr(out, name), getattr(ref_out, name), rtol=1e-4, atol=1e-6)
        for grad, ref_grad in zip(grads, ref_grads, strict=True):
            torch.testing.assert_close(grad, ref_grad, rtol=1e-4, atol=1e-6)
    assert dynamo.utils.counters["stats"]["unique_graphs"] == graphs  # the same graph for every batch
    assert dynamo.utils.counters["frames"]["ok"] > frames_before  # and it really was compiled
    with pytest.raises(Exception, match="[Rr]ecompil"):  # the check is live: a new shape would recompile
        compiled(torch.rand(2, 3, 24, 32))
    guard.__exit__(None, None, None)
    hs.clear()

    # hs.remove() after compiling: no hook left, nothing captured, the compiled student still right
    tap = hs.student_tap
    hs.remove()
    assert (
        live_taps(student) == []
        and sum(len(m._forward_hooks) + len(m._forward_pre_hooks) for m in student.modules()) == 0
    )
    thermal = batches[0][0]
    with torch.no_grad():
        torch.testing.assert_close(compiled(thermal), reference_student(thermal), rtol=1e-4, atol=1e-6)
    compiled(thermal)
    assert tap.pending == 0 and tap._capture.records == []
    reference.remove()
    dynamo.reset()
