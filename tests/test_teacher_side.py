"""Issue 25, the teacher side of the core: integer RGB is judged by its values (S1), a correctly declared normalized
run is not stopped by bright batches (L1), no alignment step trains on an unsettled declaration and 8-bit levels
divided by 255 are told at the first batch, ``remove()`` gives the teacher back, the teacher's image sizes are said
before it runs, and a 1-channel thermal input works."""

from __future__ import annotations

import warnings

import pytest
import timm
import torch
from torch import nn

from thermo_distill import HierarchicalSupervision


def vit(seed: int = 0, **kw) -> nn.Module:
    torch.manual_seed(seed)
    options = dict(pretrained=False, num_classes=0, depth=2, embed_dim=32, num_heads=2)
    return timm.create_model(kw.pop("name", "vit_small_patch16_dinov3"), **{**options, **kw})


@pytest.fixture
def pair(one_thread):
    return vit(0), vit(1)


def run(hs: HierarchicalSupervision, student: nn.Module, rgb: torch.Tensor, **kw):
    student(torch.rand(rgb.shape[0], 3, *rgb.shape[-2:]))
    return hs(rgb, **kw)


def no_warning(fn):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        return fn()


# ---------------------------------------------------------------------------------------------------------------
# S1: integer RGB other than uint8 was settled by its dtype alone
def test_uint16_frame_under_max_value_255_is_refused_at_the_first_batch(pair):
    """Before: settled by the dtype; a 16-bit frame reached the teacher at up to ~1145 (white is 2.64)."""
    teacher, student = pair
    hs = HierarchicalSupervision(teacher, student)
    frame = torch.randint(0, 4000, (2, 3, 32, 32)).to(torch.uint16)  # a dark 16-bit frame
    with pytest.raises(ValueError, match=r"values up to 39\d\d, .*max_value=255.*rgb is torch.uint16.*65535"):
        run(hs, student, frame)
    hs.remove()
    hs = HierarchicalSupervision(teacher, student, max_value=65535)
    out = no_warning(lambda: run(hs, student, frame))  # the dtype's own range: settled at once, even dark
    assert out.loss.item() > 0 and out.confidence.max() < 0.07
    hs.remove()


def test_int32_holding_8_bit_values_under_max_value_65535_is_judged_by_its_values(pair):
    """Before: settled by the dtype; a near-constant teacher input and a confidence of 0.002, trained on."""
    teacher, student = pair
    hs = HierarchicalSupervision(teacher, student, max_value=65535)
    frame = torch.randint(0, 256, (2, 3, 32, 32), dtype=torch.int32)
    for _ in range(7):
        with pytest.warns(UserWarning, match=r"under 3% of max_value=65535.*8-bit images \(pass max_value=255\)"):
            assert run(hs, student, frame).loss.item() == 0
    with pytest.raises(ValueError, match=r"first 8 rgb batches all lie under 3% of max_value=65535.*look like 8-bit"):
        run(hs, student, frame)
    hs.remove()
    hs = HierarchicalSupervision(teacher, student)  # the same int32 values as 0..255: settled by their values
    assert no_warning(lambda: run(hs, student, frame)).loss.item() > 0
    hs.remove()
    hs = HierarchicalSupervision(teacher, student, max_value=65535)
    with pytest.raises(ValueError, match=r"rgb is torch.uint8 \(values 0..255\), but max_value=65535"):
        run(hs, student, frame.to(torch.uint8))
    hs.remove()


def test_a_dark_uint8_batch_under_255_settles_by_its_dtype(pair):
    teacher, student = pair
    hs = HierarchicalSupervision(teacher, student)
    out = no_warning(lambda: run(hs, student, torch.randint(0, 3, (2, 3, 32, 32), dtype=torch.uint8)))
    assert out.loss.item() > 0 and hs._range.settled
    hs.remove()


# ---------------------------------------------------------------------------------------------------------------
# L1: rgb_input="normalized": 8 bright batches at the start stopped a correctly declared run
def imagenet(raw01: torch.Tensor) -> torch.Tensor:
    mean = torch.tensor((0.485, 0.456, 0.406)).view(1, 3, 1, 1)
    std = torch.tensor((0.229, 0.224, 0.225)).view(1, 3, 1, 1)
    return (raw01 - mean) / std


def test_bright_normalized_batches_settle_a_correct_declaration(pair):
    """Snow, overexposure, a tunnel exit: every pixel above the mean. Before: the 8th such batch raised "these look
    like raw images in [0, 1]"."""
    teacher, student = pair
    hs = HierarchicalSupervision(teacher, student, rgb_input="normalized")
    snow = imagenet(0.75 + 0.25 * torch.rand(2, 3, 32, 32))  # all >= 0 after normalization, up to ~2.6
    assert snow.min() >= 0
    for _ in range(10):
        assert no_warning(lambda: run(hs, student, snow)).loss.item() > 0
    hs.remove()


def test_a_grey_normalized_batch_is_withheld_not_fatal_and_raw_levels_are_refused(pair):
    teacher, student = pair
    hs = HierarchicalSupervision(teacher, student, rgb_input="normalized")
    fog = imagenet(0.55 + 0.1 * torch.rand(2, 3, 32, 32))  # within [0, 1.25]: could be raw [0, 1] images
    with pytest.warns(UserWarning, match=r"within \[-0.25, 1.25\].*raw images in \[0, 1\].*withheld \(loss 0\)"):
        assert run(hs, student, fog).loss.item() == 0
    street = imagenet(torch.rand(2, 3, 32, 32))
    assert no_warning(lambda: run(hs, student, street)).loss.item() > 0  # settled
    assert no_warning(lambda: run(hs, student, fog)).loss.item() > 0  # never judged again
    hs.remove()
    hs = HierarchicalSupervision(teacher, student, rgb_input="normalized")
    levels = torch.randint(0, 256, (2, 3, 32, 32)) / 255  # ToTensor output declared normalized
    with pytest.raises(ValueError, match=r"8-bit levels divided by 255.*raw images in \[0, 1\].*rgb_input='raw'"):
        run(hs, student, levels)
    hs.remove()


# ---------------------------------------------------------------------------------------------------------------
# A forgotten max_value=1.0 was refused at the 8th batch, after 7 steps trained on a wrong teacher input
def test_8_bit_levels_in_unit_range_are_refused_at_the_first_batch(pair):
    teacher, student = pair
    hs = HierarchicalSupervision(teacher, student)
    levels = torch.randint(0, 256, (2, 3, 32, 32)) / 255  # torchvision ToTensor: multiples of 1/255
    with pytest.raises(ValueError, match=r"holds 8-bit levels divided by 255.*images in \[0, 1\]; pass max_value=1"):
        run(hs, student, levels)
    hs.remove()


def test_no_alignment_step_trains_on_an_unsettled_declaration(pair):
    """Resized [0, 1] images under max_value=255 (off the 1/255 levels: not told at once): the 7 first calls give a
    loss of 0 whose backward reaches the student and projectors with zero gradients; the 8th raises."""
    teacher, student = pair
    small = vit(1, embed_dim=16)
    hs = HierarchicalSupervision(teacher, small)  # widths differ: projectors
    unit = torch.nn.functional.interpolate(torch.rand(2, 3, 20, 20), size=(32, 32), mode="bilinear")
    for _ in range(7):
        small.zero_grad(), hs.zero_grad()
        small(torch.rand(2, 3, 32, 32))
        with pytest.warns(UserWarning, match="alignment terms are withheld"):
            out = hs(unit)
        out.loss.backward()
        assert out.loss.item() == 0 and out.per_layer.abs().max() == 0 and out.confidence is not None
        # the parameters a settled call reaches (all but the final norm, whose output is not distilled) get zeros
        grads = [p.grad for name, p in [*small.named_parameters(), *hs.named_parameters()] if name[:5] != "norm."]
        assert len(grads) > 4 and all(g is not None and g.abs().max() == 0 for g in grads)
    small(torch.rand(2, 3, 32, 32))
    with pytest.raises(ValueError, match=r"first 8 rgb batches .*images in \[0, 1\] \(pass max_value=1.0\)"):
        hs(unit)
    small(torch.rand(2, 3, 32, 32))
    with pytest.raises(ValueError, match="first 8 rgb batches"):  # an error leaves it unsettled: judged again
        hs(unit)
    hs.remove()


def test_a_dark_first_batch_is_withheld_and_the_next_one_trains(pair):
    teacher, student = pair
    hs = HierarchicalSupervision(teacher, student)
    reference = HierarchicalSupervision(teacher, vit(1), rgb_input="raw")
    reference._range.calls_left = 0  # settled by hand: the loss as computed
    dark = torch.rand(2, 3, 32, 32) * 0.7  # a night frame in 0..255 units after a resize
    with pytest.warns(UserWarning, match="withheld"):
        assert run(hs, student, dark).loss.item() == 0
    thermal, day = torch.rand(2, 3, 32, 32), torch.rand(2, 3, 32, 32) * 255
    student(thermal)
    out = hs(day)
    reference.student(thermal)
    torch.testing.assert_close(out.loss, reference(day).loss)
    assert out.loss.item() > 0
    hs.remove(), reference.remove()


def test_a_declaration_nothing_depends_on_is_never_withheld(pair):
    """No statistics for the teacher and no confidence from rgb: max_value changes nothing, so nothing is judged."""
    teacher, student = pair
    hs = HierarchicalSupervision(teacher, student, teacher_normalization=None, verification=None)
    assert no_warning(lambda: run(hs, student, torch.rand(2, 3, 32, 32))).loss.item() > 0
    hs.remove()


# ---------------------------------------------------------------------------------------------------------------
# hs.remove() left the teacher frozen and in eval mode
def test_remove_gives_the_teacher_back_as_it_was_given(one_thread):
    teacher, student = vit(0), vit(1)
    teacher.train()
    teacher.blocks[0].eval()  # a part the user froze themselves stays as it was
    teacher.cls_token.requires_grad_(False)
    before = {k: v.clone() for k, v in teacher.state_dict().items()}
    hs = HierarchicalSupervision(teacher, student)
    assert not teacher.training and not any(p.requires_grad for p in teacher.parameters())
    run(hs, student, torch.rand(2, 3, 32, 32) * 255)
    teacher.train()  # the user's model.train() reaching it: eval again at every call
    run(hs, student, torch.rand(2, 3, 32, 32) * 255)
    no_warning(hs.remove)
    assert teacher.training and not teacher.blocks[0].training and teacher.blocks[1].training
    assert not teacher.cls_token.requires_grad
    assert all(p.requires_grad for n, p in teacher.named_parameters() if n != "cls_token")
    assert all(torch.equal(v, before[k]) for k, v in teacher.state_dict().items())
    hs.train()  # the wrapper's train() no longer reaches a teacher it gave back
    assert teacher.training and not teacher.blocks[0].training
    hs.remove()  # once: a second remove() changes nothing the user did since
    teacher.eval()
    hs.remove()
    assert not teacher.training


def test_remove_gives_the_dtype_back_and_says_when_the_cast_rounded(one_thread):
    teacher, student = vit(0).half(), vit(1)
    before = {k: v.clone() for k, v in teacher.state_dict().items()}
    hs = HierarchicalSupervision(teacher, student, teacher_dtype=torch.float32)
    assert teacher.cls_token.dtype == torch.float32
    no_warning(hs.remove)  # float16 -> float32 -> float16: exact
    assert all(v.dtype == torch.float16 and torch.equal(v, before[k]) for k, v in teacher.state_dict().items())
    teacher = vit(0)
    hs = HierarchicalSupervision(teacher, vit(1), teacher_dtype=torch.bfloat16)
    with pytest.warns(UserWarning, match=r"torch.float32 -> torch.bfloat16\): its weights now hold the rounded"):
        hs.remove()
    assert all(p.dtype == torch.float32 and p.requires_grad for p in teacher.parameters())
    hs.double()  # teacher_dtype no longer applies to a teacher given back
    assert teacher.cls_token.dtype == torch.float64


# ---------------------------------------------------------------------------------------------------------------
# A /16 teacher with /14 student image sizes: timm's assertion from inside hs()
def test_teacher_image_sizes_are_said_before_it_runs(one_thread):
    teacher = vit(0)
    student = vit(1, name="vit_small_patch14_dinov2", img_size=140, dynamic_img_size=True)
    hs = HierarchicalSupervision(teacher, student)
    calls = []
    teacher.register_forward_pre_hook(lambda module, args: calls.append(1))
    student(torch.rand(1, 3, 140, 280))
    message = (
        r"the teacher \(Eva, patch 16x16\) takes images whose height is a multiple of 16 and width a multiple of 16, "
        r"got rgb of 140x280 .*height 128 or 144, width 272 or 288.*size=\(144, 288\)"
    )
    with pytest.raises(ValueError, match=message):
        hs(torch.rand(1, 3, 140, 280) * 255)
    assert calls == []  # said before the teacher ran
    student(torch.rand(1, 3, 140, 280))
    rgb = torch.nn.functional.interpolate(torch.rand(1, 3, 140, 280) * 255, size=(144, 288), mode="bilinear")
    assert torch.isfinite(hs(rgb).loss) and calls == [1]  # the fix the message names works
    hs.remove()
    fixed = vit(0, name="vit_small_patch16_224", img_size=32)  # strict_img_size: exactly its img_size
    hs = HierarchicalSupervision(fixed, vit(1))
    with pytest.raises(ValueError, match=r"takes images of exactly 32x32.*got rgb of 48x48"):
        run(hs, hs.student, torch.rand(1, 3, 48, 48) * 255)
    hs.remove()


# ---------------------------------------------------------------------------------------------------------------
# 1-channel thermal input (B, 1, H, W)
def test_one_channel_thermal_with_a_one_channel_patch_embedding_or_expanded(one_thread):
    teacher = vit(0)
    for student, feed in (
        (vit(1, in_chans=1), lambda t: t),  # a 1-channel patch embedding
        (vit(1), lambda t: t.expand(-1, 3, -1, -1)),  # a 3-channel student: the channel repeated, no copy
    ):
        hs = HierarchicalSupervision(teacher, student)
        thermal = torch.rand(2, 1, 32, 64)
        student(feed(thermal))
        out = hs(torch.rand(2, 3, 32, 64) * 255)
        out.loss.backward()
        assert out.loss.item() > 0 and student.patch_embed.proj.weight.grad.abs().sum() > 0
        hs.remove()


def test_range_check_judges_without_raising_or_changing_anything():
    """The verdict of one batch is a value (an agreement across processes can sit between judge and apply)."""
    from thermo_distill._range_check import RangeCheck
    from thermo_distill._teacher_input import TeacherInput

    check = RangeCheck(TeacherInput.from_arguments("imagenet", "raw", None, None, 255.0))
    cases = {
        "settles": torch.full((1, 3, 2, 2), 200.0),
        "contradicts": torch.full((1, 3, 2, 2), 4000).to(torch.uint16),
        "unsettled": torch.full((1, 3, 2, 2), 0.5),
    }
    for outcome, rgb in cases.items():
        verdict = check.judge(rgb)
        assert verdict.outcome == outcome and check.calls_left == 8 and not check.near_black
    assert "(pass max_value=1.0)" in check.judge(cases["unsettled"]).hint
    with pytest.raises(ValueError, match="values up to 4000"):
        check.apply(check.judge(cases["contradicts"]))
    assert check.apply(check.judge(cases["settles"])) and check.settled
