"""Encoders whose blocks, widths, token order or output layout discovery used to read wrongly (issue 25, S3, S4,
L2, L5-L7): timm Hiera and HF HieraModel (tokens in mask-unit order), timm Swin on the explicit path (NCHW maps
from a model whose blocks are NHWC), explicit tokens with an RGB image of another size, timm Twins (stages that
are lists of blocks), HF SwinModel/Swinv2Model (stage outputs after patch merging) and HF PvtV2Model
(``((tokens,), H, W)`` stage outputs). Tiny random-weight models; each map is compared with the model's own."""

from __future__ import annotations

import copy

import pytest
import timm
import torch
import transformers
from torch import nn

from thermo_distill import EncoderLayout, FeatureTap, HierarchicalSupervision

pytestmark = pytest.mark.usefixtures("one_thread")


def teacher_vit(dim: int = 16) -> nn.Module:
    torch.manual_seed(1)
    return timm.create_model(
        "vit_small_patch16_dinov3", pretrained=False, num_classes=0, depth=2, embed_dim=dim, num_heads=1
    ).eval()


def student_maps_and_hooks(model: nn.Module, x: torch.Tensor, **kw) -> list[torch.Tensor]:
    with FeatureTap(model, **kw) as tap, torch.no_grad():
        model(x)
        return tap.pop()


# ---------------------------------------------------------------------------------------------------------------------
# S3: Hiera's tokens are in mask-unit order: refused with the way forward, never reshaped in raster order
# ---------------------------------------------------------------------------------------------------------------------
def timm_hiera() -> nn.Module:
    torch.manual_seed(0)
    return timm.create_model(
        "hiera_tiny_224", pretrained=False, num_classes=0, embed_dim=8, num_heads=1, stages=(1, 2, 1, 1),
        img_size=(64, 64),
    ).eval()  # fmt: skip


def test_timm_hiera_tokens_are_refused_and_the_explicit_path_reads_forward_intermediates():
    model = timm_hiera()
    x = torch.randn(2, 3, 64, 64)
    tap = FeatureTap(model)
    layout = tap.encoder_layout
    # its stages, as feature_info names them (one `blocks` list across stages of different widths)
    assert layout.kind == "hierarchical" and layout.blocks == ("blocks.0", "blocks.2", "blocks.3", "blocks.4")
    assert layout.widths == (8, 16, 32, 64) and layout.token_order == "mask-unit" and layout.patch_size == (4, 4)
    assert "tokens in mask-unit order" in str(layout)
    with torch.no_grad():
        model(x)
    with pytest.raises(ValueError, match=r"block 0 of Hiera returned tokens in mask-unit order.*capture=False.*"
                       r"forward_intermediates\(x, indices=list\(hs.layers\)"):  # fmt: skip
        tap.pop()
    # configured as the old errors asked (patch size, then strides): still refused, the order is the model's
    with FeatureTap(model, patch_size=4, strides=[4, 8, 16, 32]) as configured, torch.no_grad():
        model(x)
        with pytest.raises(ValueError, match="mask-unit order"):
            configured.pop()
    with torch.no_grad():
        own = model.forward_intermediates(x, indices=[0, 1, 2, 3], intermediates_only=True)
    for got, ref in zip(tap.maps_from(own), own, strict=True):  # NCHW maps in place: taken as they are
        assert torch.equal(got, ref)
    tap.remove()
    # what the raster reshape used to give: the right values in the wrong places (so refusing is needed)
    unrolled = []
    handle = model.blocks[0].register_forward_hook(lambda m, a, out: unrolled.append(out))
    with torch.no_grad():
        model(x)
    handle.remove()
    raster = unrolled[0].transpose(1, 2).reshape(own[0].shape)
    same_values = torch.allclose(raster.flatten(2).sort(-1).values, own[0].flatten(2).sort(-1).values)
    assert same_values and (raster - own[0]).abs().max() > 0.1
    # the wrapper on a Hiera student: the hook path is refused, the explicit path trains
    teacher = teacher_vit()
    with HierarchicalSupervision(teacher, model, layers=[0, 3]) as hs:
        model(x)
        with pytest.raises(ValueError, match="mask-unit order"):
            hs(torch.rand(2, 3, 64, 64) * 255)
    with HierarchicalSupervision(teacher, model, layers=[0, 3], capture=False) as hs:
        maps = model.forward_intermediates(x, indices=list(hs.layers), intermediates_only=True)
        out = hs(torch.rand(2, 3, 64, 64) * 255, student_maps=maps)
        out.loss.backward()
        assert torch.isfinite(out.loss) and model.blocks[0].attn.qkv.weight.grad is not None


def test_hf_hiera_is_found_refused_and_its_reshaped_hidden_states_are_read_nhwc():
    torch.manual_seed(0)
    config = transformers.HieraConfig(image_size=[64, 64], embed_dim=8, depths=[1, 1, 1, 1], num_heads=[1, 1, 1, 1])
    model = transformers.HieraModel(config).eval()
    x = torch.randn(2, 3, 64, 64)
    tap = FeatureTap(model)
    layout = tap.encoder_layout
    assert (layout.kind, layout.blocks, layout.widths) == ("hierarchical", "encoder.stages", (8, 16, 32, 64))
    assert (layout.prefix_tokens, layout.patch_size, layout.token_order) == (0, (4, 4), "mask-unit")
    with torch.no_grad():
        out = model(pixel_values=x, output_hidden_states=True)
    with pytest.raises(ValueError, match="mask-unit order.*reshaped_hidden_states.*maps_layout='NHWC'"):
        tap.pop()
    nhwc = list(out.reshaped_hidden_states[1:])  # (B, H, W, C) per stage
    assert [tuple(m.shape) for m in nhwc] == [(2, 16, 16, 8), (2, 8, 8, 16), (2, 4, 4, 32), (2, 2, 2, 64)]
    for got, ref in zip(tap.maps_from(nhwc, layout="NHWC"), nhwc, strict=True):
        assert torch.equal(got, ref.permute(0, 3, 1, 2))
    # read as NCHW (the default for maps passed) they contradict the widths: an error naming the option
    with pytest.raises(ValueError, match=r"read as NCHW .* 16 channels, but the block is 8 wide.*maps_layout='NHWC'"):
        tap.maps_from(nhwc)
    with pytest.raises(ValueError, match="mask-unit order"):  # tokens passed are refused too (HF hidden_states)
        tap.maps_from(list(out.hidden_states[1:]), image_size=(64, 64))
    tap.remove()


# ---------------------------------------------------------------------------------------------------------------------
# S4: explicit maps are read in their own layout (forward_intermediates: NCHW), not the blocks' (timm Swin: NHWC)
# ---------------------------------------------------------------------------------------------------------------------
def timm_swin(dim: int) -> nn.Module:
    torch.manual_seed(0)
    return timm.create_model(
        "swin_tiny_patch4_window7_224", pretrained=False, num_classes=0, embed_dim=dim, depths=(1, 1, 1, 1),
        num_heads=(1, 1, 1, 1), window_size=4, img_size=(64, 128),
    ).eval()  # fmt: skip


def test_timm_swin_forward_intermediates_are_read_nchw_on_the_explicit_path():
    model = timm_swin(32)  # stage 0 is 32 wide on a 16 x 32 grid: its NCHW map read as NHWC keeps 32 "channels"
    x = torch.randn(2, 3, 64, 128)
    hooked = student_maps_and_hooks(model, x)
    tap = FeatureTap(model, attach=False)
    assert tap.encoder_layout.layout == "NHWC"  # the blocks' layout
    with torch.no_grad():
        nchw = model.forward_intermediates(x, indices=[0, 1, 2, 3], norm=False, intermediates_only=True)
    nhwc = [m.permute(0, 2, 3, 1) for m in nchw]  # channels-last maps of another source, declared as such
    for got, ref in zip(tap.maps_from(nchw), hooked, strict=True):
        assert torch.equal(got, ref)
    for got, ref in zip(tap.maps_from(nhwc, layout="NHWC"), hooked, strict=True):
        assert torch.equal(got, ref)
    with pytest.raises(ValueError, match="layout must be 'NCHW' or 'NHWC'"):
        tap.maps_from(nchw, layout="CHW")
    # the wrapper: the explicit loss equals the hooks' loss, layer 0 alone too
    teacher, rgb = teacher_vit(), torch.rand(2, 3, 64, 128) * 255
    for layers in ([0], None):
        with HierarchicalSupervision(teacher, model, layers=layers) as hs_hooks:
            model(x)
            want = hs_hooks(rgb).loss
            state = hs_hooks.state_dict()
        with HierarchicalSupervision(teacher, model, layers=layers, capture=False) as hs:
            hs.load_state_dict(state)  # the same projectors
            maps = model.forward_intermediates(x, indices=list(hs.layers), norm=False, intermediates_only=True)
            assert torch.allclose(hs(rgb, student_maps=maps).loss, want, atol=1e-6)


# ---------------------------------------------------------------------------------------------------------------------
# L2: explicit tokens with an RGB image of another size than the thermal one: the error names student_size=
# ---------------------------------------------------------------------------------------------------------------------
def test_explicit_tokens_with_rgb_of_another_size_name_student_size():
    torch.manual_seed(0)
    student = timm.create_model("vit_small_patch16_dinov3", pretrained=False, depth=2, embed_dim=16, num_heads=1)
    thermal, rgb = torch.randn(2, 3, 32, 64), torch.rand(2, 3, 64, 128) * 255
    with HierarchicalSupervision(teacher_vit(), student, capture=False) as hs:
        tokens = student.forward_intermediates(thermal, indices=list(hs.layers), output_fmt="NLC",
                                               intermediates_only=True)  # fmt: skip
        with pytest.raises(ValueError, match=r"^student_maps: the tokens do not fit the grid of rgb's size 64x128.*"
                           r"student_size=\(H, W\)\). Otherwise: block 0 output 8 tokens"):  # fmt: skip
            hs(rgb, student_maps=tokens)
        assert torch.isfinite(hs(rgb, student_maps=tokens, student_size=(32, 64)).loss)
        with pytest.raises(ValueError, match=r"^student_maps: block 0 output 8 tokens"):  # given, and wrong
            hs(rgb, student_maps=tokens, student_size=(64, 64))


# ---------------------------------------------------------------------------------------------------------------------
# L5: timm Twins: `blocks` is a list of stage lists, never called; its stages are read from their last blocks
# ---------------------------------------------------------------------------------------------------------------------
def test_timm_twins_stages_are_their_last_blocks_and_lists_are_refused_as_blocks():
    torch.manual_seed(0)
    model = timm.create_model(
        "twins_svt_small", pretrained=False, num_classes=0, embed_dims=(8, 16, 32, 64), num_heads=(1, 1, 1, 1),
        depths=(2, 2, 2, 2), mlp_ratios=(1, 1, 1, 1), sr_ratios=(1, 1, 1, 1), wss=(2, 2, 2, 2),
    ).eval()  # fmt: skip
    x = torch.randn(2, 3, 64, 64)
    tap = FeatureTap(model, attach=False)
    assert tap.kind == "hierarchical" and tap.encoder_layout.blocks == ("blocks.0.1", "blocks.1.1", "blocks.2.1",
                                                                        "blocks.3.1")  # fmt: skip
    assert tap.widths == (8, 16, 32, 64)
    with torch.no_grad():
        own = model.forward_intermediates(x, indices=[0, 1, 2, 3], intermediates_only=True)
    for got, ref in zip(student_maps_and_hooks(model, x), own, strict=True):
        assert torch.equal(got, ref)
    # declared as they are (lists): refused at construction, naming what happened and the fix, not checkpointing
    with pytest.raises(ValueError, match=r"block\(s\) \[0, 1, 2, 3\] of Twins \('blocks.0', a ModuleList\) are "
                       r"never called.*pass blocks= the modules that run.*\[stage\[-1\] for stage in model.blocks\]"
                       ) as error:  # fmt: skip
        FeatureTap(model, blocks="blocks")
    assert "reentrant" not in str(error.value).lower() and "no_grad" not in str(error.value)
    with pytest.raises(ValueError, match=r'never called.*pass student_options=\{"blocks": \.\.\.\}'):
        HierarchicalSupervision(teacher_vit(), model, student_options={"blocks": "blocks"})


# ---------------------------------------------------------------------------------------------------------------------
# L6: HF SwinModel / Swinv2Model: no class token, a width per stage, each stage's own features (before merging)
# ---------------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["Swin", "Swinv2"])
def test_hf_swin_stages_are_their_own_features(name):
    torch.manual_seed(0)
    config = getattr(transformers, f"{name}Config")(
        image_size=64, embed_dim=8, depths=[1, 1, 1, 1], num_heads=[1, 1, 1, 1], window_size=2
    )
    model = getattr(transformers, f"{name}Model")(config).eval()
    x = torch.randn(2, 3, 64, 96)
    tap = FeatureTap(model, attach=False)
    layout = tap.encoder_layout
    assert layout.kind == "hierarchical" and layout.prefix_tokens == 0 and layout.widths == (8, 16, 32, 64)
    assert layout.blocks == tuple(f"encoder.layers.{i}.blocks.0" for i in range(4))
    own = []  # each stage's features before its patch merging, (B, C, H, W), as the model itself states them
    if name == "Swin":
        with torch.no_grad():
            out = model(pixel_values=x, output_hidden_states=True, output_hidden_states_before_downsampling=True)
        own = list(out.reshaped_hidden_states[1:])
    else:  # Swinv2 stages return (merged, before merging, (H, W, H/2, W/2))

        def keep(module, args, out):
            own.append(out[1].unflatten(1, out[2][:2]).permute(0, 3, 1, 2))

        handles = [stage.register_forward_hook(keep) for stage in model.encoder.layers]
        with torch.no_grad():
            model(pixel_values=x)
        for handle in handles:
            handle.remove()
    hooked = student_maps_and_hooks(model, x)
    assert [tuple(m.shape) for m in hooked] == [(2, 8, 16, 24), (2, 16, 8, 12), (2, 32, 4, 6), (2, 64, 2, 3)]
    for got, ref in zip(hooked, own, strict=True):
        assert torch.equal(got, ref)
    # as a student through the wrapper, no option needed
    with HierarchicalSupervision(teacher_vit(), model) as hs:
        model(pixel_values=x)
        out = hs(torch.rand(2, 3, 64, 96) * 255)
        out.loss.backward()
    assert torch.isfinite(out.loss) and model.embeddings.patch_embeddings.projection.weight.grad is not None


# ---------------------------------------------------------------------------------------------------------------------
# L7: HF PvtV2Model: layers return ((tokens,), H, W)
# ---------------------------------------------------------------------------------------------------------------------
def test_hf_pvt_v2_layers_are_found_and_read():
    torch.manual_seed(0)
    config = transformers.PvtV2Config(
        hidden_sizes=[8, 16, 32, 64], depths=[1, 1, 1, 1], num_attention_heads=[1, 1, 1, 1], mlp_ratios=[1, 1, 1, 1]
    )
    model = transformers.PvtV2Model(config).eval()
    x = torch.randn(2, 3, 64, 96)
    with torch.no_grad():
        own = model(pixel_values=x, output_hidden_states=True).hidden_states  # NCHW after each layer
    for blocks in (None, "encoder.layers"):  # found, or as the old hint declared them
        tap = FeatureTap(model, attach=False, blocks=blocks)
        assert tap.widths == (8, 16, 32, 64) and tap.prefix_tokens == 0
        for got, ref in zip(student_maps_and_hooks(model, x, blocks=blocks), own, strict=True):
            assert torch.equal(got, ref)
    with HierarchicalSupervision(teacher_vit(), copy.deepcopy(model)) as hs:
        hs.student(pixel_values=x)
        assert torch.isfinite(hs(torch.rand(2, 3, 64, 96) * 255).loss)


def test_a_tuple_without_a_tensor_in_front_names_the_blocks_option():
    class Odd(nn.Module):
        def forward(self, x):
            return ("not a tensor", x)

    class Model(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.patch_embed = nn.Conv2d(3, 4, 4, stride=4)
            self.blocks = nn.ModuleList([Odd()])

        def forward(self, x):
            return self.blocks[0](self.patch_embed(x))

    model = Model()
    with FeatureTap(model, patch_size=4) as tap:
        model(torch.randn(1, 3, 8, 8))
        with pytest.raises(ValueError, match=r"first element is str, not a tensor .*pass blocks= modules that"):
            tap.pop()


def test_a_declared_raster_order_is_taken_as_it_is():
    model = timm_hiera()
    tap = FeatureTap(model, attach=False, encoder_layout=EncoderLayout(token_order="raster"))
    assert tap.encoder_layout.token_order == "raster" and "mask-unit" not in str(tap.encoder_layout)
    with pytest.raises(ValueError, match="token_order must be 'raster', 'mask-unit' or None"):
        FeatureTap(model, attach=False, encoder_layout=EncoderLayout(token_order="zigzag"))
