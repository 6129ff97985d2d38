"""The functional losses against plain float64 references of the equations as printed in the paper."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

import thermo_distill as td
from thermo_distill import _gram
from thermo_distill import functional as F

MODES = ("columns", "rows", "positions")


# ----------------------------------------------------------------------------------------------------
# references: the equations as printed, written as plainly as possible (float64, explicit Gram matrices, loops)
# ----------------------------------------------------------------------------------------------------
def ref_correlation(student, teacher, mode, normalize):
    """(B,) per-sample (1/C) sum_c ||G(s_c) - G(t_c)||_F^2 with the Gram matrix built explicitly."""
    s, t = student.double(), teacher.double()
    out = torch.zeros(s.shape[0], dtype=torch.float64)
    for n in range(s.shape[0]):
        total = 0.0
        for c in range(s.shape[1]):
            a, b = s[n, c], t[n, c]
            if normalize:
                a = a / a.norm() if a.norm() > 0 else a
                b = b / b.norm() if b.norm() > 0 else b
            if mode == "columns":
                ga, gb = a.T @ a, b.T @ b
            elif mode == "rows":
                ga, gb = a @ a.T, b @ b.T
            else:
                fa, fb = a.reshape(1, -1), b.reshape(1, -1)
                ga, gb = fa.T @ fa, fb.T @ fb
            total = total + ((ga - gb) ** 2).sum()
        out[n] = total / s.shape[1]
    return out


def ref_pool(x, pool):
    flat = x.double().reshape(x.shape[0], x.shape[1], -1)
    return flat.max(dim=-1).values if pool == "max" else flat.mean(dim=-1)


def ref_cosine(student, teacher, pool):
    s, t = ref_pool(student, pool), ref_pool(teacher, pool)
    return torch.tensor(
        [1 - float(s[n] @ t[n]) / (float(s[n].norm()) * float(t[n].norm())) for n in range(len(s))],
        dtype=torch.float64,
    )


def ref_kl(student, teacher, temperature, pool, t_squared):
    s, t = ref_pool(student, pool), ref_pool(teacher, pool)
    out = []
    for n in range(len(s)):
        p = np.exp(t[n].numpy() / temperature)
        p /= p.sum()
        q = np.exp(s[n].numpy() / temperature)
        q /= q.sum()
        value = float(np.sum(p * (np.log(p) - np.log(q))))
        out.append(value * temperature**2 if t_squared else value)
    return torch.tensor(out, dtype=torch.float64)


def ref_confidence(rgb, max_value=255.0, contrast_norm="max"):
    values = []
    for image in rgb.double().numpy() / max_value:
        y = 0.2126 * image[0] + 0.7152 * image[1] + 0.0722 * image[2]
        brightness = y.mean()
        contrast = math.sqrt(((y - brightness) ** 2).mean())
        values.append((brightness, contrast))
    b = np.array([v[0] for v in values])
    c = np.array([v[1] for v in values])
    if contrast_norm == "max":
        c = c / 0.5
    elif contrast_norm == "batch":
        c = (c - c.min()) / (c.max() - c.min())
    return torch.tensor((b + c) / 2)


def ref_hierarchical(student_maps, teacher_maps, lambdas, temperature, corr_mode, normalize, confidence, verification):
    """Eq. 11's alignment part: 1/(N L) sum_n sum_l of each sample's and layer's terms, one at a time."""
    lambda_map, lambda_cos, lambda_kl = lambdas
    n_samples, n_layers = student_maps[0].shape[0], len(student_maps)
    total = 0.0
    for n in range(n_samples):
        c_n = 1.0 if confidence is None else float(confidence[n])
        for layer in range(n_layers):
            s = student_maps[layer][n : n + 1].double()
            t = teacher_maps[layer][n : n + 1].double()
            w = 1.0
            if verification == "scale_student":
                s = c_n * s
            elif verification == "scale_teacher":
                t = c_n * t
            elif verification == "weight":
                w = c_n
            term = (
                lambda_map * float(ref_correlation(s, t, corr_mode, normalize)[0])
                + lambda_cos * float(ref_cosine(s, t, "max")[0])
                + lambda_kl * float(ref_kl(s, t, temperature, "max", False)[0])
            )
            total += w * term
    return total / (n_samples * n_layers)


def perturbed_pair(shape, relative, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    s = torch.randn(shape, generator=g, dtype=torch.float64)
    t = s + relative * s.abs().mean() * torch.randn(shape, generator=g, dtype=torch.float64)
    return s.to(dtype), t.to(dtype)


# ----------------------------------------------------------------------------------------------------
# correlation loss
# ----------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("normalize", [True, False])
@pytest.mark.parametrize("shape", [(3, 4, 5, 7), (2, 3, 7, 5), (2, 2, 1, 6), (1, 3, 4, 4)])
def test_correlation_matches_printed_equation_float64(mode, normalize, shape):
    s, t = perturbed_pair(shape, 1.0, dtype=torch.float64)
    expected = ref_correlation(s, t, mode, normalize)
    got = F.correlation_loss(s, t, mode=mode, normalize=normalize, reduction="none")
    assert got.dtype == torch.float64
    torch.testing.assert_close(got, expected, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("normalize", [True, False])
@pytest.mark.parametrize("relative", [1e-4, 1e-2, 1.0])
@pytest.mark.parametrize("shape", [(2, 16, 16, 40), (2, 16, 40, 16), (2, 6, 8, 8)])
def test_correlation_float32_within_1e4_of_float64(mode, normalize, relative, shape):
    # The regime relative=1e-4 is where teacher and student agree: the three-Gram expansion loses ~1e-4 there.
    s64, t64 = perturbed_pair(shape, relative, seed=1)
    s64, t64 = s64.double(), t64.double()  # the float32 inputs, exactly, in float64
    expected = ref_correlation(s64, t64, mode, normalize).mean()
    got = F.correlation_loss(s64.float(), t64.float(), mode=mode, normalize=normalize)
    assert got.dtype == torch.float32
    assert abs(got.double() - expected) / expected < 1e-4


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("normalize", [True, False])
def test_correlation_gradcheck(mode, normalize):
    s, t = perturbed_pair((2, 2, 3, 4), 0.5, seed=2, dtype=torch.float64)
    s.requires_grad_(True)
    t.requires_grad_(True)
    weight = torch.tensor([0.3, 1.2], dtype=torch.float64)
    assert torch.autograd.gradcheck(
        lambda a, b: F.correlation_loss(a, b, mode=mode, normalize=normalize, weight=weight), (s, t)
    )


@pytest.mark.parametrize("mode", MODES)
def test_correlation_properties(mode):
    s, t = perturbed_pair((4, 5, 4, 6), 1.0, seed=3)
    # zero when student == teacher
    assert torch.all(F.correlation_loss(s, s.clone(), mode=mode, reduction="none") == 0)
    # symmetric
    torch.testing.assert_close(F.correlation_loss(s, t, mode=mode), F.correlation_loss(t, s, mode=mode))
    # scale invariant when normalized (a different positive scale per sample and channel)
    scale_s = torch.rand(4, 5, 1, 1) * 10 + 0.1
    scale_t = torch.rand(4, 5, 1, 1) * 10 + 0.1
    torch.testing.assert_close(
        F.correlation_loss(scale_s * s, scale_t * t, mode=mode),
        F.correlation_loss(s, t, mode=mode),
        rtol=1e-5,
        atol=0,
    )
    # not scale invariant as printed: the Gram scales with the square of the map
    raw = F.correlation_loss(s, t, mode=mode, normalize=False)
    torch.testing.assert_close(F.correlation_loss(2 * s, 2 * t, mode=mode, normalize=False), 16 * raw)
    # batch order
    order = torch.tensor([2, 0, 3, 1])
    per_sample = F.correlation_loss(s, t, mode=mode, reduction="none")
    torch.testing.assert_close(F.correlation_loss(s[order], t[order], mode=mode, reduction="none"), per_sample[order])


def test_modes_differ_and_rows_is_columns_transposed():
    s, t = perturbed_pair((2, 3, 4, 6), 1.0, seed=4)
    columns = F.correlation_loss(s, t, mode="columns", normalize=False)
    rows = F.correlation_loss(s, t, mode="rows", normalize=False)
    positions = F.correlation_loss(s, t, mode="positions", normalize=False)
    assert len({round(float(v), 4) for v in (columns, rows, positions)}) == 3
    swapped = F.correlation_loss(s.transpose(-1, -2), t.transpose(-1, -2), mode="rows", normalize=False)
    torch.testing.assert_close(swapped, columns)


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("normalize", [True, False])
def test_correlation_gradient_matches_reference_autograd(mode, normalize):
    # the closed-form backward against autograd through the explicit-Gram reference, teacher grad included
    s, t = perturbed_pair((2, 3, 5, 7), 0.3, seed=21, dtype=torch.float64)
    s.requires_grad_(True)
    t.requires_grad_(True)
    weight = torch.tensor([0.7, 1.3], dtype=torch.float64)
    (F.correlation_loss(s, t, mode=mode, normalize=normalize, weight=weight, reduction="sum")).backward()
    ours = (s.grad.clone(), t.grad.clone())
    s.grad = t.grad = None
    (ref_correlation(s, t, mode, normalize) * weight).sum().backward()
    torch.testing.assert_close(ours[0], s.grad, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(ours[1], t.grad, rtol=1e-9, atol=1e-12)
    # a teacher without grad gets none, and the student's gradient is the same
    s.grad = None
    F.correlation_loss(s, t.detach(), mode=mode, normalize=normalize, weight=weight, reduction="sum").backward()
    torch.testing.assert_close(s.grad, ours[0], rtol=0, atol=0)


@pytest.mark.parametrize("mode", MODES)
def test_correlation_non_contiguous_inputs(mode):
    # maps straight from tokens_to_map are permuted views; results and gradients must not depend on the layout
    tokens = torch.randn(2, 1 + 4 * 6, 5, requires_grad=True)
    student = F.tokens_to_map(tokens, (4, 6), prefix_tokens=1)
    assert not student.is_contiguous()
    teacher = torch.randn(2, 5, 6, 4).transpose(-2, -1)  # (2, 5, 4, 6), a transposed view
    assert not teacher.is_contiguous()
    loss = F.correlation_loss(student, teacher, mode=mode)
    loss.backward()
    grad = tokens.grad.clone()
    tokens.grad = None
    dense = F.tokens_to_map(tokens, (4, 6), prefix_tokens=1).contiguous()
    reference = F.correlation_loss(dense, teacher.contiguous(), mode=mode)
    reference.backward()
    torch.testing.assert_close(loss, reference)
    torch.testing.assert_close(grad, tokens.grad)


@pytest.mark.parametrize("reduction", ["none", "mean", "sum"])
def test_reductions_and_weight(reduction):
    s, t = perturbed_pair((3, 4, 5, 6), 1.0, seed=5)
    weight = torch.tensor([0.0, 0.5, 2.0])
    per_sample = ref_correlation(s, t, "columns", True).float()
    expected = {
        "none": per_sample * weight,
        "mean": (per_sample * weight).mean(),
        "sum": (per_sample * weight).sum(),
    }
    got = F.correlation_loss(s, t, reduction=reduction, weight=weight)
    assert got.shape == ((3,) if reduction == "none" else ())
    torch.testing.assert_close(got, expected[reduction], rtol=1e-5, atol=1e-6)
    unweighted = F.correlation_loss(s, t, reduction=reduction)
    expected_unweighted = {"none": per_sample, "mean": per_sample.mean(), "sum": per_sample.sum()}[reduction]
    torch.testing.assert_close(unweighted, expected_unweighted, rtol=1e-5, atol=1e-6)


def test_positions_never_builds_the_hw_by_hw_matrix():
    # ViT-B/16 tokens at 256 x 640: the naive HW x HW Gram would take 768 * 640**2 * 4 B = 1.26 GB per sample.
    s, t = perturbed_pair((1, 768, 16, 40), 1.0, seed=6)
    largest = []

    def pack(x):
        largest.append(x.numel())
        return x

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda x: x):
        s.requires_grad_(True)
        F.correlation_loss(s, t, mode="positions").backward()
    assert max(largest) <= 768 * 16 * 40  # O(C * HW), nothing quadratic in HW


class _OpCounter(TorchDispatchMode):
    def __init__(self):
        super().__init__()
        self.count = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.count += 1
        return func(*args, **(kwargs or {}))


def _ops_of_step(loss_fn, student, teacher):
    """Top-level aten ops of one forward and backward."""
    student = student.clone().requires_grad_(True)
    with _OpCounter() as counter:
        loss_fn(student, teacher).backward()
    return counter.count


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("shape", [(3, 5, 4, 6), (3, 5, 6, 4)])
def test_correlation_in_chunks_equals_one_pass(mode, shape, monkeypatch):
    # above _CHUNK_ELEMENTS the float64 normalization runs on chunks of maps (the last one shorter here)
    s, t = perturbed_pair(shape, 1e-3, seed=22)
    s, t = s.requires_grad_(True), (100 * t).requires_grad_(True)
    one_pass = F.correlation_loss(s, t, mode=mode, reduction="none")
    grads = torch.autograd.grad(one_pass.sum(), (s, t))
    monkeypatch.setattr(_gram, "_CHUNK_ELEMENTS", 4 * shape[-2] * shape[-1])  # 15 maps in chunks of 4
    chunked = F.correlation_loss(s, t, mode=mode, reduction="none")
    torch.testing.assert_close(chunked, one_pass, rtol=1e-6, atol=0)
    for got, want in zip(torch.autograd.grad(chunked.sum(), (s, t)), grads, strict=True):
        torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-12)
    expected = ref_correlation(s.detach(), t.detach(), mode, True)
    torch.testing.assert_close(chunked.double(), expected, rtol=1e-5, atol=0)


@pytest.mark.parametrize("mode", MODES)
def test_correlation_op_count_does_not_grow_with_the_maps(mode, monkeypatch):
    # one pass up to _CHUNK_ELEMENTS: the ops launched (a kernel each on a GPU) are the same for 640 elements and
    # for 655k (previously a float64 chunk loop of 2^18 elements, ~25 ops a chunk); above it they grow
    small, large = perturbed_pair((1, 1, 16, 40), 0.1, seed=23), perturbed_pair((2, 512, 16, 40), 0.1, seed=23)
    loss = lambda a, b: F.correlation_loss(a, b, mode=mode)  # noqa: E731
    assert _ops_of_step(loss, *small) == _ops_of_step(loss, *large)
    monkeypatch.setattr(_gram, "_CHUNK_ELEMENTS", 1 << 18)
    assert _ops_of_step(loss, *large) > _ops_of_step(loss, *small) + 10


# ----------------------------------------------------------------------------------------------------
# latent losses
# ----------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("pool", ["max", "avg"])
@pytest.mark.parametrize("shape", [(3, 7, 4, 5), (2, 5, 9), (2, 6)])
def test_pooled_cosine_matches_equation(pool, shape):
    s, t = perturbed_pair(shape, 1.0, seed=7, dtype=torch.float64)
    if len(shape) == 2:
        expected = torch.tensor(
            [1 - float(s[n] @ t[n]) / float(s[n].norm() * t[n].norm()) for n in range(len(s))],
            dtype=torch.float64,
        )
    else:
        expected = ref_cosine(s, t, pool)
    got = F.pooled_cosine_loss(s, t, pool=pool, reduction="none")
    torch.testing.assert_close(got, expected.double(), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("pool", ["max", "avg"])
@pytest.mark.parametrize("temperature", [0.5, 1.0, 4.0])
@pytest.mark.parametrize("t_squared", [False, True])
def test_temperature_kl_matches_equation(pool, temperature, t_squared):
    s, t = perturbed_pair((3, 7, 4, 5), 1.0, seed=8, dtype=torch.float64)
    expected = ref_kl(s, t, temperature, pool, t_squared)
    got = F.temperature_kl_loss(s, t, temperature=temperature, pool=pool, t_squared=t_squared, reduction="none")
    torch.testing.assert_close(got, expected, rtol=1e-9, atol=1e-12)


def test_kl_direction_is_teacher_first():
    s = torch.tensor([[3.0, 0.0, 0.0]], dtype=torch.float64)
    t = torch.tensor([[0.0, 1.0, 2.0]], dtype=torch.float64)
    p, q = torch.softmax(t, -1), torch.softmax(s, -1)
    forward = float((p * (p / q).log()).sum())
    backward = float((q * (q / p).log()).sum())
    assert abs(forward - backward) > 0.05  # the two directions differ here, so the test can tell them apart
    assert F.temperature_kl_loss(s, t).item() == pytest.approx(forward, rel=1e-12)


def test_latent_properties():
    s, t = perturbed_pair((4, 6, 3, 5), 1.0, seed=9)
    for fn in (F.pooled_cosine_loss, F.temperature_kl_loss):
        assert torch.all(fn(s, s.clone(), reduction="none").abs() < 1e-6)
        order = torch.tensor([3, 1, 0, 2])
        torch.testing.assert_close(fn(s[order], t[order], reduction="none"), fn(s, t, reduction="none")[order])
    # cosine is scale invariant (positive scale per sample)
    scale = torch.rand(4, 1, 1, 1) + 0.5
    torch.testing.assert_close(F.pooled_cosine_loss(scale * s, t), F.pooled_cosine_loss(s, t))


@pytest.mark.parametrize("pool", ["max", "avg"])
def test_latent_gradcheck(pool):
    s, t = perturbed_pair((2, 4, 3, 3), 1.0, seed=10, dtype=torch.float64)
    s.requires_grad_(True)
    t.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b: F.pooled_cosine_loss(a, b, pool=pool), (s, t))
    assert torch.autograd.gradcheck(
        lambda a, b: F.temperature_kl_loss(a, b, pool=pool, temperature=2.0, t_squared=True), (s, t)
    )


# ----------------------------------------------------------------------------------------------------
# numerics: zero maps, half precision, autocast, compile
# ----------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("which", ["student", "teacher", "both"])
def test_zero_maps_give_finite_values_and_gradients(which):
    s = torch.randn(2, 4, 3, 5)
    t = torch.randn(2, 4, 3, 5)
    if which in ("student", "both"):
        s = torch.zeros_like(s)
    if which in ("teacher", "both"):
        t = torch.zeros_like(t)
    s.requires_grad_(True)
    t.requires_grad_(True)
    losses = [F.correlation_loss(s, t, mode=m, normalize=n) for m in MODES for n in (True, False)]
    losses += [F.pooled_cosine_loss(s, t), F.temperature_kl_loss(s, t, temperature=0.1)]
    total = torch.stack(losses).sum()
    grads = torch.autograd.grad(total, [s, t])
    assert torch.isfinite(total)
    assert all(torch.isfinite(g).all() for g in grads)
    if which == "both":
        assert F.correlation_loss(s, t).item() == 0.0


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_precision_inputs_compute_in_float32(dtype):
    s, t = perturbed_pair((2, 8, 4, 6), 0.1, seed=11)
    s_half, t_half = s.to(dtype), t.to(dtype)
    for fn in (F.correlation_loss, F.pooled_cosine_loss, F.temperature_kl_loss):
        got = fn(s_half, t_half)
        assert got.dtype == torch.float32
        torch.testing.assert_close(got, fn(s_half.float(), t_half.float()))
    # large half-precision values whose squares overflow fp16 stay finite
    big = torch.full((1, 2, 4, 4), 60000.0, dtype=torch.float16)
    assert torch.isfinite(F.correlation_loss(big, big * 0.5, normalize=False))


def test_autocast_bf16_cpu_returns_float32():
    s, t = perturbed_pair((2, 8, 4, 6), 0.1, seed=12)
    s.requires_grad_(True)
    expected = {fn: fn(s, t) for fn in (F.correlation_loss, F.pooled_cosine_loss, F.temperature_kl_loss)}
    with torch.autocast("cpu", dtype=torch.bfloat16):
        for fn, value in expected.items():
            got = fn(s, t)
            assert got.dtype == torch.float32
            # autocast would run the matmuls in bf16 (~1e-2 error); the losses must not be affected
            torch.testing.assert_close(got, value, rtol=1e-6, atol=1e-7)
            got.backward()
        out = F.hierarchical_loss([s], [t], confidence=torch.tensor([0.5, 1.0]))
        assert out.loss.dtype == torch.float32
        conf = F.luminance_confidence(torch.rand(2, 3, 4, 4) * 255)
        assert conf.dtype == torch.float32
    assert torch.isfinite(s.grad).all()


@pytest.mark.parametrize("shape", [(2, 8, 6, 4), (2, 8, 4, 6)])  # K <= R (Gram form) and K > R (S/D form)
@pytest.mark.parametrize("mode", ["columns", "rows"])
def test_autocast_backward_matches_float32(shape, mode):
    # backward() called inside the autocast region runs the closed-form backward there too: its products must stay
    # float32 (before: bmm went to bf16 and the in-place baddbmm_ on it refused the float32 operands)
    s, t = perturbed_pair(shape, 0.1, seed=13)
    s.requires_grad_(True)
    want = torch.autograd.grad(F.correlation_loss(s, t, mode=mode), s)[0]
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = torch.autograd.grad(F.correlation_loss(s, t, mode=mode), s)[0]
    assert got.dtype == torch.float32
    torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-9)


@pytest.mark.slow  # inductor builds C++ for the correlation loss: ~15 s of CPU
def test_torch_compile_fullgraph():
    # inductor on the hot path (the correlation loss), graph capture without code generation for the others:
    # what can fail is tracing (graph breaks), and inductor's C++ build costs ~20 s per function on 2 cores.
    s, t = perturbed_pair((2, 4, 3, 5), 1.0, seed=13)
    compiled = torch.compile(F.correlation_loss, fullgraph=True)
    torch.testing.assert_close(compiled(s, t), F.correlation_loss(s, t))
    calls = {
        F.correlation_loss: dict(mode="positions"),
        F.pooled_cosine_loss: dict(pool="avg"),
        F.temperature_kl_loss: dict(temperature=2.0),
    }
    for fn, kwargs in calls.items():
        traced = torch.compile(fn, fullgraph=True, backend="aot_eager")
        torch.testing.assert_close(traced(s, t, **kwargs), fn(s, t, **kwargs))
    rgb = torch.rand(2, 3, 4, 4) * 255
    traced_conf = torch.compile(F.luminance_confidence, fullgraph=True, backend="aot_eager")
    torch.testing.assert_close(traced_conf(rgb), F.luminance_confidence(rgb))
    maps = [torch.randn(2, 4, 3, 5) for _ in range(2)]
    traced_h = torch.compile(
        lambda a, b, c: F.hierarchical_loss(a, b, confidence=c).loss, fullgraph=True, backend="aot_eager"
    )
    conf = torch.tensor([0.2, 0.9])
    torch.testing.assert_close(
        traced_h(maps, maps[::-1], conf), F.hierarchical_loss(maps, maps[::-1], confidence=conf).loss
    )


# ----------------------------------------------------------------------------------------------------
# modules == functions
# ----------------------------------------------------------------------------------------------------
def test_modules_equal_functions():
    s, t = perturbed_pair((3, 5, 4, 6), 1.0, seed=14)
    weight = torch.tensor([1.0, 0.5, 0.1])
    pairs = [
        (
            td.CorrelationLoss(mode="rows", normalize=False, reduction="sum"),
            lambda w: F.correlation_loss(s, t, mode="rows", normalize=False, reduction="sum", weight=w),
        ),
        (
            td.PooledCosineLoss(pool="avg", reduction="none"),
            lambda w: F.pooled_cosine_loss(s, t, pool="avg", reduction="none", weight=w),
        ),
        (
            td.TemperatureKLLoss(temperature=3.0, t_squared=True),
            lambda w: F.temperature_kl_loss(s, t, temperature=3.0, t_squared=True, weight=w),
        ),
    ]
    for module, fn in pairs:
        torch.testing.assert_close(module(s, t), fn(None), rtol=0, atol=0)
        torch.testing.assert_close(module(s, t, weight), fn(weight), rtol=0, atol=0)
        assert repr(module)
    rgb = torch.rand(3, 3, 5, 5) * 255
    torch.testing.assert_close(
        td.LuminanceConfidence(contrast_norm="batch")(rgb), F.luminance_confidence(rgb, contrast_norm="batch")
    )


# ----------------------------------------------------------------------------------------------------
# luminance confidence
# ----------------------------------------------------------------------------------------------------
def test_confidence_known_values():
    black = torch.zeros(1, 3, 8, 8)
    white = torch.full((1, 3, 8, 8), 255.0)
    half = torch.zeros(1, 3, 8, 8)
    half[..., :4] = 255.0
    got = F.luminance_confidence(torch.cat([black, white, half]))
    torch.testing.assert_close(got, torch.tensor([0.0, 0.5, 0.75]))
    assert got[0].item() == 0.0


@pytest.mark.parametrize("contrast_norm", ["max", "batch", "none"])
def test_confidence_matches_reference(contrast_norm):
    rgb = torch.rand(4, 3, 6, 7, dtype=torch.float64) * torch.tensor([40.0, 120.0, 255.0, 200.0]).view(4, 1, 1, 1)
    got = F.luminance_confidence(rgb, contrast_norm=contrast_norm)
    torch.testing.assert_close(got, ref_confidence(rgb, contrast_norm=contrast_norm), rtol=1e-12, atol=1e-12)
    assert torch.all((got >= 0) & (got <= 1))


def test_confidence_input_forms():
    rgb8 = (torch.rand(2, 3, 6, 6) * 255).round().to(torch.uint8)
    torch.testing.assert_close(F.luminance_confidence(rgb8), F.luminance_confidence(rgb8.float()))
    torch.testing.assert_close(
        F.luminance_confidence(rgb8.float() / 255, max_value=1.0), F.luminance_confidence(rgb8.float())
    )
    # per image: one image's confidence does not depend on its batch under "max"
    single = F.luminance_confidence(rgb8[:1].float())
    torch.testing.assert_close(F.luminance_confidence(rgb8.float())[:1], single)
    black = torch.zeros(2, 3, 4, 4, requires_grad=True)
    F.luminance_confidence(black).sum().backward()
    assert torch.isfinite(black.grad).all()


# ----------------------------------------------------------------------------------------------------
# tokens and pooling
# ----------------------------------------------------------------------------------------------------
def test_tokens_to_map_matches_manual_reshape():
    tokens = torch.randn(2, 5 + 3 * 4, 6)
    maps = F.tokens_to_map(tokens, (3, 4), prefix_tokens=5)
    assert maps.shape == (2, 6, 3, 4)
    for i in range(3):
        for j in range(4):
            torch.testing.assert_close(maps[:, :, i, j], tokens[:, 5 + i * 4 + j, :])


def test_global_pool():
    x = torch.randn(2, 3, 4, 5)
    torch.testing.assert_close(F.global_pool(x), x.amax(dim=(2, 3)))
    torch.testing.assert_close(F.global_pool(x, "avg"), x.mean(dim=(2, 3)))


# ----------------------------------------------------------------------------------------------------
# hierarchical loss
# ----------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("verification", ["weight", "scale_student", "scale_teacher", None, "none"])
@pytest.mark.parametrize("corr_mode,normalize", [("columns", True), ("positions", False), ("rows", True)])
def test_hierarchical_loss_matches_reference_loop(verification, corr_mode, normalize):
    g = torch.Generator().manual_seed(15)
    shapes = [(3, 6, 4, 5), (3, 6, 4, 5), (3, 10, 2, 3)]  # a layer of another width and grid too
    student = [torch.randn(s, generator=g, dtype=torch.float64) for s in shapes]
    teacher = [torch.randn(s, generator=g, dtype=torch.float64) for s in shapes]
    confidence = torch.tensor([0.2, 0.9, 0.55], dtype=torch.float64)
    lambdas = (0.5, 1.0, 0.1)
    out = F.hierarchical_loss(
        student,
        teacher,
        lambda_map=lambdas[0],
        lambda_cos=lambdas[1],
        lambda_kl=lambdas[2],
        temperature=2.0,
        corr_mode=corr_mode,
        normalize=normalize,
        confidence=confidence,
        verification=verification,
    )
    ref_mode = None if verification == "none" else verification
    expected = ref_hierarchical(student, teacher, lambdas, 2.0, corr_mode, normalize, confidence, ref_mode)
    assert out.loss.item() == pytest.approx(expected, rel=1e-10)
    assert out.per_layer.shape == (3,)
    assert out.loss.item() == pytest.approx(out.per_layer.mean().item(), rel=1e-12)
    recombined = lambdas[0] * out.map_loss + lambdas[1] * out.cos_loss + lambdas[2] * out.kl_loss
    assert out.loss.item() == pytest.approx(recombined.item(), rel=1e-10)
    logged = out.as_dict()
    assert set(logged) >= {"loss", "map_loss", "cos_loss", "kl_loss", "layer_0", "layer_2", "confidence"}
    assert all(isinstance(v, float) for v in logged.values())


def test_hierarchical_loss_terms_and_gradients():
    student = [torch.randn(2, 4, 3, 5, requires_grad=True) for _ in range(2)]
    teacher = [torch.randn(2, 4, 3, 5) for _ in range(2)]
    out = F.hierarchical_loss(student, teacher)
    assert out.confidence is None  # no confidence given: no verification
    out.loss.backward()
    assert all(s.grad is not None and s.grad.abs().sum() > 0 for s in student)
    only_map = F.hierarchical_loss(student, teacher, lambda_cos=0.0, lambda_kl=0.0)
    assert only_map.cos_loss.item() == 0.0 and only_map.kl_loss.item() == 0.0
    assert only_map.loss.item() == pytest.approx(0.5 * out.map_loss.item(), rel=1e-6)
    # verification by weight: a zero-confidence sample contributes nothing
    conf = torch.tensor([1.0, 0.0])
    weighted = F.hierarchical_loss(student, teacher, confidence=conf)
    first = F.hierarchical_loss([s[:1] for s in student], [t[:1] for t in teacher])
    assert weighted.loss.item() == pytest.approx(first.loss.item() / 2, rel=1e-6)
    # scale_student with normalize=True only changes the KL term (correlation and cosine are scale invariant)
    scaled = F.hierarchical_loss(student, teacher, confidence=torch.tensor([0.3, 0.7]), verification="scale_student")
    plain = F.hierarchical_loss(student, teacher, verification=None)
    assert scaled.map_loss.item() == pytest.approx(plain.map_loss.item(), rel=1e-5)
    assert scaled.cos_loss.item() == pytest.approx(plain.cos_loss.item(), rel=1e-5)
    assert scaled.kl_loss.item() != pytest.approx(plain.kl_loss.item(), rel=1e-3)


def _per_layer_loss(student, teacher, confidence, corr_mode):
    """hierarchical_loss's total by the public functions, one layer at a time (what batching must not change)."""
    total = 0.0
    for s, t in zip(student, teacher, strict=True):
        per_sample = (
            0.5 * F.correlation_loss(s, t, mode=corr_mode, reduction="none")
            + F.pooled_cosine_loss(s, t, reduction="none")
            + 0.1 * F.temperature_kl_loss(s, t, reduction="none")
        )
        total = total + (per_sample * confidence).mean()
    return total / len(student)


@pytest.mark.parametrize("corr_mode", MODES)
def test_hierarchical_loss_float32_at_a_scale_gap(corr_mode):
    # float32 layers of two widths, interleaved (the latent terms of all layers of one width go in one call and
    # come back in layer order), teacher = 100 x (student + 1e-4): values against the float64 reference loop,
    # gradients against the per-layer composition of the public functions
    g = torch.Generator().manual_seed(24)
    shapes = [(3, 6, 4, 5), (3, 10, 5, 4), (3, 6, 4, 5), (3, 10, 2, 3)]
    student = [torch.randn(shape, generator=g) for shape in shapes]
    teacher = [100 * (s + 1e-4 * torch.randn(s.shape, generator=g)) for s in student]
    confidence = torch.tensor([0.2, 0.9, 0.55])
    expected = ref_hierarchical(student, teacher, (0.5, 1.0, 0.1), 1.0, corr_mode, True, confidence, "weight")
    per_layer = [
        ref_hierarchical([s], [t], (0.5, 1.0, 0.1), 1.0, corr_mode, True, confidence, "weight")
        for s, t in zip(student, teacher, strict=True)
    ]
    student = [s.requires_grad_(True) for s in student]
    out = F.hierarchical_loss(student, teacher, corr_mode=corr_mode, confidence=confidence)
    assert out.loss.dtype == torch.float32
    assert out.loss.item() == pytest.approx(expected, rel=1e-5)
    torch.testing.assert_close(out.per_layer.double(), torch.tensor(per_layer, dtype=torch.float64), rtol=1e-5, atol=0)
    grads = torch.autograd.grad(out.loss, student)
    want = torch.autograd.grad(_per_layer_loss(student, teacher, confidence, corr_mode), student)
    for got, ref in zip(grads, want, strict=True):
        torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-9)


def test_hierarchical_loss_op_count_is_that_of_one_layer_per_layer():
    # no chunk loop, and the latent terms in one call for all layers: each extra layer adds the same few ops
    def ops(layers):
        s, t = perturbed_pair((2, 8, 16, 40), 0.1, seed=25)
        student = [s.clone().requires_grad_(True) for _ in range(layers)]
        with _OpCounter() as counter:
            F.hierarchical_loss(student, [t] * layers, confidence=torch.tensor([0.5, 1.0])).loss.backward()
        return counter.count

    one, two, four = ops(1), ops(2), ops(4)
    assert four - two == 2 * (two - one)  # linear in L
    assert two - one < 100  # a layer: its correlation (~60 ops), two poolings and the stacking


class _HostReads(TorchDispatchMode):
    """Records the ops that copy a tensor's value to the host (``.item()``, ``.tolist()``, ``bool(t)``)."""

    def __init__(self):
        super().__init__()
        self.reads = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func is torch.ops.aten._local_scalar_dense.default:
            self.reads.append(func)
        return func(*args, **(kwargs or {}))


@pytest.mark.parametrize("verification", ["weight", "scale_student", "scale_teacher"])
def test_hierarchical_loss_clamps_the_confidence(verification):
    # data never stops a run: a confidence outside [0, 1] is clamped to it, not refused mid-training (before: a
    # ValueError after a host read of its bounds on every call); the loss cannot go negative (a confidence of -1
    # once gave -0.46), and the result is that of the clamped confidence, which the output carries
    s, t = perturbed_pair((2, 4, 4, 6), 0.5, seed=11)
    layers = ([s, s.flip(-1)], [t, t.flip(-1)])
    for bad, clamped in (([-1.0, 0.5], [0.0, 0.5]), ([0.5, 1.5], [0.5, 1.0]), ([-3.0, 80.0], [0.0, 1.0])):
        out = F.hierarchical_loss(*layers, confidence=torch.tensor(bad), verification=verification)
        want = F.hierarchical_loss(*layers, confidence=torch.tensor(clamped), verification=verification)
        assert out.loss.item() >= 0
        torch.testing.assert_close(out.loss, want.loss, rtol=0, atol=0)
        torch.testing.assert_close(out.per_layer, want.per_layer, rtol=0, atol=0)
        torch.testing.assert_close(out.confidence, torch.tensor(clamped))
    nan = F.hierarchical_loss(*layers, confidence=torch.tensor([math.nan, 0.5]), verification=verification)
    assert math.isnan(nan.loss.item())  # NaN is not clamped away: it propagates


def test_hierarchical_loss_reads_no_value_to_the_host():
    # no host synchronization in the forward or the backward, with a confidence in range or not
    s, t = perturbed_pair((2, 4, 6, 5), 0.5, seed=12)
    for confidence in (torch.tensor([0.3, 0.9]), torch.tensor([-1.0, 2.0]), None):
        student = [s.clone().requires_grad_(True), s.flip(-1).requires_grad_(True)]
        with _HostReads() as host:
            F.hierarchical_loss(student, [t, t.flip(-1)], confidence=confidence).loss.backward()
        assert host.reads == []
    with _HostReads() as host:  # the recorder sees a host read
        s.sum().item()
    assert len(host.reads) == 1


@pytest.mark.slow  # dynamo + AOTAutograd trace the whole objective, forward and backward: ~5 s of CPU each
@pytest.mark.parametrize("corr_mode", ["columns", "positions"])
def test_hierarchical_loss_compiles_without_graph_breaks(corr_mode):
    # graph capture of the whole objective, forward and backward, fullgraph (a graph break is an error; aot_eager:
    # tracing is what can fail, and inductor's C++ build would cost ~20 s a graph on 2 cores); layers of two widths
    # and, in columns mode, both Gram forms (K <= R and K > R; rows mode runs the same ops on the transposes)
    g = torch.Generator().manual_seed(26)
    shapes = [(2, 4, 3, 5), (2, 6, 5, 3), (2, 4, 3, 5)]
    student = [torch.randn(shape, generator=g, requires_grad=True) for shape in shapes]
    teacher = [10 * torch.randn(shape, generator=g) for shape in shapes]
    confidence = torch.tensor([0.3, 1.8])  # clamped in the graph, like any value

    def loss(s, t, c):
        return F.hierarchical_loss(s, t, corr_mode=corr_mode, confidence=c).loss

    compiled = torch.compile(loss, fullgraph=True, backend="aot_eager")
    value = compiled(student, teacher, confidence)
    grads = torch.autograd.grad(value, student)
    eager = loss(student, teacher, confidence)
    torch.testing.assert_close(value, eager)
    for got, want in zip(grads, torch.autograd.grad(eager, student), strict=True):
        torch.testing.assert_close(got, want)


# ----------------------------------------------------------------------------------------------------
# errors
# ----------------------------------------------------------------------------------------------------
X = torch.randn(2, 3, 4, 5)

ERRORS = [
    (
        lambda: F.correlation_loss(X[0], X[0]),
        r"student must have shape \(B, C, H, W\), got 3-D shape \(3, 4, 5\)",
    ),
    (
        lambda: F.correlation_loss(X, X[:, :2]),
        r"same shape.*student \(2, 3, 4, 5\) and teacher \(2, 2, 4, 5\)",
    ),
    (lambda: F.correlation_loss(X.long(), X.long()), r"floating point dtype, got torch.int64"),
    (
        lambda: F.correlation_loss(X, X, mode="diag"),
        r"mode must be one of \['columns', 'rows', 'positions'\], got 'diag'",
    ),
    (lambda: F.correlation_loss(X, X, reduction="avg"), r"reduction must be one of .*got 'avg'"),
    (
        lambda: F.correlation_loss(X, X, weight=torch.ones(3)),
        r"weight must have shape \(B,\) = \(2,\), got \(3,\)",
    ),
    (
        lambda: F.correlation_loss(X, X, weight=torch.ones(2, 1)),
        r"weight must have shape \(B,\) = \(2,\), got \(2, 1\)",
    ),
    (lambda: F.correlation_loss(X, [1.0]), r"teacher must be a torch.Tensor, got list"),
    (lambda: F.pooled_cosine_loss(X, X, pool="min"), r"pool must be one of \['max', 'avg'\], got 'min'"),
    (
        lambda: F.pooled_cosine_loss(X[0, 0, 0], X[0, 0, 0]),
        r"student must have shape \(B, C, \*spatial\), got 1-D",
    ),
    (
        lambda: F.temperature_kl_loss(X, X, temperature=0.0),
        r"temperature must be a positive finite number, got 0.0",
    ),
    (
        lambda: F.temperature_kl_loss(X, X, temperature=-1),
        r"temperature must be a positive finite number, got -1",
    ),
    (lambda: F.temperature_kl_loss(X, X, pool="sum"), r"pool must be one of"),
    (lambda: F.temperature_kl_loss(X, X.half()[:1]), r"same shape"),
    (
        lambda: F.luminance_confidence(torch.rand(2, 1, 4, 4)),
        r"rgb must have shape \(B, 3, H, W\), got \(2, 1, 4, 4\)",
    ),
    (
        lambda: F.luminance_confidence(torch.rand(3, 4, 4)),
        r"rgb must have shape \(B, 3, H, W\), got \(3, 4, 4\)",
    ),
    (
        lambda: F.luminance_confidence(torch.zeros(2, 3, 4, 4, dtype=torch.uint8), max_value=1.0),
        r"integer dtype torch.uint8, whose images are not in \[0, 1\], but max_value=1.0",
    ),
    (
        lambda: F.luminance_confidence(torch.zeros(2, 3, 4, 4, dtype=torch.int16), max_value=0.5),
        r"integer dtype torch.int16.*pass the white level",
    ),
    (
        lambda: F.luminance_confidence(torch.rand(1, 3, 2, 2), contrast_norm="std"),
        r"contrast_norm must be one of",
    ),
    (
        lambda: F.tokens_to_map(torch.randn(2, 10, 4), (3, 3)),
        r"tokens has 10 tokens, expected .* 0 \+ 3\*3 = 9",
    ),
    (
        lambda: F.tokens_to_map(torch.randn(2, 10, 4), (3, 3), prefix_tokens=-1),
        r"prefix_tokens must be a non-neg",
    ),
    (
        lambda: F.tokens_to_map(torch.randn(10, 4), (2, 5)),
        r"tokens must have shape \(B, P \+ H\*W, C\), got \(10, 4\)",
    ),
    (lambda: F.global_pool(X, "median"), r"pool must be one of"),
    (lambda: F.hierarchical_loss([X], [X, X]), r"1 student and 2 teacher maps"),
    (lambda: F.hierarchical_loss([], []), r"non-zero number"),
    (lambda: F.hierarchical_loss(X, X), r"sequences of \(B, C, H, W\) tensors"),
    (
        lambda: F.hierarchical_loss([X, X[:, :, :2]], [X, X]),
        r"layer 1: student and teacher must have the same shape",
    ),
    (
        lambda: F.hierarchical_loss([X, X[:1]], [X, X[:1]]),
        r"same batch size, layer 0 has 2 and layer 1 has 1",
    ),
    (lambda: F.hierarchical_loss([X], [X], verification="soft"), r"verification must be one of"),
    (
        lambda: F.hierarchical_loss([X], [X], confidence=torch.ones(3)),
        r"confidence must have shape \(B,\) = \(2,\)",
    ),
    (
        lambda: F.hierarchical_loss([X], [X], lambda_map=-1.0),
        r"lambda_map must be a non-negative finite number",
    ),
    (lambda: F.hierarchical_loss([X], [X], corr_mode="x"), r"corr_mode must be one of"),
    (lambda: td.CorrelationLoss(mode="x"), r"mode must be one of"),
    (lambda: td.TemperatureKLLoss(temperature=0), r"temperature must be a positive"),
    (lambda: td.PooledCosineLoss(reduction="max"), r"reduction must be one of"),
    (lambda: td.LuminanceConfidence(contrast_norm="minmax"), r"contrast_norm must be one of"),
]


@pytest.mark.parametrize("call,message", ERRORS, ids=[str(i) for i in range(len(ERRORS))])
def test_errors_name_expected_and_received(call, message):
    with pytest.raises(ValueError, match=message):
        call()
