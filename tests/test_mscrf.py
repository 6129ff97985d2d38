"""The reference MSCRF-style models of examples/mscrf.py: shapes, gradients, losses, stereo geometry, windows."""

from __future__ import annotations

import math
import warnings

import pytest
import torch
import torch.nn.functional as F

timm = pytest.importorskip("timm")

from rgbhs.models.config import PRESETS, MSCRFConfig, default_layers  # noqa: E402
from rgbhs.models.crf import CRFBlock, MatchingStem  # noqa: E402
from rgbhs.models.losses import mono_stereo_loss, silog_loss, stereo_loss  # noqa: E402
from rgbhs.models.mscrf import MSCRF, MSCRFStereo, build_mscrf  # noqa: E402
from rgbhs.models.stereo import build_cost_volume, depth_to_disparity, disparity_to_depth, soft_argmin  # noqa: E402
from thermo_distill.weights import load_encoder_weights  # noqa: E402

H, W = 64, 160


@pytest.fixture(scope="module")
def mono() -> MSCRF:
    torch.manual_seed(0)
    return MSCRF("tiny")


@pytest.fixture(scope="module")
def stereo() -> MSCRFStereo:
    torch.manual_seed(0)
    return MSCRFStereo("tiny")


def calib(b: int) -> tuple[torch.Tensor, torch.Tensor]:
    return torch.full((b,), 0.3), torch.linspace(90.0, 100.0, b)


# ----------------------------------------------------------------------------------------------------------------------
# shapes and conventions
# ----------------------------------------------------------------------------------------------------------------------
def test_mono_output_shape_and_range(mono: MSCRF) -> None:
    mono.eval()
    with torch.no_grad():
        depth = mono(torch.randn(2, 3, H, W))
        grey = mono(torch.randn(2, 1, 32, 96))  # 1 channel is repeated; other sizes work (multiples of 16)
    assert depth.shape == (2, 1, H, W) and grey.shape == (2, 1, 32, 96)
    assert 0 < depth.min() and depth.max() < mono.config.max_depth
    assert isinstance(mono.encoder, timm.models.eva.Eva)  # a plain timm model, hookable as model.encoder.blocks
    assert len(mono.encoder.blocks) == 4 and mono.encoder.embed_dim == 64


def test_norm_options_batch_of_one_and_autocast() -> None:
    torch.manual_seed(11)
    x = torch.randn(1, 3, H, W)
    with pytest.raises(ValueError, match="batch of 1 image"):
        MSCRF("tiny").train()(x)
    for norm in ("group", "none"):
        model = MSCRF("tiny", norm=norm).train()
        assert model(x).shape == (1, 1, H, W)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        depth = model(x)
    assert depth.dtype == torch.float32


def test_stereo_output_convention(stereo: MSCRFStereo) -> None:
    stereo.eval()
    b = 2
    left, right = torch.randn(b, 3, H, W), torch.randn(b, 3, H, W)
    baseline, fx = calib(b)
    with torch.no_grad():
        out = stereo(left, right, baseline, fx)
        no_mono = stereo(left, right, baseline, fx, with_mono=False)
        mono_only = stereo.forward_mono(left, baseline, fx)
    assert set(out) == {"depth", "disparity", "disparities", "mono_depth", "mono_disparity", "mono_disparities"}
    assert set(no_mono) == {"depth", "disparity", "disparities"}
    assert set(mono_only) == {"mono_depth", "mono_disparity", "mono_disparities"}
    for key in ("depth", "disparity", "mono_depth", "mono_disparity"):
        assert out[key].shape == (b, 1, H, W), key
    assert len(out["disparities"]) == 4 and all(d.shape == (b, 1, H, W) for d in out["disparities"])
    assert out["disparity"] is out["disparities"][-1]
    # each head's expectation lies within its bins, scaled to input pixels: [0, (bins - 1) * stride]
    for d, bins, s in zip(out["disparities"], stereo.config.disparity_bins, (32, 16, 8, 4), strict=True):
        assert d.min() >= 0 and d.max() <= (bins - 1) * s + 1e-4
    assert stereo.config.disparity_bins == (2, 4, 8, 16) and MSCRFConfig().disparity_bins == (6, 12, 24, 48)
    torch.testing.assert_close(out["depth"], disparity_to_depth(out["disparity"], baseline, fx))
    # batching the stereo and mono paths changes nothing in eval mode
    torch.testing.assert_close(no_mono["disparity"], out["disparity"], rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(mono_only["mono_disparity"], out["mono_disparity"], rtol=1e-4, atol=1e-4)


def test_stereo_mono_path_is_a_left_left_volume(stereo: MSCRFStereo) -> None:
    stereo.eval()
    left = torch.randn(1, 3, H, W)
    baseline, fx = calib(1)
    with torch.no_grad():
        same = stereo(left, left, baseline, fx)
    torch.testing.assert_close(same["disparity"], same["mono_disparity"], rtol=1e-4, atol=1e-4)


# ----------------------------------------------------------------------------------------------------------------------
# gradients and hooks
# ----------------------------------------------------------------------------------------------------------------------
def _assert_all_grads(model: torch.nn.Module) -> None:
    missing = [
        n for n, p in model.named_parameters() if p.requires_grad and (p.grad is None or p.grad.abs().sum() == 0)
    ]
    assert not missing, missing
    assert all(torch.isfinite(p.grad).all() for p in model.parameters())


def test_gradients_reach_encoder_and_decoder_mono() -> None:
    torch.manual_seed(1)
    model = MSCRF("tiny").train()
    gt = torch.rand(2, 1, H, W) * 60 + 1
    silog_loss(model(torch.randn(2, 3, H, W)), gt).backward()
    _assert_all_grads(model)


@pytest.mark.parametrize("matching", ["stem", "encoder"])
def test_gradients_reach_encoder_and_decoder_stereo(matching: str) -> None:
    torch.manual_seed(2)
    model = MSCRFStereo("tiny", matching_features=matching).train()
    baseline, fx = calib(2)
    gt_disp = depth_to_disparity(torch.rand(2, 1, H, W) * 40 + 2, baseline, fx)
    out = model(torch.randn(2, 3, H, W), torch.randn(2, 3, H, W), baseline, fx)
    mono_stereo_loss(out, gt_disp)["loss"].backward()
    _assert_all_grads(model)


def test_every_encoder_block_runs_once_left_view_first() -> None:
    torch.manual_seed(3)
    # six blocks, the decoder reads 0..3: blocks 4 and 5 must still run (hooks see every layer)
    model = MSCRFStereo("tiny", encoder_kwargs={"depth": 6}).eval()
    calls: list[torch.Tensor] = []
    handles = [blk.register_forward_hook(lambda m, i, o: calls.append(o)) for blk in model.encoder.blocks]
    left, right = torch.randn(2, 3, H, W), torch.randn(2, 3, H, W)
    try:
        with torch.no_grad():
            model(left, right, *calib(2))
            assert len(calls) == 6 and all(c.shape[0] == 4 for c in calls)  # one call on the 2 x 2 images
            stereo_last = calls[-1]
            calls.clear()
            model.encoder.forward_intermediates(left, indices=[5], intermediates_only=True)
    finally:
        for h in handles:
            h.remove()
    torch.testing.assert_close(stereo_last[:2], calls[-1], rtol=1e-4, atol=1e-5)
    mono = MSCRF("tiny", encoder_kwargs={"depth": 6}).eval()
    count = [0]
    handles = [blk.register_forward_hook(lambda *a: count.__setitem__(0, count[0] + 1)) for blk in mono.encoder.blocks]
    with torch.no_grad():
        mono(left)
    assert count[0] == 6


# ----------------------------------------------------------------------------------------------------------------------
# SILog
# ----------------------------------------------------------------------------------------------------------------------
def test_silog_matches_formula_in_float64() -> None:
    g = torch.Generator().manual_seed(4)
    gt = torch.rand(3, 1, 8, 12, generator=g, dtype=torch.float64) * 70 + 0.5
    gt[torch.rand(3, 1, 8, 12, generator=g) < 0.3] = 0.0
    pred = gt.clamp_min(1.0) * torch.exp(0.2 * torch.randn(3, 1, 8, 12, generator=g, dtype=torch.float64)) + 0.1
    valid = gt > 1e-3
    d = torch.log(pred[valid]) - torch.log(gt[valid])
    want = 10.0 * math.sqrt(float((d**2).mean() - 0.85 * d.mean() ** 2))
    got = silog_loss(pred.float(), gt.float())
    assert got.dtype == torch.float32
    assert math.isclose(got.item(), want, rel_tol=1e-5)
    assert math.isclose(silog_loss(pred[:, 0], gt[:, 0]).item(), want, rel_tol=1e-5)
    # max_depth restricts the valid pixels
    valid = (gt > 1e-3) & (gt < 30.0)
    d = torch.log(pred[valid]) - torch.log(gt[valid])
    want = 10.0 * math.sqrt(float((d**2).mean() - 0.85 * d.mean() ** 2))
    assert math.isclose(silog_loss(pred, gt, max_depth=30.0).item(), want, rel_tol=1e-5)
    # half precision inputs are computed in float32
    assert silog_loss(pred.half(), gt.half()).dtype == torch.float32


def test_silog_is_finite_at_its_minimum_and_without_valid_pixels() -> None:
    gt = torch.full((1, 1, 4, 4), 7.0)
    pred = gt.clone().requires_grad_(True)
    loss = silog_loss(pred, gt)
    loss.backward()
    assert loss.item() == 0.0 and torch.isfinite(pred.grad).all()
    pred = torch.rand(1, 1, 4, 4, requires_grad=True)
    with pytest.warns(UserWarning, match="no valid ground-truth pixel"):
        loss = silog_loss(pred, torch.zeros(1, 1, 4, 4))
    loss.backward()
    assert loss.item() == 0.0 and pred.grad is not None
    with pytest.raises(ValueError, match="same shape"):
        silog_loss(torch.ones(1, 1, 4, 4), torch.ones(1, 1, 4, 5))


def test_depth_losses_compile_to_one_graph_and_agree_with_eager() -> None:
    """Under torch.compile the SILog and stereo losses are masked sums (no host read, no data-dependent shape), so
    ``fullgraph=True`` traces them; values and gradients equal the eager indexed form's, and a batch without a valid
    pixel still gives a graph-connected 0 (eager warns; a compiled graph cannot)."""
    g = torch.Generator().manual_seed(11)
    gt = torch.rand(2, 1, 8, 12, generator=g) * 70 + 0.5
    gt[torch.rand(2, 1, 8, 12, generator=g) < 0.3] = 0.0
    pred = (gt.clamp_min(1.0) * torch.exp(0.2 * torch.randn(2, 1, 8, 12, generator=g))).requires_grad_(True)
    disp = gt * 3  # some above max_disp 192, the holes 0
    preds = [(disp + torch.randn(2, 1, 8, 12, generator=g)).requires_grad_(True) for _ in range(3)]
    preds.append((torch.rand(2, 1, 4, 6, generator=g) * 100).requires_grad_(True))  # half resolution
    silog_compiled = torch.compile(silog_loss, fullgraph=True, backend="aot_eager")
    stereo_compiled = torch.compile(stereo_loss, fullgraph=True, backend="aot_eager")
    cases = {
        "silog": (lambda: silog_loss(pred, gt), lambda: silog_compiled(pred, gt), [pred]),
        "stereo": (lambda: stereo_loss(preds, disp), lambda: stereo_compiled(preds, disp), preds),
    }
    for name, (eager, compiled, inputs) in cases.items():
        want = eager()
        want_grads = torch.autograd.grad(want, inputs)
        got = compiled()
        got_grads = torch.autograd.grad(got, inputs)
        torch.testing.assert_close(got, want, rtol=1e-6, atol=0, msg=name)
        for a, b in zip(got_grads, want_grads, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-7, msg=name)
    empty = torch.zeros(2, 1, 8, 12)
    for loss in (silog_compiled(pred, empty), stereo_compiled(preds, empty)):
        assert loss.item() == 0.0 and loss.requires_grad


# ----------------------------------------------------------------------------------------------------------------------
# stereo geometry
# ----------------------------------------------------------------------------------------------------------------------
def test_cost_volume_minimum_at_known_shift_and_reference() -> None:
    g = torch.Generator().manual_seed(5)
    shift, max_disp = 3, 8
    left = torch.randn(2, 5, 4, 24, generator=g, dtype=torch.float64)
    right = torch.randn(2, 5, 4, 24, generator=g, dtype=torch.float64)
    right[..., : 24 - shift] = left[..., shift:]  # a point at x in the left view is at x - shift in the right
    vol = build_cost_volume(left, right, max_disp)
    assert vol.shape == (2, max_disp, 4, 24)
    assert (vol[..., max_disp - 1 :].argmin(dim=1) == shift).all()
    assert torch.all(vol[:, shift, :, shift:] == 0)
    want = torch.zeros_like(vol)
    for d in range(max_disp):
        for x in range(d, 24):
            want[:, d, :, x] = (left[..., x] - right[..., x - d]).abs().mean(dim=1)
    torch.testing.assert_close(vol, want, rtol=0, atol=1e-12)
    assert torch.all(vol[:, 5, :, :5] == 0)  # x - d outside the image
    assert build_cost_volume(left[..., :4], right[..., :4], 6)[:, 4:].abs().sum() == 0  # d >= W: all outside


@pytest.mark.parametrize("width", [24, 5])  # 5 < max_disp: planes entirely outside the image
def test_cost_volume_gradient_matches_the_per_pixel_reference(width: int) -> None:
    # The backward recomputes one plane at a time (a custom autograd function); autograd through the printed
    # per-pixel formula is the reference, in float64, also where the two views agree exactly (|0|' = 0).
    g = torch.Generator().manual_seed(6)
    max_disp = 8
    left = torch.randn(2, 5, 3, width, generator=g, dtype=torch.float64)
    right = torch.randn(2, 5, 3, width, generator=g, dtype=torch.float64)
    right[..., : width - 3] = left[..., 3:]
    weight = torch.randn(2, max_disp, 3, width, generator=g, dtype=torch.float64)

    def grads(volume_fn):
        a, b = left.clone().requires_grad_(), right.clone().requires_grad_()
        vol = volume_fn(a, b)
        (vol * weight).sum().backward()
        return vol.detach(), a.grad, b.grad

    def reference(a, b, n=max_disp):
        planes, w = [], a.shape[-1]
        for d in range(n):
            cols = [torch.zeros_like(a[:, 0, :, 0])] * min(d, w)
            cols += [(a[..., x] - b[..., x - d]).abs().mean(dim=1) for x in range(d, w)]
            planes.append(torch.stack(cols, dim=-1))
        return torch.stack(planes, dim=1)

    for got, want in zip(grads(lambda a, b: build_cost_volume(a, b, max_disp)), grads(reference), strict=True):
        torch.testing.assert_close(got, want, rtol=0, atol=1e-12)
    a = torch.randn(1, 2, 2, 6, dtype=torch.float64, requires_grad=True)
    b = torch.randn(1, 2, 2, 6, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x, y: build_cost_volume(x, y, 4), (a, b))
    with torch.no_grad():  # no gradient needed: the plain loop, the same values
        torch.testing.assert_close(build_cost_volume(a, b, 4), reference(a, b, 4), rtol=0, atol=1e-12)


def test_soft_argmin_subpixel_expectation() -> None:
    probs = torch.tensor([0.0, 0.1, 0.3, 0.6, 0.0], dtype=torch.float64)  # expectation 0.1 + 0.6 + 1.8 = 2.5
    logits = torch.log(probs + 1e-30).view(1, 5, 1, 1).repeat(2, 1, 3, 4)
    out = soft_argmin(logits)
    assert out.shape == (2, 1, 3, 4)
    torch.testing.assert_close(out, torch.full_like(out, 2.5), rtol=0, atol=1e-12)
    torch.testing.assert_close(soft_argmin(-logits, is_cost=True), out, rtol=0, atol=1e-12)
    # along another dim, and a two-peak sub-pixel case
    two = torch.log(torch.tensor([[0.5, 0.5, 1e-30]], dtype=torch.float64))
    assert soft_argmin(two, dim=-1).item() == pytest.approx(0.5, abs=1e-12)
    assert soft_argmin(torch.zeros(1, 4, 1, 1, dtype=torch.float16)).dtype == torch.float32


def test_matching_stem_follows_shifts_by_its_stride() -> None:
    # Why the stereo volumes use the stem: shifting the image by 8 px shifts each stride-s map (s <= 8) by 8 / s of
    # its pixels exactly (away from the borders, where the zero padding and the roll's wrap differ).
    torch.manual_seed(3)
    stem = MatchingStem((8, 8, 8, 8, 8), "batch").eval()  # running statistics: per-pixel, shift-invariant
    for module in stem.modules():  # non-trivial running statistics, so the norm layers do something
        if isinstance(module, torch.nn.BatchNorm2d):
            module.running_mean.uniform_(-0.5, 0.5)
            module.running_var.uniform_(0.5, 2.0)
    x = torch.randn(1, 3, 64, 160, dtype=torch.float64)
    stem = stem.double()
    with torch.no_grad():
        maps, shifted = stem(x), stem(torch.roll(x, 8, dims=-1))
    assert [m.shape[-1] for m in maps] == [80, 40, 20, 10, 5]
    for level, stride in enumerate((2, 4, 8)):
        k, margin = 8 // stride, 48 // stride  # receptive fields stay below 48 px at these levels
        a, b = maps[level][..., margin:-margin], shifted[level][..., margin + k : maps[level].shape[-1] - margin + k]
        torch.testing.assert_close(b, a, rtol=1e-10, atol=1e-10)
        assert not torch.allclose(shifted[level][..., margin:-margin], a, atol=1e-3)  # the maps vary along x


def test_stereo_matching_feature_options() -> None:
    torch.manual_seed(4)
    left, right = torch.randn(1, 3, H, W), torch.randn(1, 3, H, W)
    baseline, fx = calib(1)
    for kwargs in ({}, {"fine_volume_layers": 0}, {"matching_features": "encoder"}):
        model = MSCRFStereo("tiny", **kwargs).eval()
        with torch.no_grad():
            out = model(left, right, baseline, fx)
        assert out["disparity"].shape == (1, 1, H, W) and torch.isfinite(out["depth"]).all()
        if kwargs.get("matching_features") == "encoder":  # MSCRF's literal design: no stem, no fine volume
            assert model.stem is None and model.disp_heads[3].fine is None
        else:
            assert len(model.stem.levels) == 5
            assert (model.disp_heads[3].fine is None) == (kwargs.get("fine_volume_layers") == 0)
    with pytest.raises(ValueError, match="matching_features must be one of"):
        MSCRFConfig(matching_features="swin")
    with pytest.raises(ValueError, match="stem_dims must be 5 positive ints"):
        MSCRFConfig(stem_dims=(8, 8, 8, 8))
    with pytest.raises(ValueError, match="fine_volume_layers must be >= 0"):
        MSCRFConfig(fine_volume_layers=-1)


def test_disparity_depth_round_trip_with_calibration() -> None:
    g = torch.Generator().manual_seed(6)
    depth = torch.rand(3, 1, 5, 7, generator=g, dtype=torch.float64) * 70 + 2
    depth[0, 0, 0, :3] = torch.tensor([0.0, float("inf"), float("nan")], dtype=torch.float64)
    # MS^2 thermal: baseline = |T_thrR[0]| mm * 1e-3, fx = K_thrL[0, 0] scaled by the resize (640 -> 320 px)
    baseline = torch.tensor([303.9, 300.0, 310.0], dtype=torch.float64) * 1e-3
    fx_full = torch.tensor([387.787, 390.0, 385.0], dtype=torch.float64)
    disp_full = depth_to_disparity(depth, baseline, fx_full)
    disp_half = depth_to_disparity(depth, baseline, fx_full * 0.5)
    assert torch.all(disp_full[0, 0, 0, :3] == 0)
    valid = torch.isfinite(depth) & (depth > 0)
    want = baseline.view(-1, 1, 1, 1) * fx_full.view(-1, 1, 1, 1) / depth
    torch.testing.assert_close(disp_full[valid], want[valid], rtol=1e-12, atol=0)
    torch.testing.assert_close(disp_half, disp_full * 0.5, rtol=1e-12, atol=0)
    back = disparity_to_depth(disp_half, baseline, fx_full * 0.5)
    torch.testing.assert_close(back[valid], depth[valid], rtol=1e-10, atol=0)
    assert torch.all(back[~valid] == 80.0)  # 0 disparity -> far clamp
    assert disparity_to_depth(torch.tensor([[100.0]]), 0.01, 0.01).item() == pytest.approx(1e-3)  # near clamp
    assert disparity_to_depth(torch.tensor([[1.0]]), 1.0, 500.0, max_depth=None).item() == 500.0
    with pytest.raises(ValueError, match=r"\(3,\) tensor"):
        depth_to_disparity(depth, torch.ones(2), 1.0)


def test_stereo_loss_matches_reference() -> None:
    g = torch.Generator().manual_seed(7)
    gt = torch.rand(2, 1, 8, 16, generator=g, dtype=torch.float64) * 250  # some above max_disp
    gt[torch.rand(2, 1, 8, 16, generator=g) < 0.2] = 0.0
    preds = [gt + 3 * torch.randn(2, 1, 8, 16, generator=g, dtype=torch.float64) for _ in range(3)]
    low = torch.rand(2, 1, 4, 8, generator=g, dtype=torch.float64) * 90  # half resolution: x2 values
    preds.append(low)
    valid = (gt > 0) & (gt < 192)

    def smooth_l1(a: torch.Tensor, b: torch.Tensor) -> float:
        e = (a - b).abs()
        return float(torch.where(e < 1, 0.5 * e**2, e - 0.5).mean())

    full = [p for p in preds[:3]] + [F.interpolate(low, size=(8, 16), mode="bilinear", align_corners=False) * 2]
    want = sum(w * smooth_l1(p[valid], gt[valid]) for w, p in zip((0.5, 0.5, 0.7, 1.0), full, strict=True))
    assert math.isclose(stereo_loss(preds, gt).item(), want, rel_tol=1e-5)
    assert math.isclose(stereo_loss([p[:, 0] for p in preds], gt[:, 0]).item(), want, rel_tol=1e-5)
    out = {"disparities": preds, "mono_disparities": preds[::-1]}
    parts = mono_stereo_loss(out, gt)
    mono = stereo_loss(preds[::-1], gt)
    torch.testing.assert_close(parts["loss"], 0.5 * mono + 1.0 * parts["stereo"])
    torch.testing.assert_close(parts["mono"], mono)
    with pytest.raises(ValueError, match="with_mono=True"):
        mono_stereo_loss({"disparities": preds}, gt)
    assert mono_stereo_loss({"disparities": preds}, gt, mono_weight=0)["loss"].item() == pytest.approx(want, rel=1e-5)
    with pytest.raises(ValueError, match="expected 4 disparity maps"):
        stereo_loss(preds[:3], gt)
    p = torch.rand(1, 1, 4, 4, requires_grad=True)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        loss = stereo_loss([p] * 4, torch.zeros(1, 1, 4, 4))
    assert loss.item() == 0.0 and any("no valid ground-truth" in str(w.message) for w in caught)
    loss.backward()
    assert p.grad is not None


# ----------------------------------------------------------------------------------------------------------------------
# window attention
# ----------------------------------------------------------------------------------------------------------------------
def _reference_block(block: CRFBlock, x: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """The block written token by token: which keys a query sees follows Swin's (shifted) window rule."""
    b, h, w, c = x.shape
    win, shift, heads = block.window, block.shift, block.attn.num_heads
    hp, wp = -(-h // win) * win, -(-w // win) * win
    q_all, k_all = block.attn.qk(block.norm1(x)).chunk(2, dim=-1)
    table = block.attn.bias_table
    out = torch.zeros_like(x)
    for y in range(h):
        for xx in range(w):
            # position in the rolled frame, its window, and whether the roll wrapped it around
            ys, xs = (y - shift) % hp, (xx - shift) % wp
            keys = []
            for y2 in range(h):
                for x2 in range(w):
                    ys2, xs2 = (y2 - shift) % hp, (x2 - shift) % wp
                    same_window = ys // win == ys2 // win and xs // win == xs2 // win
                    same_piece = (y < shift) == (y2 < shift) and (xx < shift) == (x2 < shift)
                    if same_window and same_piece:
                        rel = (ys % win - ys2 % win + win - 1) * (2 * win - 1) + (xs % win - xs2 % win + win - 1)
                        keys.append((y2, x2, rel))
            q = q_all[:, y, xx].view(b, heads, -1)
            k = torch.stack([k_all[:, y2, x2] for y2, x2, _ in keys], 1).view(b, len(keys), heads, -1)
            vv = torch.stack([v[:, y2, x2] for y2, x2, _ in keys], 1).view(b, len(keys), heads, -1)
            logits = torch.einsum("bhd,bkhd->bhk", q * block.attn.scale, k)
            logits = logits + torch.stack([table[rel] for _, _, rel in keys], dim=1)[None]  # (1, heads, K)
            mixed = torch.einsum("bhk,bkhd->bhd", logits.softmax(-1), vv).reshape(b, c)
            out[:, y, xx] = block.attn.proj(mixed)
    y = x + out
    return y + block.mlp(block.norm2(y))


@pytest.mark.parametrize(("h", "w", "shift"), [(5, 7, 0), (5, 7, 1), (6, 9, 1), (3, 3, 1), (2, 5, 1)])
def test_window_block_matches_token_reference_on_non_divisible_sizes(h: int, w: int, shift: int) -> None:
    torch.manual_seed(8)
    block = CRFBlock(dim=8, num_heads=2, window=3, shift=shift, mlp_ratio=2.0).double()
    with torch.no_grad():
        block.attn.bias_table.normal_(0, 0.5)  # make the relative position bias matter
    x = torch.randn(2, h, w, 8, dtype=torch.float64)
    v = torch.randn(2, h, w, 8, dtype=torch.float64)
    with torch.no_grad():
        torch.testing.assert_close(block(x, v), _reference_block(block, x, v), rtol=1e-10, atol=1e-10)


# ----------------------------------------------------------------------------------------------------------------------
# weights and configuration
# ----------------------------------------------------------------------------------------------------------------------
def test_local_encoder_weights_are_loaded(tmp_path) -> None:
    torch.manual_seed(9)
    source = MSCRF("tiny")
    sd = {f"module.{k}": v for k, v in source.encoder.state_dict().items()}
    torch.save({"model": sd, "epoch": 3}, tmp_path / "ddp.pt")
    torch.save(source.state_dict(), tmp_path / "whole.pt")  # a whole-model state_dict: its encoder.* part
    for name in ("ddp.pt", "whole.pt"):
        torch.manual_seed(10)
        model = MSCRF("tiny", weights=tmp_path / name)
        assert model.encoder_load_report is not None and model.encoder_load_report.missing_keys == []
        for (k, a), b in zip(model.encoder.state_dict().items(), source.encoder.state_dict().values(), strict=True):
            assert torch.equal(a, b), k
    partial = {k: v for k, v in source.encoder.state_dict().items() if not k.startswith("blocks.3.")}
    partial["extra.weight"] = torch.ones(1)
    torch.save({"state_dict": partial}, tmp_path / "partial.pt")
    with pytest.raises(ValueError, match="do not fit the encoder"):  # strict by default (tests/test_weights.py)
        load_encoder_weights(MSCRF("tiny").encoder, tmp_path / "partial.pt")
    report = load_encoder_weights(MSCRF("tiny").encoder, tmp_path / "partial.pt", strict=False)
    assert report.missing_keys and all(k.startswith("blocks.3.") for k in report.missing_keys)
    assert report.unexpected_keys == ["extra.weight"]
    torch.save({"foo": torch.zeros(1)}, tmp_path / "unrelated.pt")
    with pytest.raises(ValueError, match="unrelated.pt: no known encoder layout"):
        load_encoder_weights(source.encoder, tmp_path / "unrelated.pt")
    with pytest.raises(FileNotFoundError, match="nope.pt"):
        MSCRF("tiny", weights=tmp_path / "nope.pt")
    with pytest.raises(ValueError, match="either weights"):
        MSCRF("tiny", weights=tmp_path / "ddp.pt", pretrained=True)


def test_config_presets_and_round_trip(mono: MSCRF) -> None:
    assert set(PRESETS) == {"vit_s", "vit_b", "vit_l", "tiny"}
    assert MSCRFConfig().value_dims == (512, 256, 128, 64)
    assert MSCRFConfig().encoder == "vit_base_patch16_dinov3" and MSCRFConfig().img_size == (256, 640)
    assert default_layers(12) == (2, 5, 8, 11) and default_layers(24) == (4, 11, 17, 23)
    assert default_layers(4) == (0, 1, 2, 3) and default_layers(8) == (1, 3, 5, 7)
    cfg = MSCRFConfig.from_dict(mono.config.to_dict())
    assert cfg == mono.config
    rebuilt = build_mscrf(cfg)
    assert type(rebuilt) is MSCRF
    rebuilt.load_state_dict(mono.state_dict())  # same architecture, same keys
    tweaked = MSCRFConfig.preset("tiny", encoder_kwargs={"depth": 5}, max_depth=50.0)
    assert tweaked.encoder_kwargs == {"embed_dim": 64, "depth": 5, "num_heads": 2} and tweaked.max_depth == 50.0
    assert type(build_mscrf("tiny", stereo=True)) is MSCRFStereo
    assert MSCRFStereo(MSCRFConfig.preset("tiny")).config.stereo


def test_bad_configuration_and_input_errors(mono: MSCRF) -> None:
    with pytest.raises(ValueError, match="unknown MSCRF preset 'huge'"):
        MSCRF("huge")
    with pytest.raises(ValueError, match=r"unknown MSCRFConfig field\(s\) \['depth'\]"):
        MSCRF("tiny", depth=3)
    with pytest.raises(ValueError, match="multiple of 4"):
        MSCRFConfig(crf_dims=(1024, 512, 256, 130))
    with pytest.raises(ValueError, match="divisible by its heads"):
        MSCRFConfig(crf_heads=(32, 16, 8, 5))
    with pytest.raises(ValueError, match="max_disp"):
        MSCRFConfig(max_disp=100)
    with pytest.raises(ValueError, match="use MSCRFStereo"):
        MSCRF("tiny", stereo=True)
    with pytest.raises(ValueError, match="strictly increasing"):
        MSCRF("tiny", layers=(0, 2, 1, 3))
    with pytest.raises(ValueError, match="strictly increasing"):
        MSCRF("tiny", layers=(0, 1, 2, 4))
    with pytest.raises(ValueError, match=r"multiples of the patch size 16, got \(1, 3, 64, 150\)"):
        mono(torch.randn(1, 3, 64, 150))
    with pytest.raises(ValueError, match=r"3 channels.*\(1, 2, 64, 160\)"):
        mono(torch.randn(1, 2, 64, 160))
    with pytest.raises(ValueError, match="same shape"):
        MSCRFStereo("tiny")(torch.randn(1, 3, 64, 160), torch.randn(1, 3, 64, 128), 0.3, 97.0)
