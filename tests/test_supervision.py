"""HierarchicalSupervision against the equations applied to each library's own intermediate outputs, and the
training-loop behaviours a user relies on (frozen hidden teacher, hooks, stereo, errors, memory, AMP, compile)."""

from __future__ import annotations

import gc
import warnings
import weakref

import pytest
import timm
import torch
import torch.nn.functional as F
from torch import nn
from transformers import Dinov2WithRegistersConfig, Dinov2WithRegistersModel

import thermo_distill.supervision as supervision
from thermo_distill.functional import SupervisionOutput as FunctionalOutput
from thermo_distill.functional import hierarchical_loss
from thermo_distill.supervision import HierarchicalSupervision, SupervisionOutput, spaced_layers

pytestmark = pytest.mark.usefixtures("one_thread")


# ---------------------------------------------------------------------------------------------------------------------
# tiny models and plain references
# ---------------------------------------------------------------------------------------------------------------------
def _spread(model: nn.Module, seed: int) -> nn.Module:
    """Random init gives blocks that barely change the tokens; larger weights make every layer distinct."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.startswith(("blocks", "encoder")) and p.ndim >= 2:
                p.copy_(torch.randn(p.shape, generator=gen) * 0.15)
    return model


def dinov3(depth: int = 3, dim: int = 32, seed: int = 0, patch: int = 16, dtype=torch.float64) -> nn.Module:
    torch.manual_seed(seed)
    model = timm.create_model(
        "vit_small_patch16_dinov3",
        pretrained=False,
        depth=depth,
        embed_dim=dim,
        num_heads=2,
        patch_size=patch,
        init_values=1.0,
    )
    return _spread(model, seed).to(dtype)


def hf_dinov2_reg(depth: int = 3, dim: int = 32, seed: int = 0) -> nn.Module:
    torch.manual_seed(seed)
    config = Dinov2WithRegistersConfig(
        hidden_size=dim,
        num_hidden_layers=depth,
        num_attention_heads=2,
        intermediate_size=2 * dim,
        patch_size=8,
        image_size=32,
        num_register_tokens=4,
    )
    return _spread(Dinov2WithRegistersModel(config), seed).double()


def timm_maps(model: nn.Module, x: torch.Tensor, layers) -> list[torch.Tensor]:
    """The model's own extraction: timm forward_intermediates(norm=False), in the order of `layers`."""
    order = sorted(set(layers))
    maps = model.forward_intermediates(x, indices=order, norm=False, intermediates_only=True)
    return [maps[order.index(i)] for i in layers]


def hf_maps(model: nn.Module, x: torch.Tensor, layers, prefix: int, patch: int) -> list[torch.Tensor]:
    """HF output_hidden_states: hidden_states[i + 1] is block i; drop the prefix, reshape row-major (Eq. 1)."""
    hidden = model(pixel_values=x, output_hidden_states=True).hidden_states
    h, w = x.shape[-2] // patch, x.shape[-1] // patch
    return [hidden[i + 1][:, prefix:].reshape(x.shape[0], h, w, -1).permute(0, 3, 1, 2) for i in layers]


def plain_confidence(rgb: torch.Tensor, max_value: float = 255.0) -> torch.Tensor:
    """Eq. 8-11: BT.709 luminance, mean + population std / 0.5, halved."""
    unit = rgb.double() / max_value
    y = 0.2126 * unit[:, 0] + 0.7152 * unit[:, 1] + 0.0722 * unit[:, 2]
    mean = y.mean(dim=(1, 2))
    std = ((y - mean[:, None, None]) ** 2).mean(dim=(1, 2)).sqrt()
    return (mean + std / 0.5) / 2


def imagenet(rgb: torch.Tensor, max_value: float = 255.0) -> torch.Tensor:
    """What a DINOv3 teacher is fed, written out per channel: (rgb / white - mean_c) / std_c, ImageNet statistics."""
    out = torch.empty_like(rgb, dtype=torch.float64)
    for c, (mean, std) in enumerate(zip((0.485, 0.456, 0.406), (0.229, 0.224, 0.225), strict=True)):
        out[:, c] = (rgb[:, c].double() / max_value - mean) / std
    return out.to(rgb.dtype if rgb.is_floating_point() else torch.float32)


def images(batch: int = 2, size=(32, 64), seed: int = 1):
    gen = torch.Generator().manual_seed(seed)
    thermal = torch.rand(batch, 3, *size, generator=gen, dtype=torch.float64)
    rgb = torch.rand(batch, 3, *size, generator=gen, dtype=torch.float64) * 255
    rgb[0] *= 0.2  # a dark image: a low confidence
    return thermal, rgb


def assert_output_equal(out, ref, rtol=1e-10, atol=1e-12):
    for name in ("loss", "map_loss", "cos_loss", "kl_loss", "per_layer"):
        torch.testing.assert_close(getattr(out, name), getattr(ref, name), rtol=rtol, atol=atol)


def hooks_in(model: nn.Module) -> int:
    return sum(len(m._forward_hooks) + len(m._forward_pre_hooks) for m in model.modules())


# ---------------------------------------------------------------------------------------------------------------------
# the total against the equations on each library's own maps
# ---------------------------------------------------------------------------------------------------------------------
def test_timm_dinov3_pair_equals_hierarchical_loss_on_forward_intermediates():
    teacher, student = dinov3(seed=0), dinov3(seed=1).train()
    thermal, rgb = images()
    hs = HierarchicalSupervision(teacher, student)
    assert hs.layers == (0, 1, 2) and hs.teacher_layers == (0, 1, 2) and hs.projectors is None
    student(thermal)
    out = hs(rgb)
    with torch.no_grad():
        ref_s = timm_maps(student, thermal, [0, 1, 2])
        ref_t = timm_maps(teacher, imagenet(rgb), [0, 1, 2])
    hs.student_tap.clear()  # the reference forward above was captured too
    confidence = plain_confidence(rgb)
    ref = hierarchical_loss(ref_s, ref_t, confidence=confidence)
    assert isinstance(out, SupervisionOutput)
    assert_output_equal(out, ref)
    torch.testing.assert_close(out.confidence, confidence, rtol=1e-12, atol=1e-12)
    assert out.loss.requires_grad and len(set(out.per_layer.tolist())) == 3
    out.loss.backward()
    assert all(p.grad is None for p in teacher.parameters())
    assert student.blocks[0].attn.qkv.weight.grad.abs().sum() > 0


def test_hf_dinov2_with_registers_pair_equals_hierarchical_loss_on_hidden_states():
    teacher, student = hf_dinov2_reg(seed=0), hf_dinov2_reg(seed=1).train()
    thermal, rgb = images(size=(24, 40))
    hs = HierarchicalSupervision(teacher, student, layers=[0, -1], lambda_kl=0.3, corr_mode="rows")
    assert hs.layers == (0, 2) and hs.teacher_layers == (0, 2)
    student(pixel_values=thermal)
    out = hs(rgb)
    hs.remove()
    with torch.no_grad():
        ref_s = hf_maps(student, thermal, [0, 2], prefix=5, patch=8)
        ref_t = hf_maps(teacher, imagenet(rgb), [0, 2], prefix=5, patch=8)
    ref = hierarchical_loss(ref_s, ref_t, lambda_kl=0.3, corr_mode="rows", confidence=plain_confidence(rgb))
    assert_output_equal(out, ref)


def test_wider_deeper_teacher_gets_projectors_and_spaced_layers():
    teacher, student = dinov3(depth=6, dim=48, seed=0), dinov3(depth=3, dim=32, seed=1).train()
    thermal, rgb = images()
    hs = HierarchicalSupervision(teacher, student)
    assert hs.teacher_layers == (1, 3, 5)  # the same relative depth: (i + 1) / 3 of the way
    projectors = list(hs.projectors)
    assert all(isinstance(p, nn.Conv2d) and (p.in_channels, p.out_channels) == (32, 48) for p in projectors)
    assert {id(p) for p in hs.parameters()} == {id(p) for m in projectors for p in m.parameters()}
    assert sorted(hs.state_dict()) == sorted(f"projectors.{i}.{k}" for i in range(3) for k in ("weight", "bias"))
    hs.double()
    student(thermal)
    out = hs(rgb)
    with torch.no_grad():
        ref_t = timm_maps(teacher, imagenet(rgb), [1, 3, 5])
    ref_s = [p(m) for p, m in zip(projectors, timm_maps(student, thermal, [0, 1, 2]), strict=True)]
    hs.student_tap.clear()
    assert_output_equal(out, hierarchical_loss(ref_s, ref_t, confidence=plain_confidence(rgb)))
    out.loss.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in hs.parameters())


def test_teacher_grid_is_resized_to_the_student_grid():
    teacher, student = dinov3(depth=2, patch=8, seed=0), dinov3(depth=2, patch=16, seed=1).train()
    thermal, rgb = images(size=(32, 64))
    hs = HierarchicalSupervision(teacher, student, verification=None)
    student(thermal)
    out = hs(rgb)
    with torch.no_grad():
        ref_t = [
            F.interpolate(m, size=(2, 4), mode="bilinear", align_corners=False, antialias=True)
            for m in timm_maps(teacher, imagenet(rgb), [0, 1])  # 4 x 8 at patch 8
        ]
        ref_s = timm_maps(student, thermal, [0, 1])
    assert_output_equal(out, hierarchical_loss(ref_s, ref_t, verification=None))
    assert out.confidence is None


@pytest.mark.parametrize("verification", ["scale_student", "scale_teacher", "weight", None, "none"])
def test_verification_modes_and_explicit_confidence(verification):
    teacher, student = dinov3(depth=2, seed=0), dinov3(depth=2, seed=1)
    thermal, rgb = images()
    hs = HierarchicalSupervision(teacher, student, verification=verification)
    confidence = torch.tensor([0.25, 0.9], dtype=torch.float64)
    with torch.no_grad():
        ref_s, ref_t = timm_maps(student, thermal, [0, 1]), timm_maps(teacher, imagenet(rgb), [0, 1])
    student(thermal)
    explicit = hs(rgb, confidence=confidence)
    student(thermal)
    from_rgb = hs(rgb)
    assert_output_equal(explicit, hierarchical_loss(ref_s, ref_t, confidence=confidence, verification=verification))
    expected_conf = None if verification in (None, "none") else plain_confidence(rgb)
    ref = hierarchical_loss(ref_s, ref_t, confidence=expected_conf, verification=verification)
    assert_output_equal(from_rgb, ref)


def test_raw_rgb_is_normalized_for_the_teacher_and_scored_unnormalized():
    """The default contract: hs(rgb) takes raw 0..255 RGB; the teacher sees it ImageNet-normalized (what DINOv3 was
    trained with), the confidence is computed on the raw image."""
    teacher, student = dinov3(depth=1, seed=0), dinov3(depth=1, seed=1)
    thermal, rgb = images()
    seen = []
    handle = teacher.patch_embed.register_forward_pre_hook(lambda module, args: seen.append(args[0]))
    hs = HierarchicalSupervision(teacher, student)
    student(thermal)
    out = hs(rgb)
    torch.testing.assert_close(seen[0], imagenet(rgb), rtol=1e-12, atol=1e-12)
    assert seen[0].max() < 3 and seen[0].min() < -1.5  # not raw intensities
    torch.testing.assert_close(out.confidence, plain_confidence(rgb), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(hs.teacher_input(rgb), imagenet(rgb), rtol=1e-12, atol=1e-12)
    hs.remove()
    # uint8 input: the same teacher input and confidence
    rgb8 = rgb.round().to(torch.uint8)
    hs = HierarchicalSupervision(teacher, student)
    student(thermal)
    out8 = hs(rgb8)
    torch.testing.assert_close(seen[-1], imagenet(rgb8.double()), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(out8.confidence, plain_confidence(rgb8.double()), rtol=1e-6, atol=1e-7)
    hs.remove()
    # [0, 1] images with max_value=1.0 and custom statistics (in [0, 1] units)
    stats = ((0.5, 0.4, 0.3), (0.2, 0.25, 0.3))
    hs = HierarchicalSupervision(teacher, student, max_value=1.0, teacher_normalization=stats)
    student(thermal)
    out = hs(rgb / 255)
    expected = (rgb / 255 - torch.tensor(stats[0]).view(1, 3, 1, 1)) / torch.tensor(stats[1]).view(1, 3, 1, 1)
    torch.testing.assert_close(seen[-1], expected.double())
    torch.testing.assert_close(out.confidence, plain_confidence(rgb), rtol=1e-9, atol=1e-9)
    hs.remove()
    # no normalization: the teacher gets rgb exactly as passed
    hs = HierarchicalSupervision(teacher, student, teacher_normalization=None)
    student(thermal)
    hs(rgb)
    assert torch.equal(seen[-1], rgb)
    hs.remove()
    handle.remove()


def test_normalized_rgb_is_declared_and_undone_for_the_confidence():
    teacher, student = dinov3(depth=1, seed=0), dinov3(depth=1, seed=1)
    thermal, rgb = images()
    rgb[1, :, :8] = 0.0  # black pixels: restored from the normalized value they must not come back negative
    normalized = imagenet(rgb)
    reference = HierarchicalSupervision(teacher, student)
    student(thermal)
    ref = reference(rgb)
    reference.remove()
    hs = HierarchicalSupervision(teacher, student, rgb_input="normalized", teacher_normalization="imagenet")
    assert hs.confidence_fn.max_value == 1.0
    student(thermal)
    out = hs(normalized)
    torch.testing.assert_close(out.confidence, plain_confidence(rgb), rtol=1e-6, atol=1e-6)
    assert_output_equal(out, ref, rtol=1e-6, atol=1e-7)  # the same teacher input as the raw path
    assert hs.teacher_input(normalized) is normalized
    hs.remove()
    # the deprecated arguments (statistics in raw units) still work, with a warning that says what to write
    mean, std = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)
    with pytest.warns(FutureWarning, match=r"rgb_input='normalized', teacher_normalization='imagenet'"):
        old = HierarchicalSupervision(teacher, student, teacher_input_mean=mean, teacher_input_std=std, max_value=1.0)
    assert old.rgb_input == "normalized"
    student(thermal)
    assert_output_equal(old(normalized), out, rtol=1e-12, atol=1e-12)
    old.remove()
    raw_units = tuple(v * 255 for v in mean), tuple(v * 255 for v in std)
    with pytest.warns(FutureWarning, match=r"teacher_normalization='imagenet'"):
        old = HierarchicalSupervision(teacher, student, teacher_input_mean=raw_units[0], teacher_input_std=raw_units[1])
    student(thermal)
    assert_output_equal(old(normalized), out, rtol=1e-9, atol=1e-9)
    old.remove()
    with warnings.catch_warnings(record=True) as caught:  # [0, 1] statistics with max_value=255
        warnings.simplefilter("always")
        HierarchicalSupervision(teacher, student, teacher_input_mean=mean, teacher_input_std=std).remove()
    assert [w.category for w in caught] == [FutureWarning, UserWarning] and "max_value=1.0" in str(caught[1].message)


def test_teacher_input_contract_errors():
    teacher, student = dinov3(depth=1, seed=0), dinov3(depth=1, seed=1)
    with pytest.raises(ValueError, match="rgb_input must be one of"):
        HierarchicalSupervision(teacher, student, rgb_input="imagenet")
    with pytest.raises(ValueError, match="rgb_input='normalized' needs the statistics"):
        HierarchicalSupervision(teacher, student, rgb_input="normalized", teacher_normalization=None)
    with pytest.raises(ValueError, match=r"look like 0\.\.255 units: divide them by 255"):
        HierarchicalSupervision(teacher, student, teacher_normalization=((124.0, 116.0, 104.0), (58.0, 57.0, 57.0)))
    with pytest.raises(ValueError, match="teacher_normalization must be one of"):
        HierarchicalSupervision(teacher, student, teacher_normalization="dinov3")
    with pytest.raises(ValueError, match="std must be positive"):
        HierarchicalSupervision(teacher, student, teacher_normalization=((0.5,) * 3, (0.2, 0.0, 0.2)))
    with pytest.raises(ValueError, match="cannot be combined"):
        HierarchicalSupervision(teacher, student, teacher_input_mean=(0.5,) * 3, rgb_input="normalized")
    with pytest.raises(ValueError, match="teacher_dtype must be a floating torch.dtype"):
        HierarchicalSupervision(teacher, student, teacher_dtype=torch.int8)
    assert hooks_in(student) == hooks_in(teacher) == 0


def test_stereo_views_are_concatenated_in_order():
    teacher, student = dinov3(depth=2, seed=0), dinov3(depth=2, seed=1)
    (left, right), (rgb_left, rgb_right) = images(batch=2, seed=3)[0].split(1), images(batch=2, seed=4)[1].split(1)
    hs = HierarchicalSupervision(teacher, student)
    student(left)
    student(right)
    stereo = hs(torch.cat([rgb_left, rgb_right]))
    student(torch.cat([left, right]))
    joint = hs(torch.cat([rgb_left, rgb_right]))
    assert_output_equal(stereo, joint, rtol=1e-9, atol=1e-11)
    student(left)
    student(right)
    swapped = hs(torch.cat([rgb_right, rgb_left]))
    assert not torch.allclose(swapped.loss, stereo.loss)


# ---------------------------------------------------------------------------------------------------------------------
# the teacher: frozen, eval, hidden, moved
# ---------------------------------------------------------------------------------------------------------------------
def test_teacher_is_frozen_hidden_eval_and_moved():
    teacher, student = dinov3(depth=2, seed=0, dtype=torch.float32), dinov3(depth=2, seed=1, dtype=torch.float32)
    teacher.train()
    hs = HierarchicalSupervision(teacher, student, rgb_input="normalized", teacher_normalization=((0.5,) * 3, (1,) * 3))
    assert hs.teacher is teacher and hs.student is student
    assert not any(p.requires_grad for p in teacher.parameters())
    assert all(p.requires_grad for p in student.parameters())
    assert list(hs.parameters()) == [] and list(hs.state_dict()) == []
    assert all(m is not teacher and m is not student for m in hs.modules())
    modes = []
    teacher.register_forward_pre_hook(lambda module, args: modes.append((module.training, torch.is_grad_enabled())))
    hs.train()
    assert not teacher.training
    teacher.train()  # e.g. the user's model.train() reaches it
    student(torch.rand(1, 3, 16, 32))
    hs(torch.rand(1, 3, 16, 32) - 0.5)  # normalized by the mean 0.5
    assert modes == [(False, False)]  # eval mode, no grad
    hs.to(torch.float64)
    assert all(p.dtype == torch.float64 for p in teacher.parameters())
    assert hs.teacher_statistics == ((0.5,) * 3, (1.0,) * 3)
    assert all(p.dtype == torch.float32 for p in student.parameters())  # the student belongs to the user's model


def test_teacher_bitwise_unchanged_after_optimizer_steps():
    teacher, student = dinov3(depth=2, dim=48, seed=0, dtype=torch.float32), dinov3(depth=2, seed=1).float()
    before = {k: v.clone() for k, v in teacher.state_dict().items()}
    hs = HierarchicalSupervision(teacher, student)
    optimizer = torch.optim.AdamW([*student.parameters(), *hs.parameters()], lr=1e-2, weight_decay=0.1)
    thermal, rgb = images(seed=5)
    losses = []
    for _ in range(3):
        student(thermal.float())
        loss = hs(rgb.float()).loss
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0]
    after = teacher.state_dict()
    assert before.keys() == after.keys() and all(torch.equal(before[k], after[k]) for k in before)
    assert all(p.grad is None for p in teacher.parameters())


def test_runs_elsewhere_do_not_disturb_the_next_loss():
    teacher, student = dinov3(depth=2, seed=0), dinov3(depth=2, seed=1)
    thermal, rgb = images()
    hs = HierarchicalSupervision(teacher, student)
    with torch.no_grad():
        ref_s, ref_t = timm_maps(student, thermal, [0, 1]), timm_maps(teacher, imagenet(rgb), [0, 1])
        ref = hierarchical_loss(ref_s, ref_t, confidence=plain_confidence(rgb))
    student(thermal)
    teacher(rgb)  # a visualization of the teacher, with and without grad
    other = torch.rand(5, 3, 16, 16, dtype=torch.float64)
    with torch.no_grad():
        teacher(other)
        student(other)  # a validation pass of the student
    with torch.inference_mode():
        student(other)
    assert hs.student_tap.pending == 1 and hs.teacher_tap.pending == 0
    assert_output_equal(hs(rgb), ref)


# ---------------------------------------------------------------------------------------------------------------------
# hooks
# ---------------------------------------------------------------------------------------------------------------------
def test_remove_leaves_the_student_as_it_was():
    teacher, student = dinov3(depth=2, seed=0), dinov3(depth=2, seed=1)
    x = torch.rand(1, 3, 16, 32, dtype=torch.float64)
    with torch.no_grad():
        expected = student(x)
    assert hooks_in(student) == hooks_in(teacher) == 0
    with HierarchicalSupervision(teacher, student) as hs:
        assert hooks_in(student) > 0 and hooks_in(teacher) > 0
    assert hooks_in(student) == hooks_in(teacher) == 0
    with torch.no_grad():
        torch.testing.assert_close(student(x), expected, rtol=0, atol=0)
    with pytest.raises(RuntimeError, match="removed"):
        hs(x)


class MiniViT(nn.Module):
    """A ViT reduced to what FeatureTap reads (patch_embed, num_prefix_tokens, blocks): fast enough for 200 steps."""

    def __init__(self, dim: int = 8, patch: int = 4) -> None:
        super().__init__()
        self.num_prefix_tokens, self.embed_dim = 1, dim
        self.patch_embed = nn.Conv2d(3, dim, patch, stride=patch)
        self.patch_embed.patch_size = (patch, patch)
        self.cls_token = nn.Parameter(torch.randn(1, 1, dim))
        self.blocks = nn.ModuleList([nn.Linear(dim, dim), nn.Linear(dim, dim)])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        tokens = self.patch_embed(x).flatten(2).transpose(1, 2)
        tokens = torch.cat([self.cls_token.expand(x.shape[0], -1, -1), tokens], 1)
        for blk in self.blocks:
            tokens = tokens + torch.tanh(blk(tokens))
        return tokens


def test_capture_memory_does_not_grow_over_200_steps():
    teacher, student = MiniViT(), MiniViT()
    hs = HierarchicalSupervision(teacher, student)
    optimizer = torch.optim.SGD(student.parameters(), lr=1e-3)
    thermal, rgb = torch.rand(2, 3, 16, 16), torch.rand(2, 3, 16, 16) * 255
    captured = []
    hs.student_tap.blocks[0].register_forward_hook(lambda m, a, out: captured.append(weakref.ref(out)))
    for _ in range(200):
        student(thermal)
        with torch.no_grad():
            student(thermal)  # a validation forward in between is never kept
        loss = hs(rgb).loss
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        del loss
        assert hs.student_tap.pending == 0 and hs.teacher_tap.pending == 0
        # Everything but this step's outputs is gone already: nothing accumulates across steps.
        assert sum(ref() is not None for ref in captured[:-2]) == 0
    gc.collect()
    assert len(captured) == 400 and sum(ref() is not None for ref in captured) == 0


# ---------------------------------------------------------------------------------------------------------------------
# real loops: pickling, EMA copies, a second wrapper, leaks, a forward that raises (issues 10 and 11 item 10)
# ---------------------------------------------------------------------------------------------------------------------
def _live_hooks(model: nn.Module) -> int:
    from thermo_distill.features import _TapHook

    return sum(
        isinstance(h, _TapHook)
        for m in model.modules()
        for h in (*m._forward_hooks.values(), *m._forward_pre_hooks.values())
    )


class Holder(nn.Module):
    """A user's model holding the student and the wrapper (as a LightningModule would)."""

    def __init__(self, teacher: nn.Module, student: nn.Module) -> None:
        super().__init__()
        self.encoder = student
        self.hs = HierarchicalSupervision(teacher, student)


def test_wrapped_student_and_wrapper_pickle_and_keep_working():
    import io
    import pickle

    teacher, student = dinov3(depth=2, seed=0), dinov3(depth=2, seed=1)
    thermal, rgb = images()
    holder = Holder(teacher, student)
    student(thermal)
    reference = holder.hs(rgb).loss.detach()

    buffer = io.BytesIO()
    torch.save(student, buffer)  # the hooked student alone: its hooks become inert
    buffer.seek(0)
    copy = torch.load(buffer, weights_only=False)
    assert _live_hooks(copy) == 0
    copy(thermal)  # writes into nothing; its inert hooks remove themselves
    assert hooks_in(copy) == 0 and holder.hs.student_tap.pending == 0

    for restored in (pickle.loads(pickle.dumps(holder)), torch.load(_saved(holder), weights_only=False)):
        assert restored.hs.student is restored.encoder and restored.hs.student is not student
        assert _live_hooks(restored.encoder) == _live_hooks(student)  # taps re-attached to the copy, nothing else
        restored.encoder(thermal)
        torch.testing.assert_close(restored.hs(rgb).loss, reference, rtol=0, atol=0)
        assert holder.hs.student_tap.pending == 0  # the copy's forwards never reach the original
        restored.hs.remove()
        assert hooks_in(restored.encoder) == hooks_in(restored.hs.teacher) == 0
    with pytest.raises(TypeError, match="FeatureTap cannot be pickled"):
        pickle.dumps(holder.hs.student_tap)
    holder.hs.remove()


def _saved(module: nn.Module):
    import io

    buffer = io.BytesIO()
    torch.save(module, buffer)
    buffer.seek(0)
    return buffer


@pytest.mark.parametrize("how", ["deepcopy", "timm ModelEmaV3"])
def test_ema_copy_of_a_wrapped_student_carries_no_capturing_hook(how):
    import copy

    teacher, student = dinov3(depth=2, seed=0), dinov3(depth=2, seed=1)
    thermal, rgb = images()
    hs = HierarchicalSupervision(teacher, student)
    if how == "deepcopy":
        ema = copy.deepcopy(student)
    else:
        from timm.utils import ModelEmaV3

        ema = ModelEmaV3(student, decay=0.9).module
    assert _live_hooks(ema) == 0
    ema.train()
    ema(thermal)  # a grad-enabled forward of the copy (the bug: "ran block(s) [0, 1] more than once" next)
    assert hs.student_tap.pending == 0 and hooks_in(ema) == 0
    student(thermal)
    with torch.no_grad():
        ref = hierarchical_loss(
            timm_maps(student, thermal, [0, 1]),
            timm_maps(teacher, imagenet(rgb), [0, 1]),
            confidence=plain_confidence(rgb),
        )
    assert_output_equal(hs(rgb), ref)
    hs.remove()
    assert hooks_in(student) == hooks_in(teacher) == hooks_in(ema) == 0


def test_second_wrapper_on_a_student_is_refused_and_dropped_ones_leave_no_hook():
    teacher, student = dinov3(depth=2, seed=0), dinov3(depth=2, seed=1)
    first = HierarchicalSupervision(teacher, student)
    with pytest.raises(RuntimeError, match="already has a HierarchicalSupervision attached.*remove"):
        HierarchicalSupervision(dinov3(depth=2, seed=2), student)
    first.remove()
    second = HierarchicalSupervision(teacher, student)  # fine once the first is removed
    del second
    gc.collect()
    for _ in range(5):  # created and dropped without remove(): their hooks go with them
        HierarchicalSupervision(teacher, student)
    gc.collect()
    assert hooks_in(student) == hooks_in(teacher) == 0


def test_pending_captures_are_bounded():
    teacher, student = MiniViT(), MiniViT()
    hs = HierarchicalSupervision(teacher, student, student_options={"max_pending": 4})
    thermal = torch.rand(2, 3, 16, 16)
    with pytest.warns(UserWarning, match="max_pending=4.*hs.clear") as record:
        for _ in range(20):
            student(thermal)  # grad-enabled passes without hs(rgb)
    assert len(record) == 1 and hs.student_tap.pending == 4
    out = hs(torch.rand(8, 3, 16, 16) * 255)  # the last 4 forwards
    assert torch.isfinite(out.loss)
    default = HierarchicalSupervision(MiniViT(), MiniViT())
    assert default.student_tap.max_pending == 32
    with pytest.raises(ValueError, match="max_pending"):
        HierarchicalSupervision(MiniViT(), MiniViT(), student_options={"max_pending": 0})


class Boom(nn.Module):
    """Wraps a module; raises while ``armed`` (an OOM, a NaN check, a bad batch inside the student's forward)."""

    def __init__(self, inner: nn.Module) -> None:
        super().__init__()
        self.inner, self.armed = inner, False

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.armed:
            raise RuntimeError("boom")
        return self.inner(x)


@pytest.mark.parametrize("where", ["block 1", "final norm"])
def test_a_forward_that_raises_does_not_poison_the_next_step(where):
    teacher, student = dinov3(depth=2, seed=0), dinov3(depth=2, seed=1)
    thermal, rgb = images()
    if where == "block 1":
        student.blocks[1].mlp = Boom(student.blocks[1].mlp)
        bomb = student.blocks[1].mlp
    else:
        student.norm = Boom(student.norm)
        bomb = student.norm
    hs = HierarchicalSupervision(teacher, student)
    bomb.armed = True
    with pytest.raises(RuntimeError, match="boom"):
        student(thermal)
    assert hs.student_tap.pending == 0  # the failed forward left nothing behind
    bomb.armed = False
    student(thermal)
    with torch.no_grad():
        ref = hierarchical_loss(
            timm_maps(student, thermal, [0, 1]),
            timm_maps(teacher, imagenet(rgb), [0, 1]),
            confidence=plain_confidence(rgb),
        )
    assert_output_equal(hs(rgb), ref)


def test_swin_student_with_a_dinov3_teacher():
    """A hierarchical student (timm Swin, 4 stages of widths 16..128 and grids 16x32..2x4) and a DINOv3 teacher
    (4x8 grid): projectors per width, teacher maps resized to each stage's grid, loss = the equations on those."""
    torch.manual_seed(0)
    student = timm.create_model(
        "swin_tiny_patch4_window7_224", pretrained=False, num_classes=0, embed_dim=16, depths=(1, 1, 1, 1),
        num_heads=(1, 1, 1, 1), window_size=4, img_size=(64, 128), drop_path_rate=0.0,
    ).double()  # fmt: skip
    teacher = dinov3(depth=4, dim=32, seed=3)
    thermal, rgb = images(size=(64, 128))
    hs = HierarchicalSupervision(teacher, student)
    assert hs.student_tap.widths == (16, 32, 64, 128) and hs.teacher_layers == (0, 1, 2, 3)
    assert [type(p).__name__ for p in hs.projectors] == ["Conv2d", "Identity", "Conv2d", "Conv2d"]
    student(thermal)
    out = hs(rgb)
    with torch.no_grad():
        own = student.forward_intermediates(thermal, indices=[0, 1, 2, 3], norm=False, intermediates_only=True)
        t_maps = timm_maps(teacher, imagenet(rgb), [0, 1, 2, 3])
        pairs_s = [proj(m) for proj, m in zip(hs.projectors, own, strict=True)]
        pairs_t = []
        for s_map, t_map in zip(pairs_s, t_maps, strict=True):
            shrink = t_map.shape[-2] > s_map.shape[-2]
            pairs_t.append(
                F.interpolate(t_map, size=s_map.shape[-2:], mode="bilinear", align_corners=False, antialias=shrink)
            )
        ref = hierarchical_loss(pairs_s, pairs_t, confidence=plain_confidence(rgb))
    assert [tuple(t.shape[-2:]) for t in pairs_t] == [(16, 32), (8, 16), (4, 8), (2, 4)]
    assert_output_equal(out, ref)
    out.loss.backward()
    assert all(p.grad is not None for p in hs.projectors.parameters())
    hs.remove()


# ---------------------------------------------------------------------------------------------------------------------
# AMP, checkpointing, compile
# ---------------------------------------------------------------------------------------------------------------------
def test_autocast_gives_finite_float32_losses():
    teacher, student = dinov3(depth=2, seed=0, dtype=torch.float32), dinov3(depth=2, dim=24, seed=1).float()
    hs = HierarchicalSupervision(teacher, student)  # with projectors
    thermal, rgb = images()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        student(thermal.float())
        out = hs(rgb.float())
    assert hs.student_tap.blocks  # the maps came out of bf16 blocks
    for value in (out.loss, out.map_loss, out.cos_loss, out.kl_loss, out.per_layer):
        assert value.dtype == torch.float32 and torch.isfinite(value).all()
    out.loss.backward()
    assert all(torch.isfinite(p.grad).all() for p in hs.parameters())


def test_grad_checkpointing_gives_the_same_loss_and_gradients():
    teacher = dinov3(depth=2, seed=0)
    thermal, rgb = images()
    results = []
    for checkpointing in (False, True):
        student = dinov3(depth=2, seed=1)
        student.set_grad_checkpointing(checkpointing)
        hs = HierarchicalSupervision(teacher, student)
        student(thermal)
        out = hs(rgb)
        out.loss.backward()
        results.append((out, [p.grad for p in student.parameters()]))
        hs.remove()
    assert_output_equal(results[0][0], results[1][0])
    for a, b in zip(results[0][1], results[1][1], strict=True):
        assert (a is None) == (b is None)
        if a is not None:
            torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)


def test_compiled_student_gives_the_eager_loss():
    teacher = dinov3(depth=1, dim=16, seed=0, dtype=torch.float32)
    student = dinov3(depth=1, dim=16, seed=1, dtype=torch.float32)
    thermal, rgb = torch.rand(2, 3, 16, 32), torch.rand(2, 3, 16, 32) * 255
    hs = HierarchicalSupervision(teacher, student)  # hooks first, then compile
    student(thermal)
    eager = hs(rgb)
    eager.loss.backward()
    eager_grad = student.blocks[0].mlp.fc1.weight.grad.clone()
    student.zero_grad()
    compiled = torch.compile(student, backend="aot_eager")  # dynamo + AOT autograd; inductor adds only codegen time
    compiled(thermal)
    out = hs(rgb)
    out.loss.backward()
    assert_output_equal(out, eager, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(student.blocks[0].mlp.fc1.weight.grad, eager_grad, rtol=1e-4, atol=1e-6)


# ---------------------------------------------------------------------------------------------------------------------
# errors and helpers
# ---------------------------------------------------------------------------------------------------------------------
def test_errors_say_what_to_do():
    teacher, student = dinov3(depth=2, seed=0), dinov3(depth=2, seed=1)
    thermal, rgb = images()
    hs = HierarchicalSupervision(teacher, student)
    with pytest.raises(RuntimeError, match="no student forward was captured.*with grad enabled before hs"):
        hs(rgb)
    with torch.no_grad():
        student(thermal)
    with pytest.raises(RuntimeError, match="no student forward was captured"):
        hs(rgb)
    student(thermal)
    with pytest.raises(ValueError, match=r"rgb has batch 1 but .* 2 samples in total \(1 forward"):
        hs(rgb[:1])
    assert hs.student_tap.pending == 0  # a failed call releases the captures too
    student(thermal)
    student(thermal)
    with pytest.raises(ValueError, match=r"4 samples in total \(2 forward.*torch.cat\(\[rgb_left, rgb_right\]\)"):
        hs(rgb)
    hs.remove()
    with pytest.raises(ValueError, match="share parameters"):
        HierarchicalSupervision(student, student)
    with pytest.raises(ValueError, match=r"layer index 5 is out of range .* valid indices are -2\.\.1"):
        HierarchicalSupervision(teacher, student, layers=[5])
    with pytest.raises(ValueError, match=r"^teacher: layer index 9 is out of range"):
        HierarchicalSupervision(teacher, student, teacher_layers=[0, 9])
    with pytest.raises(ValueError, match=r"^student: cannot find the blocks of Linear"):
        HierarchicalSupervision(teacher, nn.Linear(2, 2))
    with pytest.raises(ValueError, match=r"one teacher block per student layer \(2\)"):
        HierarchicalSupervision(teacher, student, teacher_layers=[0])
    with pytest.raises(ValueError, match="widths .* differ .* projector='auto'"):
        HierarchicalSupervision(dinov3(depth=2, dim=48), student, projector=None)
    with pytest.raises(ValueError, match="verification must be one of"):
        HierarchicalSupervision(teacher, student, verification="student")
    with pytest.raises(ValueError, match="student_options accepts"):
        HierarchicalSupervision(teacher, student, student_options={"layers": [0]})
    with pytest.raises(ValueError, match="teacher_input_std must be positive"):
        HierarchicalSupervision(teacher, student, teacher_input_std=(1.0, 0.0, 1.0), max_value=1.0)
    assert hooks_in(student) == hooks_in(teacher) == 0  # failed constructions leave no hook behind


def test_widths_of_models_without_embed_dim_are_asked_for():
    class Encoder(nn.Module):
        def __init__(self, width: int) -> None:
            super().__init__()
            self.blocks = nn.Sequential(nn.Conv2d(3, width, 3, padding=1), nn.Conv2d(width, width, 3, padding=1))

        def forward(self, x):
            return self.blocks(x)

    teacher, student = Encoder(8).double(), Encoder(4).double()
    with pytest.raises(ValueError, match="student and teacher .*pass student_width and teacher_width="):
        HierarchicalSupervision(teacher, student)
    hs = HierarchicalSupervision(
        teacher, student, student_width=4, teacher_width=[8, 8], verification=None, teacher_normalization=None
    )  # no normalization: the teacher gets rgb as it is
    hs.double()
    x, rgb = torch.rand(2, 3, 6, 6, dtype=torch.float64), torch.rand(2, 3, 6, 6, dtype=torch.float64)
    student(x)
    out = hs(rgb)
    s_maps = [student.blocks[0](x), student.blocks(x)]
    t_maps = [teacher.blocks[0](rgb), teacher.blocks(rgb)]
    ref = hierarchical_loss([p(m) for p, m in zip(hs.projectors, s_maps, strict=True)], t_maps, verification=None)
    assert_output_equal(out, ref)


def test_spaced_layers():
    assert spaced_layers(range(12), 12, 24) == list(range(1, 24, 2))
    assert spaced_layers(range(12), 12, 12) == list(range(12))
    assert spaced_layers([0, 1, 2, 3], 4, 2) == [0, 0, 1, 1]
    assert spaced_layers([3, 7, 11], 12, 24) == [7, 15, 23]
    with pytest.raises(ValueError, match="out of range 0..11"):
        spaced_layers([12], 12, 24)


def test_supervision_output_is_the_functional_one():
    assert SupervisionOutput is FunctionalOutput and supervision.SupervisionOutput is FunctionalOutput
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        HierarchicalSupervision(dinov3(depth=1), dinov3(depth=1, seed=1)).remove()
