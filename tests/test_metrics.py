"""Tests of thermo_distill.metrics against plain float64 numpy references of the MS^2 protocol."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from thermo_distill.metrics import (
    DEPTH_METRIC_KEYS,
    DISPARITY_METRIC_KEYS,
    DepthMetricAccumulator,
    DisparityMetricAccumulator,
    MetricAccumulator,
    depth_metrics,
    disparity_metrics,
)


# ----------------------------------------------------------------------------------------------------------------------
# references (numpy, float64, written from MS2.md)
# ----------------------------------------------------------------------------------------------------------------------
def np_bilinear(img: np.ndarray, out_h: int, out_w: int) -> np.ndarray:
    """Bilinear resize with half-pixel centres (PyTorch's align_corners=False), edges clamped."""
    in_h, in_w = img.shape

    def axis(out_n: int, in_n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        src = (np.arange(out_n) + 0.5) * (in_n / out_n) - 0.5
        src = np.clip(src, 0.0, None)
        lo = np.minimum(np.floor(src).astype(int), in_n - 1)
        hi = np.minimum(lo + 1, in_n - 1)
        return lo, hi, src - lo

    y0, y1, wy = axis(out_h, in_h)
    x0, x1, wx = axis(out_w, in_w)
    top = img[y0][:, x0] * (1 - wx) + img[y0][:, x1] * wx
    bottom = img[y1][:, x0] * (1 - wx) + img[y1][:, x1] * wx
    return top * (1 - wy)[:, None] + bottom * wy[:, None]


def ref_depth(pred, gt, min_depth=1e-3, max_depth=80.0, median_scaling=False):
    pred = np.asarray(pred, dtype=np.float64).reshape(len(gt), *np.shape(pred)[-2:])
    gt = np.asarray(gt, dtype=np.float64).reshape(len(gt), *np.shape(gt)[-2:])
    rows = []
    for p_img, g_img in zip(pred, gt, strict=True):
        if p_img.shape != g_img.shape:
            p_img = np_bilinear(p_img, *g_img.shape)
        valid = (g_img > min_depth) & (g_img < max_depth)
        if not valid.any():
            continue
        g, p = g_img[valid], p_img[valid]
        if median_scaling:
            p = p * np.median(g) / np.median(p)
        p = np.clip(p, min_depth, max_depth)
        thresh = np.maximum(g / p, p / g)
        rows.append(
            [
                np.mean(np.abs(g - p) / g),
                np.mean((g - p) ** 2 / g),
                np.sqrt(np.mean((g - p) ** 2)),
                np.sqrt(np.mean((np.log(g) - np.log(p)) ** 2)),
                np.mean(thresh < 1.25),
                np.mean(thresh < 1.25**2),
                np.mean(thresh < 1.25**3),
            ]
        )
    return dict(zip(DEPTH_METRIC_KEYS, np.mean(rows, axis=0), strict=True))


def ref_disp(pred, gt, max_disp=192.0):
    pred = np.asarray(pred, dtype=np.float64).reshape(len(gt), *np.shape(pred)[-2:])
    gt = np.asarray(gt, dtype=np.float64).reshape(len(gt), *np.shape(gt)[-2:])
    rows = []
    for p_img, g_img in zip(pred, gt, strict=True):
        if p_img.shape != g_img.shape:
            p_img = np_bilinear(p_img, *g_img.shape) * (g_img.shape[1] / p_img.shape[1])
        valid = (g_img > 0) & (g_img < max_disp)
        if not valid.any():
            continue
        e = np.abs(p_img[valid] - g_img[valid])
        g = g_img[valid]
        rows.append(
            [e.mean(), np.mean((e > 3) & (e / np.abs(g) > 0.05)), (e > 1).mean(), (e > 2).mean(), (e > 3).mean()]
        )
    return dict(zip(DISPARITY_METRIC_KEYS, np.mean(rows, axis=0), strict=True))


def assert_close(got: dict, want: dict, rtol: float = 1e-10, atol: float = 1e-12) -> None:
    assert set(got) == set(want)
    for k in want:
        assert isinstance(got[k], float), k
        assert math.isclose(got[k], want[k], rel_tol=rtol, abs_tol=atol), (k, got[k], want[k])


def make_depth(b=3, h=12, w=20, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    gt = torch.rand(b, 1, h, w, generator=g, dtype=torch.float64) * 90.0  # some above max_depth
    gt[torch.rand(b, 1, h, w, generator=g) < 0.3] = 0.0  # missing measurements
    noise = torch.exp(0.3 * torch.randn(b, 1, h, w, generator=g, dtype=torch.float64))
    pred = gt.clamp_min(1.0) * noise
    pred[0, 0, 0, :3] = torch.tensor([0.0, -5.0, 500.0], dtype=torch.float64)  # exercised by the clamp
    return pred.to(dtype), gt.to(dtype)


# ----------------------------------------------------------------------------------------------------------------------
# depth
# ----------------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("median_scaling", [False, True])
@pytest.mark.parametrize("three_dim", [False, True])
def test_depth_metrics_match_reference(median_scaling: bool, three_dim: bool) -> None:
    pred, gt = make_depth()
    if median_scaling:
        pred = pred * 3.7  # a scale error the median scaling removes
    if three_dim:
        pred, gt = pred[:, 0], gt[:, 0]
    got = depth_metrics(pred, gt, median_scaling=median_scaling)
    assert_close(got, ref_depth(pred.numpy(), gt.numpy(), median_scaling=median_scaling))


def test_depth_metrics_known_values() -> None:
    gt = torch.full((2, 1, 3, 4), 10.0)
    m = depth_metrics(gt * 1.1, gt)
    assert math.isclose(m["abs_rel"], 0.1, rel_tol=1e-12)
    assert math.isclose(m["sq_rel"], 0.1, rel_tol=1e-12)  # (1)^2 / 10
    assert math.isclose(m["rmse"], 1.0, rel_tol=1e-12)
    assert math.isclose(m["rmse_log"], math.log(1.1), rel_tol=1e-6)
    assert m["delta1"] == m["delta2"] == m["delta3"] == 1.0
    m = depth_metrics(gt * 2.0, gt)  # ratio 2 is above 1.25 and 1.5625 and 1.953
    assert m["delta1"] == m["delta2"] == m["delta3"] == 0.0
    m = depth_metrics(gt * 2.0, gt, median_scaling=True)
    assert m["abs_rel"] == 0.0 and m["rmse"] == 0.0 and m["delta1"] == 1.0


def test_median_is_exact_median_and_applied_before_clamp() -> None:
    gt = torch.tensor([[[[2.0, 4.0, 0.0]]]])
    pred = torch.tensor([[[[1.0, 1.0, 7.0]]]])
    # median(gt) = 3 (mean of the middle two), median(pred) = 1 -> p = 3, 3
    m = depth_metrics(pred, gt, median_scaling=True)
    assert math.isclose(m["abs_rel"], (1 / 2 + 1 / 4) / 2, rel_tol=1e-12)
    # scale before clamp: 0.5e-3 * 1e4 = 5 is a perfect prediction; clamping first would give 1e-3 * 1e4 = 10
    gt = torch.tensor([[[[5.0, 5.0]]]])
    m = depth_metrics(torch.full_like(gt, 0.5e-3), gt, median_scaling=True)
    assert m["abs_rel"] == pytest.approx(0.0, abs=1e-12)


def test_prediction_is_clamped() -> None:
    gt = torch.tensor([[[[10.0, 20.0]]]])
    m = depth_metrics(torch.tensor([[[[0.0, 1e6]]]]), gt)
    assert math.isclose(m["abs_rel"], ((10 - 1e-3) / 10 + (80 - 20) / 20) / 2, rel_tol=1e-12)


def test_invalid_pixels_are_ignored() -> None:
    pred, gt = make_depth(seed=1)
    invalid = ~((gt > 1e-3) & (gt < 80.0))
    changed = pred.clone()
    changed[invalid] = 1234.5
    assert depth_metrics(pred, gt) == depth_metrics(changed, gt)
    # a custom range: only 10 < gt < 50 counts
    assert_close(
        depth_metrics(pred, gt, min_depth=10.0, max_depth=50.0),
        ref_depth(pred.numpy(), gt.numpy(), min_depth=10.0, max_depth=50.0),
    )


def test_prediction_is_upsampled_bilinearly() -> None:
    _, gt = make_depth(b=2, h=12, w=20, seed=2)
    low = torch.rand(2, 1, 6, 10, generator=torch.Generator().manual_seed(3), dtype=torch.float64) * 60 + 1
    assert_close(depth_metrics(low, gt), ref_depth(low.numpy(), gt.numpy()))
    # a constant low-resolution map is the same as the constant at full resolution
    assert depth_metrics(torch.full((2, 1, 3, 5), 7.0), gt) == depth_metrics(torch.full((2, 1, 12, 20), 7.0), gt)


def test_float32_inputs_are_computed_in_float64() -> None:
    pred, gt = make_depth(dtype=torch.float32)
    assert depth_metrics(pred, gt) == depth_metrics(pred.double(), gt.double())
    assert_close(depth_metrics(pred, gt), ref_depth(pred.double().numpy(), gt.double().numpy()))


def test_image_without_valid_pixels_is_skipped() -> None:
    pred, gt = make_depth(b=3, seed=4)
    gt[1] = 0.0
    assert depth_metrics(pred, gt) == depth_metrics(pred[[0, 2]], gt[[0, 2]])
    acc = DepthMetricAccumulator()
    acc.update(pred, gt)
    assert acc.num_images == 2 and acc.num_skipped == 1
    with pytest.raises(ValueError, match="no image in the batch has a valid"):
        depth_metrics(pred, torch.zeros_like(gt))


def test_median_scaling_rejects_non_positive_median() -> None:
    gt = torch.full((1, 1, 2, 2), 5.0)
    with pytest.raises(ValueError, match="positive median"):
        depth_metrics(torch.zeros_like(gt), gt, median_scaling=True)


# ----------------------------------------------------------------------------------------------------------------------
# disparity
# ----------------------------------------------------------------------------------------------------------------------
def make_disp(b=3, h=8, w=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    gt = torch.rand(b, 1, h, w, generator=g, dtype=torch.float64) * 220.0  # some above max_disp
    gt[torch.rand(b, 1, h, w, generator=g) < 0.3] = 0.0
    pred = gt + 4.0 * torch.randn(b, 1, h, w, generator=g, dtype=torch.float64)
    return pred, gt


def test_disparity_metrics_match_reference() -> None:
    pred, gt = make_disp()
    assert_close(disparity_metrics(pred, gt), ref_disp(pred.numpy(), gt.numpy()))
    assert_close(disparity_metrics(pred[:, 0], gt[:, 0], max_disp=100.0), ref_disp(pred.numpy(), gt.numpy(), 100.0))


def test_disparity_known_values_and_upsampling_scales_values() -> None:
    gt = torch.full((1, 1, 4, 8), 40.0)
    m = disparity_metrics(gt + 2.5, gt)
    assert m == {"epe": 2.5, "d1": 0.0, "bad1": 1.0, "bad2": 1.0, "bad3": 0.0}
    with pytest.raises(ValueError, match="no image"):  # gt == max_disp is not valid
        disparity_metrics(gt + 2.5, gt, max_disp=40.0)
    # D1 needs both > 3 px and > 5 %: 4 px on 100 is 4 %, on 50 it is 8 %
    gt = torch.tensor([[[[100.0, 50.0]]]])
    assert disparity_metrics(gt + 4.0, gt)["d1"] == 0.5
    # a half-width prediction of disparity 10 is disparity 20 at full width
    gt = torch.full((1, 1, 4, 8), 20.0)
    assert disparity_metrics(torch.full((1, 1, 2, 4), 10.0), gt)["epe"] == 0.0
    low, gt = torch.rand(2, 1, 4, 8, dtype=torch.float64) * 90, make_disp(b=2)[1]
    assert_close(disparity_metrics(low, gt), ref_disp(low.numpy(), gt.numpy()))


# ----------------------------------------------------------------------------------------------------------------------
# accumulators
# ----------------------------------------------------------------------------------------------------------------------
def test_accumulator_averages_over_images_not_batches() -> None:
    pred, gt = make_depth(b=4, seed=5)
    acc = DepthMetricAccumulator(median_scaling=True)
    acc.update(pred[:1], gt[:1])  # uneven batches: the mean of batch means would differ
    acc.update(pred[1:], gt[1:])
    assert acc.num_images == 4
    assert_close(acc.compute(), depth_metrics(pred, gt, median_scaling=True))
    batch_means = [
        depth_metrics(p, g, median_scaling=True)["abs_rel"] for p, g in ((pred[:1], gt[:1]), (pred[1:], gt[1:]))
    ]
    assert not math.isclose(acc.compute()["abs_rel"], float(np.mean(batch_means)), rel_tol=1e-3)
    acc.reset()
    with pytest.raises(RuntimeError, match="no image"):
        acc.compute()


def test_disparity_accumulator_and_generic_form() -> None:
    pred, gt = make_disp(b=3, seed=6)
    acc = DisparityMetricAccumulator(max_disp=150.0)
    generic = MetricAccumulator("disparity", max_disp=150.0)
    for i in range(3):
        acc.update(pred[i : i + 1], gt[i : i + 1])
        generic.update(pred[i : i + 1], gt[i : i + 1])
    assert_close(acc.compute(), ref_disp(pred.numpy(), gt.numpy(), 150.0))
    assert acc.compute() == generic.compute()


def test_sync_without_process_group_is_a_no_op() -> None:
    pred, gt = make_depth(seed=7)
    acc = DepthMetricAccumulator()
    acc.update(pred, gt)
    before = acc.compute()
    assert acc.sync() is acc
    assert acc.compute() == before


def _sync_worker(rank: int, world: int, init_file: str, out_dir: str) -> None:
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    try:
        pred, gt = make_depth(b=4, seed=10)
        dpred, dgt = make_disp(b=4, seed=11)
        # rank 0 gets one image, rank 1 three (one of them without a valid pixel)
        sl = slice(0, 1) if rank == 0 else slice(1, 4)
        gt[2] = 0.0
        acc = DepthMetricAccumulator()
        acc.update(pred[sl], gt[sl])
        dacc = MetricAccumulator("disparity")
        dacc.update(dpred[sl], dgt[sl])
        acc.sync()
        acc.sync()  # idempotent
        dacc.sync()
        result = {"depth": acc.compute(), "disp": dacc.compute(), "n": acc.num_images, "skipped": acc.num_skipped}
        torch.save(result, os.path.join(out_dir, f"rank{rank}.pt"))
    finally:
        dist.destroy_process_group()


@pytest.mark.slow  # two spawned gloo processes
def test_sync_all_reduces_over_two_gloo_processes(tmp_path) -> None:
    mp.spawn(_sync_worker, args=(2, str(tmp_path / "init"), str(tmp_path)), nprocs=2, join=True)
    pred, gt = make_depth(b=4, seed=10)
    dpred, dgt = make_disp(b=4, seed=11)
    gt[2] = 0.0
    for rank in range(2):
        result = torch.load(tmp_path / f"rank{rank}.pt")
        assert result["n"] == 3 and result["skipped"] == 1
        assert_close(result["depth"], depth_metrics(pred, gt))
        assert_close(result["disp"], disparity_metrics(dpred, dgt))


# ----------------------------------------------------------------------------------------------------------------------
# errors
# ----------------------------------------------------------------------------------------------------------------------
def test_errors_name_expected_and_received() -> None:
    gt = torch.ones(2, 1, 4, 4)
    with pytest.raises(ValueError, match=r"floating-point.*torch.int64"):
        depth_metrics(torch.ones(2, 1, 4, 4, dtype=torch.long), gt)
    with pytest.raises(ValueError, match=r"floating-point"):
        depth_metrics(gt, torch.ones(2, 1, 4, 4, dtype=torch.int32))
    with pytest.raises(ValueError, match=r"\(B, 1, H, W\) or \(B, H, W\), got \(2, 3, 4, 4\)"):
        depth_metrics(torch.ones(2, 3, 4, 4), gt)
    with pytest.raises(ValueError, match=r"same batch size.*\(3, 1, 4, 4\).*\(2, 1, 4, 4\)"):
        depth_metrics(torch.ones(3, 1, 4, 4), gt)
    with pytest.raises(ValueError, match=r"got \(4, 4\)"):
        disparity_metrics(torch.ones(4, 4), gt)
    with pytest.raises(TypeError, match="torch.Tensor"):
        depth_metrics(np.ones((2, 1, 4, 4)), gt)
    with pytest.raises(ValueError, match="min_depth"):
        depth_metrics(gt, gt, min_depth=5.0, max_depth=1.0)
    with pytest.raises(ValueError, match="max_disp"):
        disparity_metrics(gt, gt, max_disp=0.0)
    with pytest.raises(ValueError, match="kind must be one of"):
        MetricAccumulator("normals")
    with pytest.raises(ValueError, match=r"unknown option.*max_disp"):
        MetricAccumulator("depth", max_disp=10.0)


# ----------------------------------------------------------------------------------------------------------------------
# no silent wrong results (issue 11)
# ----------------------------------------------------------------------------------------------------------------------
def test_nan_predictions_propagate_to_every_metric() -> None:
    """Before: D1 and bad1-3 counted NaN pixels as correct (0.0) while EPE was NaN; delta counted them as wrong."""
    gt = torch.full((2, 1, 4, 4), 20.0)
    pred = gt + 0.5
    pred[0, 0, 1, 2] = math.nan
    disp = disparity_metrics(pred[:1], gt[:1])
    assert all(math.isnan(disp[k]) for k in DISPARITY_METRIC_KEYS), disp
    depth = depth_metrics(pred[:1], gt[:1])
    assert all(math.isnan(depth[k]) for k in DEPTH_METRIC_KEYS), depth
    # the accumulators: the NaN image makes the average NaN; a NaN-free batch stays finite
    acc = DisparityMetricAccumulator()
    acc.update(pred, gt)
    assert math.isnan(acc.compute()["d1"])
    assert disparity_metrics(pred[1:], gt[1:])["bad1"] == 0.0


def test_accumulator_options_fail_at_construction() -> None:
    """Before: DepthMetricAccumulator(min_depth=-1) was accepted and failed at the first update()."""
    for kwargs, message in (
        ({"min_depth": -1.0}, "min_depth"),
        ({"min_depth": 0.0}, "min_depth must be > 0"),
        ({"min_depth": 5.0, "max_depth": 1.0}, "min_depth < max_depth"),
        ({"max_depth": math.inf}, "max_depth must be a finite number"),
        ({"median_scaling": "yes"}, "median_scaling must be True or False"),
    ):
        with pytest.raises(ValueError, match=message):
            DepthMetricAccumulator(**kwargs)
    with pytest.raises(ValueError, match="max_disp must be a positive finite number"):
        DisparityMetricAccumulator(max_disp=-1.0)
    with pytest.raises(ValueError, match="max_disp must be a positive finite number"):
        MetricAccumulator("disparity", max_disp=math.inf)
