"""The core's components on their own (issue 24): the encoder's layout as one declared value (printed, passed
instead of discovery, partly declared), the wrapper's describe(), custom projectors, and each component's job
without the wrapper (teacher input, first-batches check, layer pairing, the frozen teacher)."""

from __future__ import annotations

import dataclasses

import pytest
import timm
import torch
from torch import nn

from thermo_distill import EncoderLayout, FeatureTap, HierarchicalSupervision
from thermo_distill._pairing import pair_layers, select_layers
from thermo_distill._range_check import CALLS, RangeCheck
from thermo_distill._teacher import FrozenTeacher
from thermo_distill._teacher_input import TeacherInput

pytestmark = pytest.mark.usefixtures("one_thread")


def vit(depth: int = 2, dim: int = 32, seed: int = 0) -> nn.Module:
    torch.manual_seed(seed)
    return timm.create_model(
        "vit_small_patch16_dinov3", pretrained=False, depth=depth, embed_dim=dim, num_heads=2, patch_size=8
    ).double()


class Stage(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, 3, stride=stride, padding=1)

    def forward(self, x):
        return self.conv(x).flatten(2).transpose(1, 2)  # tokens (B, HW, C), its grid not stated


class Unreadable(nn.Module):
    """An encoder no discovery rule reads: its stages under another name, token outputs with halving grids that are
    not stated, no width attribute."""

    def __init__(self) -> None:
        super().__init__()
        self.trunk = nn.ModuleDict({"parts": nn.ModuleList([Stage(3, 8, 4), Stage(8, 16, 2)])})

    def forward(self, x):
        a = self.trunk["parts"][0](x)
        h, w = x.shape[-2] // 4, x.shape[-1] // 4
        return self.trunk["parts"][1](a.transpose(1, 2).reshape(x.shape[0], -1, h, w))


def test_encoder_layout_prints_in_one_line_and_round_trips():
    model = vit()
    tap = FeatureTap(model, [0, 1])
    layout = tap.encoder_layout
    line = str(layout)
    assert "\n" not in line and line.startswith("timm encoder: 2 blocks at 'blocks'") and "patch 8x8" in line
    assert (layout.prefix_tokens, layout.patch_size, layout.widths) == (5, (8, 8), (32, 32))
    assert eval(repr(layout), {"EncoderLayout": EncoderLayout}) == layout  # its repr is code
    x = torch.randn(2, 3, 16, 32, dtype=torch.float64)
    model(x)
    want = tap.pop()
    tap.remove()
    again = FeatureTap(model, [0, 1], encoder_layout=layout)  # passed instead of discovery
    assert again.encoder_layout == layout
    model(x)
    for got, ref in zip(again.pop(), want, strict=True):
        torch.testing.assert_close(got, ref, rtol=0, atol=0)
    again.remove()


def test_a_single_option_takes_the_place_of_the_declared_field():
    layout = dataclasses.replace(FeatureTap(vit(), attach=False).encoder_layout, prefix_tokens=5)
    tap = FeatureTap(vit(), encoder_layout=layout, prefix_tokens=1, attach=False)
    assert tap.prefix_tokens == 1 and tap.removed


def test_a_declared_layout_reads_an_encoder_discovery_cannot():
    model = Unreadable()
    with pytest.raises(ValueError, match="cannot find the blocks of Unreadable.*blocks="):
        FeatureTap(model)
    layout = EncoderLayout(blocks="trunk.parts", widths=(8, 16), strides=(4, 8))
    tap = FeatureTap(model, encoder_layout=layout)
    assert tap.kind == "explicit" and tap.widths == (8, 16) and tap.width_sources == ("encoder_layout",) * 2
    x = torch.randn(2, 3, 16, 32)
    model(x)
    first, second = tap.pop()
    assert first.shape == (2, 8, 4, 8) and second.shape == (2, 16, 2, 4)
    tap.remove()
    with pytest.raises(ValueError, match="widths must be a positive int or 2 positive ints"):
        FeatureTap(model, encoder_layout=EncoderLayout(blocks="trunk.parts", widths=(8,)))
    with pytest.raises(TypeError, match="encoder_layout must be an EncoderLayout, got dict"):
        FeatureTap(model, encoder_layout={"blocks": "trunk.parts"})


def test_wrapper_takes_a_declared_layout_and_describes_both_encoders():
    teacher = Unreadable()
    student = Unreadable()
    declared = EncoderLayout(blocks="trunk.parts", widths=(8, 16), strides=(4, 8))
    with pytest.raises(ValueError, match='student: cannot find the blocks.*student_options=\\{"blocks": ...\\}'):
        HierarchicalSupervision(teacher, student)
    hs = HierarchicalSupervision(
        teacher, student, student_options={"encoder_layout": declared}, teacher_options={"encoder_layout": declared}
    )
    assert hs.student_layout.widths == (8, 16) and hs.projectors is None
    lines = hs.describe().split("\n")
    assert len(lines) == 2 and lines[0].startswith("student: explicit encoder: 2 blocks at 'trunk.parts'")
    assert lines[1].endswith("layers [0, 1] -> [0, 1]")
    student(torch.rand(2, 3, 16, 32))
    out = hs(torch.rand(2, 3, 16, 32) * 255)
    assert torch.isfinite(out.loss) and out.per_layer.shape == (2,)
    hs.remove()


def test_custom_projectors_train():
    # at fc1e028 a sequence of projector modules failed at the first call (AttributeError: no _expected_widths)
    teacher, student = vit(dim=32, seed=0), vit(dim=16, seed=1)
    projectors = [nn.Conv2d(16, 32, 1).double(), nn.Conv2d(16, 32, 1).double()]
    hs = HierarchicalSupervision(teacher, student, projector=projectors)
    assert list(hs.projectors) == projectors
    student(torch.rand(2, 3, 16, 32, dtype=torch.float64))
    hs(torch.rand(2, 3, 16, 32, dtype=torch.float64) * 255).loss.backward()
    assert all(p.grad is not None for m in projectors for p in m.parameters())
    hs.remove()


def test_layer_selection_and_pairing_are_plain_functions():
    assert select_layers(None, 3, "M") == (0, 1, 2) and select_layers([-1, 0, 0], 3, "M") == (2, 0, 0)
    with pytest.raises(ValueError, match="layer index 3 is out of range for M with 3 blocks"):
        select_layers([3], 3, "M")
    assert pair_layers([0, 1], 2, 2, None) == [0, 1]
    assert pair_layers([0, 1, 2, 3], 4, 8, None) == [1, 3, 5, 7]
    assert pair_layers([0, 1], 2, 8, [7, 7]) == [7, 7]
    with pytest.raises(ValueError, match="one teacher block per student layer \\(2\\)"):
        pair_layers([0, 1], 2, 8, [7])


def test_teacher_input_alone():
    declared = TeacherInput.from_arguments("imagenet", "raw", None, None, 255.0)
    white = torch.full((1, 3, 1, 1), 255.0)
    expected = (1 - torch.tensor([0.485, 0.456, 0.406])) / torch.tensor([0.229, 0.224, 0.225])
    torch.testing.assert_close(declared.for_teacher(white, None).flatten(), expected)
    assert declared.for_teacher(white.double(), None).dtype == torch.float64
    assert declared.for_teacher(white, torch.bfloat16).dtype == torch.bfloat16
    normalized = TeacherInput.from_arguments("imagenet", "normalized", None, None, 255.0)
    torch.testing.assert_close(normalized.unnormalized(expected.view(1, 3, 1, 1)), torch.ones(1, 3, 1, 1))
    assert normalized.confidence_white == 1.0 and declared.confidence_white == 255.0
    with pytest.raises(ValueError, match="rgb_input must be one of"):
        TeacherInput.from_arguments("imagenet", "linear", None, None, 255.0)


def test_range_check_alone_settles_once_and_stops_only_a_wrong_declaration():
    check = RangeCheck(TeacherInput.from_arguments("imagenet", "raw", None, None, 255.0))
    check.observe(torch.full((1, 3, 2, 2), 200.0), None)
    assert check.settled
    check.observe(torch.full((1, 3, 2, 2), 1e6), None)  # settled: never judged again
    wrong = RangeCheck(TeacherInput.from_arguments("imagenet", "raw", None, None, 255.0))
    for _ in range(CALLS - 1):
        wrong.observe(torch.full((1, 3, 2, 2), 0.5), None)  # [0, 1] images under max_value=255: near-black
    with pytest.raises(ValueError, match="look like images in \\[0, 1\\] \\(pass max_value=1.0\\)"):
        wrong.observe(torch.full((1, 3, 2, 2), 0.5), None)


def test_frozen_teacher_alone():
    module = nn.Linear(2, 2).train()
    frozen = FrozenTeacher(module, torch.bfloat16)
    assert not module.training and not any(p.requires_grad for p in module.parameters())
    assert module.weight.dtype == torch.bfloat16 and frozen.input_dtype() == torch.bfloat16
    module.train()
    out = frozen.run(torch.ones(1, 2, dtype=torch.bfloat16))
    assert not module.training and not out.requires_grad
    frozen.apply(lambda t: t.float())  # a .float() of the wrapper: the declared dtype stays
    assert module.weight.dtype == torch.bfloat16
    with pytest.raises(ValueError, match="teacher_dtype must be a floating torch.dtype"):
        FrozenTeacher(module, torch.int8)
