"""FeatureTap: captured maps against each library's own intermediate-feature extraction, tiny random models."""

from __future__ import annotations

import pytest
import timm
import torch
from torch import Tensor, nn
from transformers import (
    Dinov2Config,
    Dinov2Model,
    Dinov2WithRegistersConfig,
    Dinov2WithRegistersModel,
    DINOv3ViTConfig,
    DINOv3ViTModel,
)

from thermo_distill.features import FeatureTap, unwrap_model

torch.manual_seed(0)


pytestmark = pytest.mark.usefixtures("one_thread")


# ---------------------------------------------------------------------------------------------------------------------
# tiny models
# ---------------------------------------------------------------------------------------------------------------------
def timm_dinov3(depth: int = 3, dim: int = 32, **kw) -> nn.Module:
    """timm's DINOv3 (an Eva with 1 class + 4 register tokens and RoPE), random weights."""
    return timm.create_model(
        "vit_small_patch16_dinov3", pretrained=False, depth=depth, embed_dim=dim, num_heads=2, **kw
    ).eval()


def timm_reg4(depth: int = 3, dim: int = 32) -> nn.Module:
    """A timm VisionTransformer with 4 register tokens (DINOv2-reg style, patch 14)."""
    return timm.create_model(
        "vit_small_patch14_reg4_dinov2",
        pretrained=False,
        img_size=(28, 56),
        depth=depth,
        embed_dim=dim,
        num_heads=2,
        dynamic_img_size=True,
    ).eval()


def hf_model(kind: str, depth: int = 3, dim: int = 32, patch: int = 8) -> nn.Module:
    common = dict(
        hidden_size=dim, num_hidden_layers=depth, num_attention_heads=2, intermediate_size=2 * dim, patch_size=patch
    )
    if kind == "dinov2":
        return Dinov2Model(Dinov2Config(image_size=32, **common)).eval()
    if kind == "dinov2_reg":
        return Dinov2WithRegistersModel(
            Dinov2WithRegistersConfig(image_size=32, num_register_tokens=4, **common)
        ).eval()
    return DINOv3ViTModel(DINOv3ViTConfig(num_register_tokens=4, **common)).eval()


class _DinoBlock(nn.Module):
    """The facebookresearch/dinov3 ``SelfAttentionBlock`` calling convention: ``blk(x, rope)`` positionally, where
    ``x`` is a tensor (-> tensor) or a list of crops (-> list), and rope is a (sin, cos) pair per crop."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, 2, batch_first=True)
        self.mlp = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, 2 * dim), nn.GELU(), nn.Linear(2 * dim, dim))

    def _one(self, x: Tensor, rope: tuple[Tensor, Tensor]) -> Tensor:
        sin, cos = rope
        h = self.norm1(x)
        patches = h[:, -sin.shape[0] :] * cos + sin  # a stand-in for rotary embedding on the patch tokens
        h = torch.cat([h[:, : -sin.shape[0]], patches], dim=1)
        x = x + self.attn(h, h, h, need_weights=False)[0]
        return x + self.mlp(x)

    def forward(self, x_or_list, rope_or_list=None):
        if isinstance(x_or_list, Tensor):
            return self._one(x_or_list, rope_or_list)
        return [self._one(x, rope) for x, rope in zip(x_or_list, rope_or_list, strict=True)]


class TinyDinoV3(nn.Module):
    """The interface of facebookresearch/dinov3 ``DinoVisionTransformer``: ``patch_embed`` (NHWC output),
    ``cls_token``, ``n_storage_tokens`` storage (register) tokens, an int ``patch_size``, ``blocks`` run on a list
    of crops in ``forward`` and on a tensor in ``get_intermediate_layers``, and a final ``norm``."""

    def __init__(self, dim: int = 32, depth: int = 3, patch_size: int = 8, n_storage_tokens: int = 4) -> None:
        super().__init__()
        self.embed_dim, self.patch_size, self.n_storage_tokens = dim, patch_size, n_storage_tokens
        self.patch_embed = nn.Conv2d(3, dim, patch_size, stride=patch_size)
        self.cls_token = nn.Parameter(torch.randn(1, 1, dim) * 0.02)
        self.storage_tokens = nn.Parameter(torch.randn(1, n_storage_tokens, dim) * 0.02)
        self.blocks = nn.ModuleList(_DinoBlock(dim) for _ in range(depth))
        self.norm = nn.LayerNorm(dim)

    def rope_embed(self, height: int, width: int) -> tuple[Tensor, Tensor]:
        angle = torch.linspace(0, 3, height * width)[:, None] * torch.linspace(0.1, 1, self.embed_dim)[None]
        return angle.sin(), angle.cos()

    def prepare_tokens(self, x: Tensor) -> tuple[Tensor, tuple[int, int]]:
        x = self.patch_embed(x).permute(0, 2, 3, 1)  # (B, H, W, C) like dinov3's PatchEmbed
        b, h, w, _ = x.shape
        tokens = torch.cat(
            [self.cls_token.expand(b, -1, -1), self.storage_tokens.expand(b, -1, -1), x.flatten(1, 2)], 1
        )
        return tokens, (h, w)

    def forward_features_list(self, xs: list[Tensor]) -> list[Tensor]:
        prepared = [self.prepare_tokens(x) for x in xs]
        tokens = [t for t, _ in prepared]
        for blk in self.blocks:
            tokens = blk(tokens, [self.rope_embed(*hw) for _, hw in prepared])
        return [self.norm(t)[:, 0] for t in tokens]

    def forward(self, x):
        return self.forward_features_list([x])[0] if isinstance(x, Tensor) else self.forward_features_list(x)

    def get_intermediate_layers(self, x: Tensor, n: list[int], norm: bool = False) -> list[Tensor]:
        tokens, (h, w) = self.prepare_tokens(x)
        out = []
        for i, blk in enumerate(self.blocks):
            tokens = blk(tokens, self.rope_embed(h, w))
            if i in n:
                out.append(self.norm(tokens) if norm else tokens)
        patches = [t[:, 1 + self.n_storage_tokens :] for t in out]
        return [p.reshape(x.shape[0], h, w, -1).permute(0, 3, 1, 2) for p in patches]


def reference_maps(tokens: Tensor, prefix: int, grid: tuple[int, int]) -> Tensor:
    """Eq. 1 written out: drop the prefix tokens, put the row-major patch sequence on the (H, W) grid."""
    b, _, c = tokens.shape
    patches = tokens[:, prefix:]
    out = torch.empty(b, c, *grid, dtype=tokens.dtype)
    for i in range(grid[0]):
        for j in range(grid[1]):
            out[:, :, i, j] = patches[:, i * grid[1] + j]
    return out


def hooks_in(model: nn.Module) -> int:
    return sum(len(m._forward_hooks) + len(m._forward_pre_hooks) for m in model.modules())


# ---------------------------------------------------------------------------------------------------------------------
# equality with independent extractions
# ---------------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("factory, prefix", [(timm_dinov3, 5), (timm_reg4, 5)], ids=["eva_dinov3", "vit_reg4"])
@pytest.mark.parametrize("norm", [False, True])
def test_timm_matches_forward_intermediates(factory, prefix, norm):
    model = factory()
    patch = model.patch_embed.patch_size[0]
    x = torch.randn(2, 3, 2 * patch, 4 * patch)  # non-square: a 2 x 4 grid
    layers = [0, -1, 1]
    tap = FeatureTap(model, layers, norm=norm)
    assert tap.prefix_tokens == prefix and tap.kind == "timm" and tap.width == 32
    with torch.no_grad():
        expected = model.forward_intermediates(x, indices=[0, 2, 1], norm=norm, intermediates_only=True)
        captured = tap.pop()  # the forward_intermediates call itself is captured
        model(x)
        again = tap.pop()
    # forward_intermediates returns maps in block order (0, 1, 2); layers asks for 0, 2, 1.
    expected = [expected[0], expected[2], expected[1]]
    for got, second, want in zip(captured, again, expected, strict=True):
        assert got.shape == (2, 32, 2, 4)
        torch.testing.assert_close(got, want, rtol=0, atol=0)
        torch.testing.assert_close(second, want, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("kind", ["dinov2", "dinov2_reg", "dinov3"])
def test_huggingface_matches_output_hidden_states(kind):
    model = hf_model(kind)
    prefix = 1 if kind == "dinov2" else 5
    tap = FeatureTap(model)
    assert tap.kind == "huggingface" and tap.prefix_tokens == prefix and tap.depth == 3 and tap.width == 32
    x = torch.randn(2, 3, 24, 40)  # 3 x 5 grid at patch 8
    with torch.no_grad():
        hidden = model(pixel_values=x, output_hidden_states=True).hidden_states  # (embeddings, block 0, ...)
    maps = tap.pop()
    assert len(maps) == 3
    for block, got in enumerate(maps):
        torch.testing.assert_close(got, reference_maps(hidden[block + 1], prefix, (3, 5)), rtol=0, atol=0)


def test_huggingface_norm_is_the_final_layernorm():
    model = hf_model("dinov2_reg")
    tap = FeatureTap(model, [-1], norm=True)
    x = torch.randn(1, 3, 16, 32)
    with torch.no_grad():
        last = model(pixel_values=x).last_hidden_state  # layernorm(last block)
    torch.testing.assert_close(tap.pop()[0], reference_maps(last, 5, (2, 4)), rtol=1e-6, atol=1e-6)


def test_dinov3_repo_interface():
    model = TinyDinoV3().eval()
    tap = FeatureTap(model, [0, 2])
    assert tap.kind == "dinov3" and tap.prefix_tokens == 5 and tap.patch_size == (8, 8)
    x = torch.randn(2, 3, 16, 40)
    with torch.no_grad():
        model(x)  # the list path: blocks get [x] and return [tokens]
        maps = tap.pop()
        expected = model.get_intermediate_layers(x, n=[0, 2])  # the tensor path, computed independently
    for got, want in zip(maps, expected, strict=True):
        assert got.shape == (2, 32, 2, 5)
        torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-6)


def test_dinov3_repo_interface_multi_crop_list():
    model = TinyDinoV3().eval()
    tap = FeatureTap(model, [1], norm=True)
    a, b = torch.randn(2, 3, 16, 24), torch.randn(1, 3, 16, 24)
    with torch.no_grad():
        model([a, b])
        got = tap.pop()[0]
        want = torch.cat([model.get_intermediate_layers(x, n=[1], norm=True)[0] for x in (a, b)])
    torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-6)
    with torch.no_grad():
        model([a, torch.randn(1, 3, 24, 24)])
    with pytest.raises(ValueError, match="crops of different sizes"):
        tap.pop()


def test_non_square_256x640_grid():
    model = timm_dinov3(depth=1)
    tap = FeatureTap(model)
    with torch.no_grad():
        model(torch.randn(1, 3, 256, 640))
    assert tap.pop()[0].shape == (1, 32, 16, 40)


def test_dynamic_padding_uses_the_ceil_grid():
    model = timm.create_model(
        "vit_small_patch16_dinov3", pretrained=False, depth=1, embed_dim=32, num_heads=2, dynamic_img_pad=True
    ).eval()
    tap = FeatureTap(model)
    x = torch.randn(1, 3, 40, 56)  # padded to 48 x 64: a 3 x 4 grid
    with torch.no_grad():
        expected = model.forward_intermediates(x, indices=[0], intermediates_only=True)[0]
    got = tap.pop()[0]
    assert got.shape == (1, 32, 3, 4)
    torch.testing.assert_close(got, expected, rtol=0, atol=0)


# ---------------------------------------------------------------------------------------------------------------------
# generic modules, overrides, wrappers
# ---------------------------------------------------------------------------------------------------------------------
class PlainViT(nn.Module):
    """No attribute FeatureTap knows except `blocks` (and `encoder.layers` for the path override)."""

    def __init__(self, dim: int = 16, patch: int = 4, prefix: int = 2) -> None:
        super().__init__()
        self.embed = nn.Conv2d(3, dim, patch, stride=patch)
        self.prefix = nn.Parameter(torch.randn(1, prefix, dim))
        self.blocks = nn.ModuleList(nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, dim)) for _ in range(2))

    def embed_tokens(self, x: Tensor) -> Tensor:
        tokens = self.embed(x).flatten(2).transpose(1, 2)
        return torch.cat([self.prefix.expand(x.shape[0], -1, -1), tokens], 1)

    def forward(self, x: Tensor) -> list[Tensor]:
        tokens = self.embed_tokens(x)
        outs = []
        for blk in self.blocks:
            tokens = blk(tokens)
            outs.append(tokens)
        return outs


def test_generic_blocks_with_overrides():
    model = PlainViT()
    x = torch.randn(2, 3, 8, 12)
    tap = FeatureTap(model, [1], patch_size=4, prefix_tokens=2)
    assert tap.kind == "blocks" and tap.width is None
    tokens = model(x)[1]
    torch.testing.assert_close(tap.pop()[0], reference_maps(tokens, 2, (2, 3)), rtol=0, atol=0)
    tap.remove()
    # Without prefix_tokens the prefix is what is left over beyond the grid.
    tap = FeatureTap(model, [0], blocks="blocks", patch_size=(4, 4))
    tokens = model(x)[0]
    torch.testing.assert_close(tap.pop()[0], reference_maps(tokens, 2, (2, 3)), rtol=0, atol=0)
    tap.remove()
    tap = FeatureTap(model, [0], blocks=list(model.blocks), patch_size=4, prefix_tokens=3)
    model(x)
    with pytest.raises(ValueError, match="output 8 tokens.*2x3 grid"):
        tap.pop()


def test_cnn_stage_maps_pass_through():
    stages = nn.Sequential(nn.Conv2d(3, 8, 3, stride=2, padding=1), nn.Conv2d(8, 16, 3, stride=2, padding=1))
    tap = FeatureTap(stages, blocks=stages)
    x = torch.randn(2, 3, 16, 16)
    first = stages[0](x)
    second = stages[1](first)
    assert tap.pending == 0  # nothing entered the model itself
    stages(x)
    got = tap.pop()
    assert [tuple(m.shape) for m in got] == [(2, 8, 8, 8), (2, 16, 4, 4)]
    torch.testing.assert_close(got[0], first, rtol=0, atol=0)
    torch.testing.assert_close(got[1], second, rtol=0, atol=0)


def test_wrappers_are_unwrapped():
    model = timm_dinov3(depth=1)
    assert unwrap_model(nn.DataParallel(model)) is model
    compiled = torch.compile(model)
    assert unwrap_model(nn.DataParallel(compiled)) is model
    tap = FeatureTap(nn.DataParallel(model))
    assert tap.model is model and tap.blocks[0] is model.blocks[0]
    with torch.no_grad():
        nn.DataParallel(model)(torch.randn(1, 3, 16, 32))  # CPU DataParallel just calls the module
    assert tap.pop()[0].shape == (1, 32, 1, 2)


# ---------------------------------------------------------------------------------------------------------------------
# capture rules
# ---------------------------------------------------------------------------------------------------------------------
def test_several_forwards_are_concatenated_in_order():
    model = timm_dinov3(depth=2)
    tap = FeatureTap(model, [1])
    a, b = torch.randn(2, 3, 16, 32), torch.randn(1, 3, 16, 32)
    with torch.no_grad():
        model(a)
        model(b)
        assert tap.pending == 2
        got = tap.pop()[0]
        assert tap.pending == 0
        want = model.forward_intermediates(torch.cat([a, b]), indices=[1], intermediates_only=True)[0]
        tap.clear()
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    with torch.no_grad():
        model(a)
        model(torch.randn(1, 3, 32, 32))
    with pytest.raises(ValueError, match="different shapes"):
        tap.pop()


def test_grad_only_skips_no_grad_and_inference_mode():
    model = timm_dinov3(depth=1)
    tap = FeatureTap(model, grad_only=True)
    x = torch.randn(1, 3, 16, 32)
    with torch.no_grad():
        model(x)
    with torch.inference_mode():
        model(x)
    assert tap.pending == 0
    with pytest.raises(RuntimeError, match="captured nothing.*with grad enabled"):
        tap.pop()
    model(x)
    maps = tap.pop()
    assert maps[0].requires_grad


def test_disabled_tap_captures_only_inside_capturing():
    model = timm_dinov3(depth=1)
    tap = FeatureTap(model, enabled=False)
    x = torch.randn(1, 3, 16, 32)
    with torch.no_grad():
        model(x)
        assert tap.pending == 0
        with tap.capturing():
            model(x)
        model(x)
    assert tap.pending == 1 and not tap.enabled


def test_checkpoint_recompute_is_not_stored_twice():
    plain, ckpt = timm_dinov3(depth=2).train(), timm_dinov3(depth=2).train()
    ckpt.load_state_dict(plain.state_dict())
    ckpt.set_grad_checkpointing(True)
    x = torch.randn(2, 3, 16, 32)
    results = []
    for model in (plain, ckpt):
        tap = FeatureTap(model)
        # A backward while the capture is still open (e.g. the depth loss first) recomputes the checkpointed
        # blocks: their hooks fire again and must not count as a second run.
        # Without early stop the recompute runs each block to its end, so the block hooks do fire.
        with torch.utils.checkpoint.set_checkpoint_early_stop(False):
            model(x).sum().backward(retain_graph=True)
            maps = tap.pop()
            sum(m.square().mean() for m in maps).backward()  # recomputes again, after the pop
        assert tap.pending == 0
        results.append((maps, [p.grad for p in model.parameters()]))
        tap.remove()
    for a, b in zip(results[0][0], results[1][0], strict=True):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-6)
    assert [g is None for g in results[0][1]] == [g is None for g in results[1][1]]
    for a, b in zip(results[0][1], results[1][1], strict=True):
        if a is not None:
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_reentrant_checkpointing_is_reported():
    model = timm_dinov3(depth=2).train()
    tap = FeatureTap(model, grad_only=True)
    x = torch.randn(1, 3, 16, 32)
    tokens = model.norm_pre(model._pos_embed(model.patch_embed(x))[0])
    for blk in model.blocks:  # use_reentrant=True runs every block under no_grad in the forward pass
        tokens = torch.utils.checkpoint.checkpoint(blk, tokens, use_reentrant=True)
    with pytest.raises(RuntimeError, match="use_reentrant=False"):
        tap.pop()


class InPlaceViT(PlainViT):
    def forward(self, x: Tensor) -> Tensor:
        tokens = self.embed_tokens(x)
        for blk in self.blocks:
            out = blk(tokens)
            out.mul_(0.5)  # in place on the block's own output, after the hook saw it
            tokens = tokens + out
        return tokens


def test_in_place_change_after_capture_is_an_error():
    model = InPlaceViT()
    tap = FeatureTap(model, [0], patch_size=4)
    with torch.no_grad():
        model(torch.randn(1, 3, 8, 8))
    with pytest.raises(RuntimeError, match="modified in place"):
        tap.pop()


def test_block_run_twice_is_an_error():
    model = PlainViT()
    tap = FeatureTap(model, [0], patch_size=4)
    with torch.no_grad():
        tokens = model(torch.randn(1, 3, 8, 8))[0]
        model.blocks[0](tokens)
    with pytest.raises(RuntimeError, match="more than once"):
        tap.pop()


def test_remove_leaves_no_hook():
    model = timm_dinov3(depth=2)
    before = hooks_in(model)
    with FeatureTap(model, [0, 1], norm=True) as tap:
        # the patch embedding (start + exit), two blocks, the model (exit: a forward that raises is dropped)
        assert hooks_in(model) == before + 5
    assert hooks_in(model) == before == 0 and tap.removed
    with torch.no_grad():
        model(torch.randn(1, 3, 16, 32))
    assert tap.pending == 0


# ---------------------------------------------------------------------------------------------------------------------
# errors
# ---------------------------------------------------------------------------------------------------------------------
def test_errors():
    model = timm_dinov3(depth=3)
    with pytest.raises(ValueError, match=r"layer index 3 is out of range .* 3 blocks: valid indices are -3\.\.2"):
        FeatureTap(model, [0, 3])
    with pytest.raises(ValueError, match=r"valid indices are -3\.\.2"):
        FeatureTap(model, [-4])
    with pytest.raises(TypeError, match="sequence of block indices"):
        FeatureTap(model, 2)
    with pytest.raises(ValueError, match="must not be empty"):
        FeatureTap(model, [])
    with pytest.raises(ValueError, match="cannot find the blocks of Linear.*pass blocks="):
        FeatureTap(nn.Linear(2, 2))
    with pytest.raises(ValueError, match="not a submodule path"):
        FeatureTap(model, blocks="encoder.layer")
    with pytest.raises(ValueError, match="prefix_tokens must be a non-negative int"):
        FeatureTap(model, prefix_tokens=-1)
    with pytest.raises(ValueError, match="norm=True but PlainViT has no final norm"):
        FeatureTap(PlainViT(), norm=True)
    tap = FeatureTap(PlainViT(), [0])
    with pytest.raises(RuntimeError, match="captured nothing"):
        tap.pop()
    with torch.no_grad():
        tap.model(torch.randn(1, 3, 8, 8))
    with pytest.raises(ValueError, match="patch size of PlainViT is unknown; pass patch_size="):
        tap.pop()
    plain = PlainViT()
    tap = FeatureTap(plain, [0], patch_size=4)
    with torch.no_grad():
        plain.blocks[0](plain.embed_tokens(torch.randn(1, 3, 8, 8)))  # blocks called without the model's forward
    with pytest.raises(RuntimeError, match=r"captured nothing.*blocks did run \(1 calls\).*PlainViT"):
        tap.pop()
    tap = FeatureTap(model, [1])
    with torch.no_grad():
        model.patch_embed(torch.randn(1, 3, 16, 16))  # a forward that never reaches the blocks
    with pytest.raises(RuntimeError, match=r"did not capture block\(s\) \[1\]"):
        tap.pop()


# ---------------------------------------------------------------------------------------------------------------------
# hierarchical encoders: timm Swin stages (NHWC), and NCHW / NHWC blocks given explicitly
# ---------------------------------------------------------------------------------------------------------------------
def timm_swin(img=(64, 128)) -> nn.Module:
    torch.manual_seed(0)
    return timm.create_model(
        "swin_tiny_patch4_window7_224",
        pretrained=False,
        num_classes=0,
        embed_dim=16,
        depths=(1, 1, 1, 1),
        num_heads=(1, 1, 1, 1),
        window_size=4,
        img_size=img,
    ).eval()  # eval: no stochastic depth, so two forwards agree


def test_swin_stages_equal_its_own_intermediates():
    model = timm_swin()
    x = torch.randn(2, 3, 64, 128)
    with FeatureTap(model) as tap:
        assert tap.kind == "hierarchical" and tap.depth == 4 and tap.widths == (16, 32, 64, 128)
        assert tap.width is None and tap.layout == "NHWC"
        with torch.no_grad():
            model(x)
            maps = tap.pop()
            own = model.forward_intermediates(x, indices=[0, 1, 2, 3], norm=False, intermediates_only=True)
    # stage 0 is 16 x 32 x 16 (H, W, C): C equals H, so the layout must come from the model, not the shape
    assert [tuple(m.shape) for m in maps] == [(2, 16, 16, 32), (2, 32, 8, 16), (2, 64, 4, 8), (2, 128, 2, 4)]
    for got, ref in zip(maps, own, strict=True):
        assert torch.equal(got, ref)


class NHWCConv(nn.Module):
    """A conv stage that takes and returns channels-last maps (B, H, W, C)."""

    def __init__(self, conv: nn.Conv2d) -> None:
        super().__init__()
        self.conv = conv

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(x.permute(0, 3, 1, 2)).permute(0, 2, 3, 1)


class ConvStages(nn.Module):
    """A CNN-like encoder whose stages return NCHW maps, or NHWC ones."""

    def __init__(self, nhwc: bool) -> None:
        super().__init__()
        self.patch_embed = nn.Conv2d(3, 8, 4, stride=4)
        self.patch_embed.patch_size = (4, 4)
        convs = [nn.Conv2d(8, 8, 3, padding=1), nn.Conv2d(8, 12, 3, stride=2, padding=1)]
        self.stages = nn.ModuleList([NHWCConv(c) for c in convs] if nhwc else convs)
        self.nhwc = nhwc

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.patch_embed(x)
        x = x.permute(0, 2, 3, 1) if self.nhwc else x
        for stage in self.stages:
            x = stage(x)
        return x


@pytest.mark.parametrize("nhwc", [False, True])
def test_explicit_4d_blocks_in_either_layout(nhwc):
    model = ConvStages(nhwc)
    seen = []
    for stage in model.stages:
        stage.register_forward_hook(lambda m, a, out: seen.append(out))
    with FeatureTap(model, blocks="stages", layout="NHWC" if nhwc else "NCHW") as tap:
        model(torch.randn(2, 3, 32, 64))
        maps = tap.pop()
    assert [tuple(m.shape) for m in maps] == [(2, 8, 8, 16), (2, 12, 4, 8)]
    # the block's own output, permuted from NHWC by the test itself
    for got, out in zip(maps, seen, strict=True):
        assert torch.equal(got, out.permute(0, 3, 1, 2) if nhwc else out)
    with pytest.raises(ValueError, match="layout must be"):
        FeatureTap(model, blocks="stages", layout="CHW")


# ---------------------------------------------------------------------------------------------------------------------
# token stages of other code (issue 17): grids and widths of their own, no feature_info; explicit outputs
# ---------------------------------------------------------------------------------------------------------------------
class _TokenStage(nn.Module):
    """tokens (B, H*W, C) on an H x W grid -> (tokens, H, W, merged, H/2, W/2) (``grid=True``) or the tokens and
    the merged tokens only; merging: 2 x 2 neighbours concatenated, then a linear layer to twice the width."""

    def __init__(self, dim: int, grid: bool) -> None:
        super().__init__()
        self.mix, self.merge, self.grid = nn.Linear(dim, dim), nn.Linear(4 * dim, 2 * dim), grid

    def forward(self, x: Tensor, height: int, width: int):
        x = x + self.mix(x)
        quads = x.view(x.shape[0], height, width, -1)
        merged = self.merge(torch.cat([quads[:, i::2, j::2] for i in (0, 1) for j in (0, 1)], -1).flatten(1, 2))
        return (x, height, width, merged, height // 2, width // 2) if self.grid else (x, merged)


class _TokenStages(nn.Module):
    def __init__(self, grid: bool, dim: int = 4) -> None:
        super().__init__()
        self.patch_embed = nn.Conv2d(3, dim, 2, stride=2)
        self.patch_embed.patch_size = 2
        self.layers = nn.ModuleList(_TokenStage(dim * 2**i, grid) for i in range(3))
        self.num_features = [dim, 2 * dim, 4 * dim]

    def forward(self, x: Tensor) -> list[Tensor]:
        x = self.patch_embed(x)
        height, width = x.shape[-2:]
        x, maps = x.flatten(2).transpose(1, 2), []
        for layer in self.layers:
            out = layer(x, height, width)
            tokens, x = out[0], out[3] if layer.grid else out[1]
            maps.append(tokens.transpose(1, 2).reshape(x.shape[0], -1, height, width))
            height, width = height // 2, width // 2
        return maps


@pytest.mark.parametrize("grid", [True, False], ids=["grid in the output", "tokens only"])
def test_token_stages_with_halving_grids_and_doubling_widths(grid):
    model = _TokenStages(grid)
    with FeatureTap(model) as tap:
        assert tap.kind == "hierarchical" and tap.widths == (4, 8, 16) and tap.width_sources == ("num_features",) * 3
        own = model(torch.randn(2, 3, 32, 48))
        maps = tap.pop()
    assert [tuple(m.shape) for m in maps] == [(2, 4, 16, 24), (2, 8, 8, 12), (2, 16, 4, 6)]
    for got, ref in zip(maps, own, strict=True):
        assert torch.equal(got, ref)
    # explicit blocks of the same model: the same
    with FeatureTap(model, blocks="layers") as tap:
        model(torch.randn(1, 3, 32, 48))
        assert [tuple(m.shape[-2:]) for m in tap.pop()] == [(16, 24), (8, 12), (4, 6)]
    # given strides are used as they are, and a wrong one is an error naming the option
    with FeatureTap(model, strides=[2, 4, 16]) as tap:
        model(torch.randn(1, 3, 32, 48))
        if grid:
            assert len(tap.pop()) == 3  # the stage's own grid wins
        else:
            with pytest.raises(ValueError, match=r"block 2 output 24 tokens.*stride 16x16.*pass .*strides="):
                tap.pop()
    with pytest.raises(ValueError, match="strides must be an int, or one int or"):
        FeatureTap(model, strides=[2, 4])


def test_maps_from_outputs_extracted_by_hand():
    vit = timm_dinov3(depth=2)
    tap = FeatureTap(vit, [1, 0])
    tap.remove()  # no hooks needed
    x = torch.randn(2, 3, 32, 48)
    with torch.no_grad():
        own = vit.forward_intermediates(x, indices=[0, 1], norm=False, intermediates_only=True)
        tokens = vit.forward_intermediates(x, indices=[0, 1], norm=False, output_fmt="NLC", intermediates_only=True)
        with_prefix = vit.forward_intermediates(
            x, indices=[0, 1], norm=False, output_fmt="NLC", return_prefix_tokens=True, intermediates_only=True
        )
    full = [torch.cat([prefix, patches], 1) for patches, prefix in with_prefix]  # (B, 5 + H*W, C)
    for outputs in ([own[1], own[0]], [tokens[1], tokens[0]], [full[1], full[0]]):
        got = tap.maps_from(outputs, image_size=(32, 48))
        assert torch.equal(got[0], own[1]) and torch.equal(got[1], own[0])
    with pytest.raises(ValueError, match="image_size was not given"):
        tap.maps_from([tokens[1], tokens[0]])
    with pytest.raises(ValueError, match=r"expected 2 outputs, one per entry of layers \[1, 0\]"):
        tap.maps_from([own[0]])


def test_checkpoint_recompute_that_stops_early_keeps_the_capture():
    """Non-reentrant checkpointing stops its recomputation once backward has what it needs: the always_call hooks
    then see output=None. Before, that was taken for a forward that raised, and the capture was deleted."""
    model = timm_dinov3(depth=2).train()
    model.set_grad_checkpointing(True)
    tap = FeatureTap(model, grad_only=True)
    x = torch.randn(2, 3, 16, 32)
    features = model.forward_features(x)
    features.sum().backward(retain_graph=True)  # a backward before pop(), early stop on (torch's default)
    assert tap.pending == 1
    maps = tap.pop()
    with torch.no_grad():
        own = model.forward_intermediates(x, indices=[0, 1], norm=False, intermediates_only=True)
    for got, ref in zip(maps, own, strict=True):
        torch.testing.assert_close(got, ref, rtol=1e-6, atol=1e-6)
    tap.remove()
