"""HierarchicalSupervision in the loops users already have (issue 17): encoders from other code (token stages with
grids and widths of their own, as the official MSCRF Swin), the explicit path beside the hooks, activation
checkpointing with a backward before ``hs(rgb)``, a student compiled before the wrapper, and a bf16 teacher.

Every reference here is computed without the wrapper: the model's own outputs, the loss of
:func:`~thermo_distill.functional.hierarchical_loss` on them, the equation of the confidence written out.
"""

from __future__ import annotations

import copy

import pytest
import timm
import torch
import torch.nn.functional as F
from torch import nn
from transformers import Dinov2WithRegistersConfig, Dinov2WithRegistersModel

from thermo_distill import HierarchicalSupervision
from thermo_distill.features import live_taps
from thermo_distill.functional import hierarchical_loss

pytestmark = pytest.mark.usefixtures("one_thread")

MEAN, STD = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)


def imagenet(rgb: torch.Tensor) -> torch.Tensor:
    """(rgb / 255 - mean_c) / std_c, channel by channel: what the wrapper must feed a DINOv3 teacher."""
    out = torch.empty_like(rgb)
    for c in range(3):
        out[:, c] = (rgb[:, c] / 255 - MEAN[c]) / STD[c]
    return out


def plain_confidence(rgb: torch.Tensor) -> torch.Tensor:
    unit = rgb.double().clamp(0, 255) / 255
    y = 0.2126 * unit[:, 0] + 0.7152 * unit[:, 1] + 0.0722 * unit[:, 2]
    mean = y.mean(dim=(1, 2))
    return (mean + ((y - mean[:, None, None]) ** 2).mean(dim=(1, 2)).sqrt() / 0.5) / 2


def dinov3(depth: int = 4, dim: int = 32, seed: int = 0, dtype=torch.float64) -> nn.Module:
    torch.manual_seed(seed)
    model = timm.create_model(
        "vit_small_patch16_dinov3", pretrained=False, depth=depth, embed_dim=dim, num_heads=2, init_values=1.0
    )
    return model.to(dtype)


def assert_output_equal(out, ref, rtol=1e-10, atol=1e-12):
    for name in ("loss", "map_loss", "cos_loss", "kl_loss", "per_layer"):
        torch.testing.assert_close(getattr(out, name), getattr(ref, name), rtol=rtol, atol=atol)


def hooks_in(model: nn.Module) -> int:
    return sum(len(m._forward_hooks) + len(m._forward_pre_hooks) for m in model.modules())


# ---------------------------------------------------------------------------------------------------------------------
# a stand-in for the official MSCRF Swin (UkcheolShin/SupDepth4Thermal, models/network/ms_crf/swin_transformer.py),
# written here with the same behaviour: token stages (B, H*W, C) on a grid that halves every stage, widths doubling
# (a `num_features` list), stage forwards returning (tokens, H, W, merged tokens, H/2, W/2), no timm feature_info.
# ---------------------------------------------------------------------------------------------------------------------
class TokenStage(nn.Module):
    def __init__(self, dim: int, last: bool, return_grid: bool) -> None:
        super().__init__()
        self.mix = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, 2 * dim), nn.GELU(), nn.Linear(2 * dim, dim))
        self.merge = None if last else nn.Sequential(nn.LayerNorm(4 * dim), nn.Linear(4 * dim, 2 * dim))
        self.return_grid = return_grid

    def forward(self, x: torch.Tensor, height: int, width: int):
        x = x + self.mix(x)
        if self.merge is None:
            merged, half = x, (height, width)
        else:  # 2x2 patch merging, padded to even sizes as Swin's PatchMerging does
            b, _, c = x.shape
            grid = F.pad(x.view(b, height, width, c), (0, 0, 0, width % 2, 0, height % 2))
            quads = [grid[:, 0::2, 0::2], grid[:, 1::2, 0::2], grid[:, 0::2, 1::2], grid[:, 1::2, 1::2]]
            merged = self.merge(torch.cat(quads, -1).flatten(1, 2))
            half = ((height + 1) // 2, (width + 1) // 2)
        if self.return_grid:
            return x, height, width, merged, *half
        return x, merged, half


class TokenSwin(nn.Module):
    """4 token stages, widths embed_dim * 2^i, grids (H/4) / 2^i; returns each stage's map (B, C, H_i, W_i)."""

    def __init__(self, embed_dim: int = 8, widths_list: bool = True, return_grid: bool = True) -> None:
        super().__init__()
        self.embed_dim = embed_dim
        self.patch_embed = nn.Conv2d(3, embed_dim, 4, stride=4)
        self.patch_embed.patch_size = (4, 4)
        self.layers = nn.ModuleList(TokenStage(embed_dim * 2**i, i == 3, return_grid) for i in range(4))
        if widths_list:
            self.num_features = [embed_dim * 2**i for i in range(4)]

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        x = self.patch_embed(x)
        height, width = x.shape[-2:]
        x = x.flatten(2).transpose(1, 2)
        outs = []
        for layer in self.layers:
            result = layer(x, height, width)
            if layer.return_grid:
                out, out_h, out_w, x, height, width = result
            else:
                (out, x, (next_h, next_w)), out_h, out_w = result, height, width
                height, width = next_h, next_w
            outs.append(out.view(-1, out_h, out_w, out.shape[-1]).permute(0, 3, 1, 2))
        return tuple(outs)


def stage_reference(hs: HierarchicalSupervision, student_maps, teacher, rgb):
    """The loss on the model's own stage maps: projectors, teacher maps (on the normalized image) resized to each
    stage grid, the luminance confidence of the raw image."""
    order = list(hs.teacher_layers)
    with torch.no_grad():
        teacher_maps = teacher.forward_intermediates(
            imagenet(rgb), indices=sorted(set(order)), norm=False, intermediates_only=True
        )
    pairs_s, pairs_t = [], []
    for projector, s_map, index in zip(hs.projectors, student_maps, order, strict=True):
        s_map = projector(s_map)
        t_map = teacher_maps[sorted(set(order)).index(index)]
        shrink = t_map.shape[-2] > s_map.shape[-2]
        pairs_s.append(s_map)
        pairs_t.append(
            F.interpolate(t_map, size=s_map.shape[-2:], mode="bilinear", align_corners=False, antialias=shrink)
        )
    return hierarchical_loss(pairs_s, pairs_t, confidence=plain_confidence(rgb))


@pytest.mark.parametrize("how", ["detected", "blocks='layers'", "no grid in the output"])
def test_token_stage_encoder_from_other_code_is_supervised_without_glue(how):
    torch.manual_seed(0)
    student = TokenSwin(return_grid=how != "no grid in the output").double()
    teacher = dinov3()
    options = {"student_options": {"blocks": "layers"}} if how == "blocks='layers'" else {}
    hs = HierarchicalSupervision(teacher, student, **options)
    assert hs.student_tap.widths == (8, 16, 32, 64) and hs.student_tap.width_sources[0] == "num_features"
    assert [type(p).__name__ for p in hs.projectors] == ["Conv2d", "Conv2d", "Identity", "Conv2d"]
    thermal, rgb = torch.rand(2, 3, 64, 96, dtype=torch.float64), torch.rand(2, 3, 64, 96, dtype=torch.float64) * 255
    own = student(thermal)  # the model's own maps: its grids are 16x24, 8x12, 4x6, 2x3
    out = hs(rgb)
    assert [tuple(m.shape[-2:]) for m in own] == [(16, 24), (8, 12), (4, 6), (2, 3)]
    assert_output_equal(out, stage_reference(hs, own, teacher, rgb))
    out.loss.backward()
    # the alignment gradient reaches every tensor of the encoder (stages, merges, patch embedding)
    missing = [name for name, p in student.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert missing == []
    hs.remove()


def test_stage_widths_that_cannot_be_read_are_asked_for_and_wrong_guesses_fail_at_the_first_call():
    torch.manual_seed(1)
    teacher = dinov3()
    student = TokenSwin(widths_list=False).double()  # nothing says the stage widths
    with pytest.raises(ValueError, match=r"cannot read the channel count of the student .*pass student_width="):
        HierarchicalSupervision(teacher, student)
    hs = HierarchicalSupervision(teacher, student, student_width=[8, 16, 32, 64])
    thermal, rgb = torch.rand(2, 3, 64, 96, dtype=torch.float64), torch.rand(2, 3, 64, 96, dtype=torch.float64) * 255
    own = student(thermal)
    assert_output_equal(hs(rgb), stage_reference(hs, own, teacher, rgb))
    hs.remove()
    # blocks given, widths guessed from the model's embed_dim (8 for every stage): the first call says what the
    # stages really output and what to pass (before: four 8->32 projectors, then a patch-dropout message)
    hs = HierarchicalSupervision(teacher, student, student_options={"blocks": "layers"})
    assert hs.student_tap.widths == (8, 8, 8, 8)
    student(thermal)
    with pytest.raises(ValueError, match=r"outputs 16 channels, but .* built for 8 .*student_width=\(8, 16, 32, 64\)"):
        hs(rgb)
    assert hs.student_tap.pending == 0  # released
    hs.remove()


def test_every_hint_names_an_argument_that_exists():
    teacher = dinov3(depth=2)

    class NoBlocks(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.body = nn.ModuleList([nn.Conv2d(3, 8, 4, stride=4), nn.Conv2d(8, 8, 3, padding=1)])

        def forward(self, x):
            for module in self.body:
                x = module(x)
            return x

    with pytest.raises(
        ValueError, match=r'^student: cannot find the blocks .*pass student_options=\{"blocks": \.\.\.\}'
    ):
        HierarchicalSupervision(teacher, NoBlocks())
    hs = HierarchicalSupervision(teacher, NoBlocks().double(), student_options={"blocks": "body"})  # it exists
    hs.remove()
    # token counts no grid explains: the hint names the options of the wrapper, strides included
    student = TokenSwin(return_grid=False).double()
    hs = HierarchicalSupervision(teacher, student, student_options={"strides": [4, 8, 16, 64]})
    student(torch.rand(1, 3, 64, 96, dtype=torch.float64))
    with pytest.raises(ValueError, match=r'block 3 output 6 tokens.*student_options=\{"strides": \.\.\.\}'):
        hs(torch.rand(1, 3, 64, 96, dtype=torch.float64) * 255)
    hs.remove()
    hs = HierarchicalSupervision(teacher, student, student_options={"strides": [4, 8, 16, 32]})  # the right ones
    student(torch.rand(1, 3, 64, 96, dtype=torch.float64))
    assert torch.isfinite(hs(torch.rand(1, 3, 64, 96, dtype=torch.float64) * 255).loss)
    hs.remove()


# ---------------------------------------------------------------------------------------------------------------------
# the explicit path: maps passed in, the same loss as the hooks
# ---------------------------------------------------------------------------------------------------------------------
def test_explicit_maps_give_the_hook_loss_timm_forward_intermediates_and_tokens():
    teacher, student = dinov3(depth=3, dim=48, seed=0), dinov3(depth=3, dim=32, seed=1)  # projectors too
    thermal, rgb = torch.rand(2, 3, 32, 64, dtype=torch.float64), torch.rand(2, 3, 32, 64, dtype=torch.float64) * 255
    hs = HierarchicalSupervision(teacher, student)
    student(thermal)
    hooked = hs(rgb)
    maps = student.forward_intermediates(thermal, indices=[0, 1, 2], norm=False, intermediates_only=True)
    hs.clear()  # that extraction ran the hooked student too
    explicit = hs(rgb, student_maps=maps)
    assert_output_equal(explicit, hooked)
    # tokens without their prefix (timm NLC, dinov3 get_intermediate_layers(reshape=False)), at the rgb size
    tokens = student.forward_intermediates(thermal, indices=[0, 1, 2], output_fmt="NLC", intermediates_only=True)
    hs.clear()
    assert tokens[0].shape == (2, 2 * 4, 32)
    assert_output_equal(hs(rgb, student_maps=tokens), hooked)
    explicit.loss.backward()
    assert student.blocks[0].attn.qkv.weight.grad.abs().sum() > 0
    student(thermal)
    with pytest.raises(ValueError, match="student_maps=.*capture=False"):
        hs(rgb, student_maps=maps)  # captures and maps at once: ambiguous
    assert hs.student_tap.pending == 0
    with pytest.raises(ValueError, match=r"student_maps: expected 3 outputs, one per entry of layers \[0, 1, 2\]"):
        hs(rgb, student_maps=maps[:2])
    hs.remove()


def test_explicit_hidden_states_of_hugging_face_and_a_student_without_hooks():
    config = Dinov2WithRegistersConfig(
        hidden_size=32, num_hidden_layers=2, num_attention_heads=2, intermediate_size=64, patch_size=8,
        image_size=32, num_register_tokens=4,
    )  # fmt: skip
    torch.manual_seed(0)
    teacher, student = Dinov2WithRegistersModel(config).double(), Dinov2WithRegistersModel(config).double()
    thermal, rgb = torch.rand(2, 3, 24, 48, dtype=torch.float64), torch.rand(2, 3, 48, 96, dtype=torch.float64) * 255
    hs = HierarchicalSupervision(teacher, student)
    student(pixel_values=thermal)
    hooked = hs(rgb)  # the teacher's 6x12 grid is resized to the student's 3x6
    hs.remove()
    # capture=False: no hook on the student at all (fullgraph compile, FSDP2, exported models); maps passed in
    hs = HierarchicalSupervision(teacher, student, capture=False)
    assert hooks_in(student) == 0
    hidden = student(pixel_values=thermal, output_hidden_states=True).hidden_states  # (B, 1 + 4 + 3*6, C)
    with pytest.raises(ValueError, match=r"block 0 output 23 tokens"):
        hs(rgb, student_maps=hidden[1:])  # the rgb size is not the student's: the grid does not fit
    explicit = hs(rgb, student_maps=hidden[1:], student_size=(24, 48))
    assert_output_equal(explicit, hooked)
    with pytest.raises(RuntimeError, match=r"capture=False .*hs\(rgb, student_maps="):
        hs(rgb)
    copied = copy.deepcopy(hs)  # copies keep the contract: no student hooks (transformers keeps hooks of its own)
    assert live_taps(copied.student) == [] and copied.capture is False
    hs.remove()
    assert hs.removed and hooks_in(teacher) == 0
    with pytest.raises(RuntimeError, match="was removed"):
        hs(rgb, student_maps=hidden[1:])


# ---------------------------------------------------------------------------------------------------------------------
# activation checkpointing, compile order, bf16 teacher
# ---------------------------------------------------------------------------------------------------------------------
def test_checkpointed_student_with_a_backward_before_hs():
    """Before: a backward before hs(rgb) recomputed the checkpointed blocks, the recomputation stopped early,
    the always_call hooks saw output=None and deleted the capture ("run the student with grad enabled")."""
    teacher = dinov3(depth=2, seed=0)
    thermal, rgb = torch.rand(2, 3, 32, 64, dtype=torch.float64), torch.rand(2, 3, 32, 64, dtype=torch.float64) * 255
    results = []
    for checkpointing, backward_first in ((False, False), (True, True), (True, False)):
        student = dinov3(depth=2, seed=1)
        student.set_grad_checkpointing(checkpointing)
        hs = HierarchicalSupervision(teacher, student)
        features = student.forward_features(thermal)
        task_loss = features.square().mean()
        if backward_first:  # e.g. the task loss's backward first, then the alignment's
            task_loss.backward(retain_graph=True)
            out = hs(rgb)
            out.loss.backward()
        else:  # the usual order
            out = hs(rgb)
            (task_loss + out.loss).backward()
        results.append((out, {n: p.grad.clone() for n, p in student.named_parameters() if p.grad is not None}))
        hs.remove()
    reference_out, reference_grads = results[0]
    for out, grads in results[1:]:
        assert_output_equal(out, reference_out)
        assert grads.keys() == reference_grads.keys()
        for name, grad in grads.items():
            torch.testing.assert_close(grad, reference_grads[name], rtol=1e-9, atol=1e-12)


def test_student_compiled_and_run_before_the_wrapper_names_cause_and_fix():
    teacher, student = dinov3(depth=1, dim=16, seed=0).float(), dinov3(depth=1, dim=16, seed=1).float()
    compiled = torch.compile(student, backend="eager")  # graph capture only: cheap
    thermal, rgb = torch.rand(2, 3, 16, 32), torch.rand(2, 3, 16, 32) * 255
    compiled(thermal)  # compiled and run before the wrapper existed: its graph has no hooks
    hs = HierarchicalSupervision(teacher, compiled)
    try:
        compiled(thermal)
        with pytest.raises(RuntimeError, match=r"compiled and run before this wrapper .*torch.compiler.reset\(\)"):
            hs(rgb)
        torch.compiler.reset()  # the fix the message names
        compiled(thermal)
        assert torch.isfinite(hs(rgb).loss)
    finally:
        hs.remove()
        torch.compiler.reset()


def test_bf16_teacher_with_float32_losses():
    teacher32, student = dinov3(depth=2, dim=32, seed=0, dtype=torch.float32), dinov3(depth=2, dim=24, seed=1).float()
    teacher16 = copy.deepcopy(teacher32)
    thermal, rgb = torch.rand(2, 3, 32, 64), torch.rand(2, 3, 32, 64) * 255
    reference = HierarchicalSupervision(teacher32, student)
    student(thermal)
    ref = reference(rgb)
    projectors = reference.projectors.state_dict()
    reference.remove()
    hs = HierarchicalSupervision(teacher16, student, teacher_dtype=torch.bfloat16)
    hs.projectors.load_state_dict(projectors)
    assert all(p.dtype == torch.bfloat16 for p in teacher16.parameters())
    seen = []
    teacher16.patch_embed.register_forward_pre_hook(lambda module, args: seen.append(args[0].dtype))
    hs.float()  # .to()/.float() keep the teacher in its declared dtype
    assert all(p.dtype == torch.bfloat16 for p in teacher16.parameters())
    student(thermal)
    out = hs(rgb)
    assert seen == [torch.bfloat16]
    for value in (out.loss, out.map_loss, out.cos_loss, out.kl_loss, out.per_layer):
        assert value.dtype == torch.float32 and torch.isfinite(value).all()
    torch.testing.assert_close(out.loss, ref.loss, rtol=0.02, atol=1e-3)  # bf16 has 8 bits of mantissa
    out.loss.backward()
    assert all(torch.isfinite(p.grad).all() for p in hs.parameters())
    assert all(p.grad is None for p in teacher16.parameters())
    hs.remove()
