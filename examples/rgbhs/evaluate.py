"""Evaluation under the MS^2 protocol: metrics of a model on a split (all ranks' shards), the three test sets
and their average, and the mean-depth baseline."""

from __future__ import annotations

import argparse
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset

from rgbhs.build import autocast
from rgbhs.config import TEST_SPLITS
from rgbhs.data.loader import device_batch, make_dataset, make_loader
from rgbhs.log import progress
from rgbhs.models.stereo import depth_to_disparity
from rgbhs.runtime import Runtime
from rgbhs.visuals import VisualRGB, can_draw, save_visual
from thermo_distill.metrics import MetricAccumulator

METRIC_MAX_DISP = 192.0  # the MSCRF stereo test: disparity metrics over 0 < gt < 192


@torch.no_grad()
def evaluate(
    model: nn.Module,
    loader: DataLoader,
    args: argparse.Namespace,
    rt: Runtime,
    *,
    baseline_depth: float | None = None,
    desc: str = "eval",
    vis_prefix: Path | None = None,
) -> dict[str, Any]:
    """Metrics of ``model`` on a loader (all ranks' shards), and of the constant ``baseline_depth`` predictor.

    Returns ``{"metrics": {...}, "baseline": {...} or None, "images": n}``; stereo metrics hold the seven depth
    keys (depth from the stereo disparity) and the disparity keys.
    """
    model.eval()
    stereo = args.mode == "stereo"
    depth_acc = MetricAccumulator("depth", median_scaling=bool(args.median_scaling))
    disp_acc = MetricAccumulator("disparity", max_disp=METRIC_MAX_DISP) if stereo else None
    base_acc = MetricAccumulator("depth", median_scaling=bool(args.median_scaling))
    saved = 0
    if vis_prefix is not None and rt.main and args.num_vis > 0 and not can_draw():
        vis_prefix = None  # pictures need matplotlib (the examples extra); can_draw said so once
    rgb_source = VisualRGB(loader.dataset) if vis_prefix is not None and rt.main and args.num_vis > 0 else None
    for batch in progress(loader, rt, desc):
        batch = device_batch(batch, args, rt.device)
        gt = batch["depth"]
        with autocast(args, rt.device):
            if stereo:
                out = model(batch["thermal"], batch["thermal_right"], batch["baseline"], batch["fx"], with_mono=False)
                pred = out["depth"].float()
            else:
                pred = model(batch["thermal"]).float()
        depth_acc.update(pred, gt)
        if disp_acc is not None:
            disp_acc.update(out["disparity"].float(), depth_to_disparity(gt, batch["baseline"], batch["fx"]))
        if baseline_depth is not None:
            base_acc.update(torch.full_like(gt, float(baseline_depth)), gt)
        if vis_prefix is not None and rt.main and saved < args.num_vis:
            for i in range(min(args.num_vis - saved, pred.shape[0])):
                save_visual(
                    vis_prefix.with_name(f"{vis_prefix.name}_{saved:02d}.png"),
                    batch,
                    pred,
                    i,
                    split=desc,
                    rgb_source=rgb_source,
                )
                saved += 1
    metrics = depth_acc.sync().compute()
    if disp_acc is not None:
        metrics.update(disp_acc.sync().compute())
    baseline = base_acc.sync().compute() if baseline_depth is not None else None
    return {"metrics": metrics, "baseline": baseline, "images": depth_acc.num_images}


def evaluate_tests(
    model: nn.Module, args: argparse.Namespace, rt: Runtime, root: Path, baseline_depth: float | None, vis_dir: Path
) -> tuple[dict[str, dict[str, float]], dict[str, dict[str, float]] | None]:
    """metrics.json content (test_day, test_night, test_rainy, avg = unweighted mean of the three) and baseline."""
    results, baselines = {}, {}
    for split, _ in TEST_SPLITS:
        loader = make_loader(make_dataset(args, root, split, train=False, with_rgb=False), args, rt, train=False)
        res = evaluate(model, loader, args, rt, baseline_depth=baseline_depth, desc=split, vis_prefix=vis_dir / split)
        results[split], baselines[split] = res["metrics"], res["baseline"]
    results["avg"] = _average_rows([results[s] for s, _ in TEST_SPLITS])
    if baseline_depth is None:
        return results, None
    baselines["avg"] = _average_rows([baselines[s] for s, _ in TEST_SPLITS])
    return results, baselines


def _average_rows(rows: Sequence[Mapping[str, float]]) -> dict[str, float]:
    return {k: float(sum(r[k] for r in rows) / len(rows)) for k in rows[0]}


def check_has_ground_truth(dataset: Dataset, split: str) -> None:
    """Fail at start when no sample of ``split`` has a valid ground-truth pixel (validation would fail after the
    first epoch). Reads samples until the first valid one: one sample on a real split."""
    for index in range(len(dataset)):
        depth = dataset[index]["depth"]
        if bool((torch.as_tensor(depth) > 1e-3).any()):
            return
    root = getattr(dataset, "root", "")
    raise ValueError(
        f"the {split} split ({len(dataset)} samples{f' under {root}' if root else ''}) has no valid ground-truth "
        "pixel (depth > 1e-3 m): check --depth-folder and the split file"
    )


def check_finite_metrics(values: Mapping[str, float], what: str) -> None:
    bad = {k: v for k, v in values.items() if not math.isfinite(v)}
    if bad:
        raise FloatingPointError(f"{what} are not finite: {bad} (the model predicts NaN/Inf)")
