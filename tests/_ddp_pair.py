"""The teacher/student pair of the multi-process tests (test_distributed.py, test_supervision_ddp.py), importable by
the processes they spawn (pytest puts ``tests/`` on ``sys.path``; spawned children inherit it)."""

from __future__ import annotations

import timm
import torch
from torch import nn


def build() -> tuple[nn.Module, nn.Module]:
    """Tiny DINOv3-style timm ViTs in float64, the teacher wider than the student (so the projectors are exercised),
    the same weights in every process."""
    torch.manual_seed(0)
    kw = dict(pretrained=False, depth=2, num_heads=2, init_values=1.0, num_classes=0)
    teacher = timm.create_model("vit_small_patch16_dinov3", embed_dim=32, **kw)
    student = timm.create_model("vit_small_patch16_dinov3", embed_dim=16, **kw)
    return teacher.double(), student.double()
