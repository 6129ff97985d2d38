"""No silent wrong results (issue 11): precision at any scale gap, over/underflow, NaN that stays NaN, empty inputs,
values that make no sense, and the small API gaps (meta tensors, NumPy scalars, rounding below 0).

Each test here failed before the fix it covers (checked by running it against the previous code); the docstrings say
what the old code gave.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
from test_functional import perturbed_pair, ref_correlation

import thermo_distill as td
from thermo_distill import functional as F

MODES = ("columns", "rows", "positions")
RATIOS = (1e-6, 1e-3, 1e-2, 0.37, 3.1, 100.0, 1e3, 1e6)


# ----------------------------------------------------------------------------------------------------
# item 1: correlation precision at a scale gap
# ----------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("shape", [(2, 4, 8, 20), (2, 4, 20, 8)])
def test_correlation_precision_at_any_scale_gap(mode, shape):
    """Maps agreeing to 1e-4 after normalization, teacher = ratio x student: loss and both gradients within 1e-5
    relative of float64, in both argument orders. Before: 3e-2 off at 100x, ~6x off at 1000x, gradients 0.1 off."""
    s, t = perturbed_pair(shape, 1e-4, seed=5)
    for ratio in RATIOS:
        t_scaled = t * ratio
        s64, t64 = s.double().requires_grad_(True), t_scaled.double().requires_grad_(True)
        ref = ref_correlation(s64, t64, mode, True).mean()
        ref_gs, ref_gt = torch.autograd.grad(ref, (s64, t64))
        for a, b, ga, gb in ((s, t_scaled, ref_gs, ref_gt), (t_scaled, s, ref_gt, ref_gs)):
            a, b = a.clone().requires_grad_(True), b.clone().requires_grad_(True)
            value = F.correlation_loss(a, b, mode=mode)
            value.backward()
            assert abs(value.item() / ref.item() - 1) < 1e-5, (ratio, value.item(), ref.item())
            for got, want in ((a.grad, ga), (b.grad, gb)):
                assert float((got.double() - want).norm() / want.norm()) < 1e-5, ratio


def test_correlation_symmetric_at_a_scale_gap():
    """loss(s, t) == loss(t, s) to float32 rounding at 100x (before: 1.2e-3 relative apart)."""
    s, t = perturbed_pair((2, 8, 16, 40), 1e-4, seed=6)
    for mode in MODES:
        forward, backward = F.correlation_loss(s, 100 * t, mode=mode), F.correlation_loss(100 * t, s, mode=mode)
        assert abs(forward.item() / backward.item() - 1) < 1e-6


# ----------------------------------------------------------------------------------------------------
# item 2: overflow and underflow are not a perfect fit
# ----------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("scale", [1e18, 1e30, 1e-25, 1e-30])
def test_scale_invariant_losses_over_the_float32_range(scale):
    """Before: the normalized correlation gave 0.0 at 1e18 (16 x 40: the squared norm overflows) and at 1e-25, and
    the cosine 1.0 (no alignment) below a pooled norm of 1e-12."""
    s, t = perturbed_pair((2, 4, 16, 40), 0.5, seed=7)
    for mode in MODES:
        expected = F.correlation_loss(s, t, mode=mode)
        got = F.correlation_loss(s * scale, t * scale, mode=mode)
        assert expected.item() > 1e-3
        torch.testing.assert_close(got, expected, rtol=1e-5, atol=0)
        mixed = F.correlation_loss(s * scale, t, mode=mode)  # one map tiny or huge, the other ordinary
        torch.testing.assert_close(mixed, expected, rtol=1e-5, atol=0)
    expected = F.pooled_cosine_loss(s, t)
    torch.testing.assert_close(F.pooled_cosine_loss(s * scale, t * scale), expected, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(F.pooled_cosine_loss(s * scale, t), expected, rtol=1e-5, atol=1e-7)


def test_scaled_gradients_stay_finite_and_right():
    """The gradient of a scale-invariant loss scales as 1/scale: at 1e-25 it is finite and equals 1e25 x the one at
    scale 1 (before: zero, since the map counted as zero)."""
    s, t = perturbed_pair((2, 4, 16, 40), 0.5, seed=8)
    for mode in MODES:
        a = s.clone().requires_grad_(True)
        F.correlation_loss(a, t, mode=mode).backward()
        b = (s * 1e-25).requires_grad_(True)
        F.correlation_loss(b, t, mode=mode).backward()
        assert torch.isfinite(b.grad).all()
        torch.testing.assert_close(b.grad.double() * 1e-25, a.grad.double(), rtol=1e-4, atol=1e-9)


def test_zero_map_stays_the_documented_special_case():
    s = torch.randn(1, 2, 4, 6)
    zero = torch.zeros_like(s)
    # a zero map against a non-zero one: unit maps 0 and Y, loss = ||Y^T Y||^2 = 1 per channel in positions mode
    assert F.correlation_loss(zero, s, mode="positions").item() == pytest.approx(1.0, rel=1e-6)
    assert F.correlation_loss(zero, zero).item() == 0.0
    assert F.pooled_cosine_loss(zero, s).item() == 1.0


# ----------------------------------------------------------------------------------------------------
# item 3: NaN stays NaN, empty inputs are refused
# ----------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("where", ["student", "teacher"])
def test_every_loss_propagates_nan_and_inf(bad, where):
    """Before: PooledCosineLoss gave 1.0 for a NaN student map and for a NaN teacher sample (zero gradient), and a
    cos-only hierarchical_loss with a NaN teacher gave 0.72."""
    s, t = perturbed_pair((2, 4, 4, 6), 0.5, seed=9)
    (s if where == "student" else t)[1, 2, 1, 3] = bad
    for name, fn in {
        "corr": lambda a, b: F.correlation_loss(a, b, reduction="none"),
        "corr_rows": lambda a, b: F.correlation_loss(a, b, mode="rows", reduction="none"),
        "corr_positions": lambda a, b: F.correlation_loss(a, b, mode="positions", reduction="none"),
        "corr_raw": lambda a, b: F.correlation_loss(a, b, normalize=False, reduction="none"),
        "cos": lambda a, b: F.pooled_cosine_loss(a, b, reduction="none"),
        "cos_avg": lambda a, b: F.pooled_cosine_loss(a, b, pool="avg", reduction="none"),
        "kl": lambda a, b: F.temperature_kl_loss(a, b, reduction="none"),
        "module_cos": lambda a, b: td.PooledCosineLoss(reduction="none")(a, b),
    }.items():
        got = fn(s, t)
        if name in ("cos", "module_cos", "kl") and bad == -math.inf:
            continue  # max pooling drops a -inf unless it is the maximum: the pooled vectors are finite
        assert not torch.isfinite(got[1]), (name, got)
        assert torch.isfinite(got[0]), name  # the other sample is untouched
    for lambdas in ((0.0, 1.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0)):
        out = F.hierarchical_loss([s], [t], lambda_map=lambdas[0], lambda_cos=lambdas[1], lambda_kl=lambdas[2])
        if bad == -math.inf and lambdas[0] == 0:
            continue
        assert not torch.isfinite(out.loss), lambdas


def test_nan_student_gets_nan_gradient_not_a_finite_loss():
    s, t = perturbed_pair((2, 4, 4, 6), 0.5, seed=10)
    s[0, 0, 0, 0] = math.nan
    s.requires_grad_(True)
    loss = td.PooledCosineLoss()(s, t)
    assert math.isnan(loss.item())


@pytest.mark.parametrize("shape", [(0, 4, 3, 5), (2, 0, 3, 5), (2, 4, 0, 5), (2, 4, 3, 0)])
def test_empty_inputs_are_refused(shape):
    """Before: B = 0 gave a NaN mean and an all-NaN hierarchical_loss; H = 0 a correlation of 0.0 and an IndexError
    in the latent losses."""
    x = torch.zeros(shape)
    for fn in (F.correlation_loss, F.pooled_cosine_loss, F.temperature_kl_loss):
        with pytest.raises(ValueError, match="must be non-empty"):
            fn(x, x)
    with pytest.raises(ValueError, match="must be non-empty"):
        F.hierarchical_loss([x], [x])
    if shape[1] != 0:
        with pytest.raises(ValueError, match="must be non-empty"):
            F.luminance_confidence(torch.zeros(shape[0], 3, *shape[2:]))


# ----------------------------------------------------------------------------------------------------
# item 4 (issue 11), redone for issue 17: data never stops a run. RGB in [0, 1] with max_value=255 was refused from
# one batch's values, so a dark night frame (0..255 units, fractional after a resize) stopped training. Now the
# confidence inspects no values (overshoot is clipped, a dark batch scores low) and the wrapper judges the declared
# range from its first batches only.
# ----------------------------------------------------------------------------------------------------
def _plain_clipped_confidence(rgb: torch.Tensor, max_value: float = 255.0) -> torch.Tensor:
    """Eq. 8-11 on the image clipped to [0, max_value], one image at a time in float64 NumPy."""
    out = []
    for image in np.clip(rgb.double().numpy() / max_value, 0.0, 1.0):
        y = 0.2126 * image[0] + 0.7152 * image[1] + 0.0722 * image[2]
        out.append((y.mean() + y.std() / 0.5) / 2)
    return torch.tensor(out, dtype=torch.float64)


def test_dark_fractional_batches_never_raise_and_score_low():
    """Property sweep: 300 random dark batches in 0..255 units whose maximum is below 2 and fractional (a night
    frame after a resize), of random sizes. Before: ValueError "rgb looks like images in [0, 1]" for each."""
    gen = torch.Generator().manual_seed(40)
    for case in range(300):
        batch, height, width = (int(v) for v in torch.randint(1, 6, (3,), generator=gen))
        peak = float(torch.rand((), generator=gen)) * 2.0
        rgb = torch.rand(batch, 3, height * 2, width * 3, generator=gen, dtype=torch.float64) * peak
        got = F.luminance_confidence(rgb)
        assert got.shape == (batch,) and torch.isfinite(got).all(), case
        torch.testing.assert_close(got, _plain_clipped_confidence(rgb), rtol=1e-12, atol=1e-15)
        # brightness <= peak / 255 and std / 0.5 <= peak / 255: the confidence of a dark image is at most its peak
        assert bool((got <= peak / 255 + 1e-12).all()), case
        assert torch.equal(td.LuminanceConfidence()(rgb), got)


def test_resize_overshoot_is_clipped_not_refused():
    """Bicubic and antialiased resizes of 0..255 images overshoot (here -40..+290): clipped for the confidence."""
    torch.manual_seed(41)
    edges = torch.zeros(2, 3, 16, 16)
    edges[..., 8:] = 255.0
    edges[1, :, ::2] = 255.0 - edges[1, :, ::2]  # stripes: strong ringing
    for antialias in (False, True):
        resized = torch.nn.functional.interpolate(edges, size=(11, 13), mode="bicubic", antialias=antialias)
        assert resized.min() < -1 and resized.max() > 256  # the overshoot is real
        got = F.luminance_confidence(resized)
        torch.testing.assert_close(got.double(), _plain_clipped_confidence(resized), rtol=1e-6, atol=1e-7)
        assert bool(((got >= 0) & (got <= 1)).all())
    # the misuse that the dtype shows is still refused (configuration, not values)
    with pytest.raises(ValueError, match=r"integer dtype torch.uint8.*max_value=1.0"):
        F.luminance_confidence(torch.zeros(1, 3, 2, 2, dtype=torch.uint8), max_value=1.0)


def _tiny_vits():
    import timm

    def vit():
        return timm.create_model(
            "vit_small_patch16_224", pretrained=False, num_classes=0, img_size=32, embed_dim=32, depth=2, num_heads=2
        )

    torch.manual_seed(0)
    return vit().eval(), vit()


def test_a_dark_batch_mid_training_gets_a_low_confidence(one_thread):
    """Before: the first dark batch (max 0.7 of 255) raised inside hs(rgb), at any step of a long run."""
    teacher, student = _tiny_vits()
    hs = td.HierarchicalSupervision(teacher, student)
    try:
        dark = torch.rand(2, 3, 32, 32) * 0.7  # a night frame in 0..255 units, fractional after a resize
        student(torch.randn(2, 3, 32, 32))
        first = hs(dark)  # a dark first batch settles nothing, and raises nothing
        assert first.confidence.max() < 0.003
        for step in range(20):
            student(torch.randn(2, 3, 32, 32))
            rgb = dark if step % 3 else torch.rand(2, 3, 32, 32) * 255
            out = hs(rgb)
            assert torch.isfinite(out.loss)
            if step % 3:
                assert out.confidence.max() < 0.003
        overshoot = torch.nn.functional.interpolate(torch.rand(2, 3, 16, 16) * 255, size=(32, 32), mode="bicubic")
        student(torch.randn(2, 3, 32, 32))
        assert torch.isfinite(hs(overshoot).loss)
    finally:
        hs.remove()


def test_a_wrong_declared_range_is_an_error_within_the_first_batches(one_thread):
    """Images in [0, 1] with the default max_value=255 would give the teacher black images and a confidence of
    ~0.002: refused after 8 such batches in a row, at the start of the run, their alignment terms withheld until
    then (issue 25). An already normalized rgb declared raw is refused at its first batch since issue 25 (values
    below 0 by more than a quarter of its peak: no overshoot of a dark frame goes there); before, after 8."""
    teacher, student = _tiny_vits()
    hs = td.HierarchicalSupervision(teacher, student)
    try:
        for _ in range(7):
            student(torch.randn(2, 3, 32, 32))
            with pytest.warns(UserWarning, match="alignment terms are withheld"):
                assert hs(torch.rand(2, 3, 32, 32)).loss.item() == 0
        student(torch.randn(2, 3, 32, 32))
        with pytest.raises(ValueError, match=r"first 8 rgb batches all lie under 3% of max_value=255.*max_value=1.0"):
            hs(torch.rand(2, 3, 32, 32))
        student(torch.randn(2, 3, 32, 32))
        with pytest.raises(ValueError, match=r"below 0 by more than a quarter .* rgb_input='normalized'"):
            hs((torch.rand(2, 3, 32, 32) - 0.45) / 0.225)  # ImageNet-normalized, declared raw
    finally:
        hs.remove()


def test_declared_range_errors_at_the_first_call_and_settled_runs_never_check(one_thread):
    teacher, student = _tiny_vits()
    hs = td.HierarchicalSupervision(teacher, student, max_value=1.0)
    try:
        student(torch.randn(2, 3, 32, 32))
        with pytest.raises(ValueError, match=r"values up to 255, .*max_value=1\).*255 for 8-bit"):
            hs(torch.rand(2, 3, 32, 32) * 255)  # 0..255 images declared in [0, 1]
        student(torch.randn(2, 3, 32, 32))
        with pytest.raises(ValueError, match=r"values down to .* looks mean/std normalized"):
            hs(torch.randn(2, 3, 32, 32) * 2)
        student(torch.randn(2, 3, 32, 32))
        hs(torch.rand(2, 3, 32, 32))  # in range: settled, never checked again
        student(torch.randn(2, 3, 32, 32))
        assert torch.isfinite(hs(torch.rand(2, 3, 32, 32) * 3).loss)  # no batch is judged mid-training
    finally:
        hs.remove()
    hs = td.HierarchicalSupervision(teacher, student, rgb_input="normalized", teacher_normalization="imagenet")
    try:
        student(torch.randn(2, 3, 32, 32))
        with pytest.raises(ValueError, match=r"rgb_input='normalized' declares .* spans .* instead of \[0, 1\]"):
            hs(torch.rand(2, 3, 32, 32) * 255)
        student(torch.randn(2, 3, 32, 32))
        with pytest.raises(ValueError, match=r"confidence must lie in \[0, 1\].*first call"):
            hs(torch.randn(2, 3, 32, 32), confidence=torch.tensor([0.5, 80.0]))
    finally:
        hs.remove()


def test_confidence_max_value_inf_fails_at_construction():
    with pytest.raises(ValueError, match="max_value must be a positive finite number"):
        td.LuminanceConfidence(max_value=math.inf)
    with pytest.raises(ValueError, match="max_value must be a positive finite number"):
        td.LuminanceConfidence(max_value=math.nan)


# ----------------------------------------------------------------------------------------------------
# item 11: values that make no sense; double backward
# ----------------------------------------------------------------------------------------------------
def test_confidence_outside_unit_interval_cannot_make_the_loss_negative():
    """Before: a confidence of -1 made the weighted loss negative (-0.46). It is clamped to [0, 1] (not refused:
    data never stops a run; HierarchicalSupervision names a wrong confidence= on its first calls)."""
    s, t = perturbed_pair((2, 4, 4, 6), 0.5, seed=11)
    for bad, clamped in (([-1.0, 0.5], [0.0, 0.5]), ([0.5, 1.5], [0.5, 1.0])):
        out = F.hierarchical_loss([s], [t], confidence=torch.tensor(bad))
        assert out.loss.item() >= 0
        assert out.loss.item() == F.hierarchical_loss([s], [t], confidence=torch.tensor(clamped)).loss.item()


def test_all_lambdas_zero_is_refused():
    """Before: a loss of 0 with no grad_fn, silently training nothing."""
    s, t = perturbed_pair((2, 4, 4, 6), 0.5, seed=12)
    with pytest.raises(ValueError, match="all 0"):
        F.hierarchical_loss([s], [t], lambda_map=0.0, lambda_cos=0.0, lambda_kl=0.0)


def test_normalize_must_be_a_bool():
    """Before: CorrelationLoss(normalize="no") normalized (a truthy string)."""
    with pytest.raises(ValueError, match="normalize must be True or False, got 'no'"):
        td.CorrelationLoss(normalize="no")
    s = torch.randn(1, 2, 3, 4)
    with pytest.raises(ValueError, match="normalize must be True or False"):
        F.correlation_loss(s, s, normalize="no")
    with pytest.raises(ValueError, match="normalize must be True or False"):
        F.hierarchical_loss([s], [s], normalize=0)
    with pytest.raises(ValueError, match="t_squared must be True or False"):
        td.TemperatureKLLoss(t_squared="yes")


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("normalize", [True, False])
def test_double_backward_matches_reference(mode, normalize):
    """A gradient penalty through the correlation loss: before, the closed-form backward was once_differentiable
    and its result a constant to autograd, so the penalty's derivative silently missed that term (0.00705 against
    0.00721 by finite differences)."""
    s, t = perturbed_pair((2, 3, 4, 5), 0.3, seed=13, dtype=torch.float64)
    w = torch.randn(3, 3, dtype=torch.float64, requires_grad=True)

    def penalty(fn, weights):
        student = torch.einsum("bchw,cd->bdhw", s, weights)
        (grad,) = torch.autograd.grad(fn(student, t), student, create_graph=True)
        return grad.square().sum()

    ours = penalty(lambda a, b: F.correlation_loss(a, b, mode=mode, normalize=normalize), w)
    (g_ours,) = torch.autograd.grad(ours, w)
    ref = penalty(lambda a, b: ref_correlation(a, b, mode, normalize).mean(), w)
    (g_ref,) = torch.autograd.grad(ref, w)
    torch.testing.assert_close(ours, ref, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(g_ours, g_ref, rtol=1e-8, atol=1e-12)
    x = s.clone().requires_grad_(True)
    assert torch.autograd.gradgradcheck(lambda a: F.correlation_loss(a, t, mode=mode, normalize=normalize), (x,))


# ----------------------------------------------------------------------------------------------------
# the errors list: meta tensors, NumPy scalars, construction-time checks, rounding below 0
# ----------------------------------------------------------------------------------------------------
def test_losses_on_meta_tensors_infer_shapes():
    """Before: a RuntimeError inside torch.autocast (no autocast for device 'meta')."""
    s = torch.empty(2, 4, 3, 5, device="meta")
    assert F.correlation_loss(s, s, reduction="none").shape == (2,)
    assert F.pooled_cosine_loss(s, s).shape == ()
    assert F.temperature_kl_loss(s, s, reduction="none").shape == (2,)
    assert F.hierarchical_loss([s], [s]).per_layer.shape == (1,)
    assert F.luminance_confidence(torch.empty(2, 3, 4, 4, device="meta")).shape == (2,)


def test_numpy_scalars_are_accepted():
    """Before: np.float32 temperatures and NumPy-int grid sizes were refused as 'not a number'."""
    s, t = perturbed_pair((2, 4, 3, 5), 0.5, seed=14)
    expected = F.temperature_kl_loss(s, t, temperature=2.0)
    torch.testing.assert_close(F.temperature_kl_loss(s, t, temperature=np.float32(2.0)), expected)
    torch.testing.assert_close(td.TemperatureKLLoss(temperature=np.float32(2.0))(s, t), expected)
    assert F.hierarchical_loss([s], [t], temperature=np.float32(2.0), lambda_map=np.float64(0.5)).loss.isfinite()
    tokens = torch.randn(2, 1 + 12, 8)
    grid = np.array([3, 4])
    out = F.tokens_to_map(tokens, (grid[0], grid[1]), prefix_tokens=np.int64(1))
    assert out.shape == (2, 8, 3, 4)
    with pytest.raises(ValueError, match="grid must be two positive ints"):
        F.tokens_to_map(tokens, (np.bool_(True), 12))


def test_temperature_too_small_is_refused():
    """Before: temperature 1e-45 was accepted and the logits features / T overflowed to a NaN loss."""
    s, t = perturbed_pair((2, 4, 3, 5), 0.5, seed=15)
    with pytest.raises(ValueError, match="temperature must be a positive finite number, got 1e-45"):
        F.temperature_kl_loss(s, t, temperature=1e-45)
    assert torch.isfinite(F.temperature_kl_loss(s, t, temperature=F.MIN_TEMPERATURE))


def test_rounding_below_zero_is_clamped():
    """Before: 1 - cos = -1.2e-7 for parallel vectors and KL = -9.5e-8 for (nearly) equal ones."""
    torch.manual_seed(16)
    worst_cos = worst_kl = 0.0
    for _ in range(50):
        s = torch.randn(8, 64, 2, 2) * 10
        worst_cos = min(worst_cos, F.pooled_cosine_loss(s, 3.0 * s, reduction="none").min().item())
        worst_kl = min(worst_kl, F.temperature_kl_loss(s, s * (1 + 1e-7), reduction="none").min().item())
    assert worst_cos >= 0 and worst_kl >= 0


def test_no_warning_from_ordinary_use():
    s, t = perturbed_pair((2, 4, 3, 5), 0.5, seed=17)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        F.hierarchical_loss([s], [t], confidence=F.luminance_confidence(torch.rand(2, 3, 4, 4) * 255))
