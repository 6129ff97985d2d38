"""The printed tables: the paper's Table 1 layout, and two runs side by side with their difference."""

from __future__ import annotations

import argparse
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from rgbhs.config import TEST_SPLITS
from rgbhs.runtime import Runtime

_COLUMNS = (
    ("abs_rel", "AbsRel"),
    ("sq_rel", "SqRel"),
    ("rmse", "RMSE"),
    ("rmse_log", "RMSElog"),
    ("delta1", "d<1.25"),
    ("delta2", "d<1.25^2"),
    ("delta3", "d<1.25^3"),
)


_DISP_COLUMNS = (("epe", "EPE"), ("d1", "D1"), ("bad1", ">1px"), ("bad2", ">2px"), ("bad3", ">3px"))


def format_table(results: Mapping[str, Mapping[str, float]], title: str) -> str:
    """The paper's Table 1 layout: Day / Night / Rain / Avg rows; the disparity columns when present.

    Example:
        >>> row = dict(abs_rel=0.1, sq_rel=0.5, rmse=3.5, rmse_log=0.13, delta1=0.9, delta2=0.98, delta3=0.99)
        >>> print(format_table({"test_day": row, "test_night": row, "test_rainy": row, "avg": row}, "RGB-HS (Mono)"))
        RGB-HS (Mono)
        TestSet   AbsRel   SqRel    RMSE RMSElog  d<1.25 d<1.25^2 d<1.25^3
        Day        0.100   0.500   3.500   0.130   0.900    0.980    0.990
        Night      0.100   0.500   3.500   0.130   0.900    0.980    0.990
        Rain       0.100   0.500   3.500   0.130   0.900    0.980    0.990
        ------------------------------------------------------------------
        Avg        0.100   0.500   3.500   0.130   0.900    0.980    0.990
    """
    columns = list(_COLUMNS)
    if all(k in results["avg"] for k, _ in _DISP_COLUMNS):
        columns += list(_DISP_COLUMNS)
    widths = [max(7, len(label)) for _, label in columns]
    header = f"{'TestSet':<8}" + "".join(f" {label:>{w}}" for (_, label), w in zip(columns, widths, strict=True))
    lines = [title, header]
    rows = [*TEST_SPLITS, ("avg", "Avg")]
    for split, name in rows:
        if split == "avg":
            lines.append("-" * len(header))
        values = results[split]
        lines.append(f"{name:<8}" + "".join(f" {values[k]:>{w}.3f}" for (k, _), w in zip(columns, widths, strict=True)))
    return "\n".join(lines)


def format_comparison(
    ours: Mapping[str, Mapping[str, float]], base: Mapping[str, Mapping[str, float]], name: str, base_name: str
) -> str:
    """Two runs side by side per test set (AbsRel, RMSE, d<1.25) and their difference (ours - base).

    Example:
        >>> a = {s: dict(abs_rel=0.10, rmse=3.0, delta1=0.90) for s in ("test_day", "test_night", "test_rainy", "avg")}
        >>> b = {s: dict(abs_rel=0.12, rmse=3.5, delta1=0.88) for s in a}
        >>> print(format_comparison(a, b, "RGB-HS", "MSCRF").splitlines()[3])
        Day        0.100   3.000  0.900 |   0.120   3.500  0.880 |  -0.020  -0.500 +0.020
    """
    cols = (("abs_rel", "AbsRel", 7), ("rmse", "RMSE", 7), ("delta1", "d<1.25", 6))
    block = " ".join(f"{label:>{w}}" for _, label, w in cols)
    lines = [
        f"{name} vs {base_name} (difference = first - second; lower AbsRel/RMSE and higher d<1.25 are better)",
        f"{'':<8} {name[:22]:<22} | {base_name[:22]:<22} | difference",
        f"{'TestSet':<8} {block} | {block} | {block}",
    ]
    for split, label in [*TEST_SPLITS, ("avg", "Avg")]:
        a, b = ours[split], base[split]
        left = " ".join(f"{a[k]:>{w}.3f}" for k, _, w in cols)
        right = " ".join(f"{b[k]:>{w}.3f}" for k, _, w in cols)
        diff = " ".join(f"{a[k] - b[k]:>+{w}.3f}" for k, _, w in cols)
        lines.append(f"{label:<8} {left} | {right} | {diff}")
    return "\n".join(lines)


def report_results(
    args: argparse.Namespace,
    rt: Runtime,
    results: Mapping[str, Any],
    baselines: Mapping[str, Any] | None,
    mean_depth: float | None,
    output_dir: Path,
) -> None:
    if not rt.main:
        return
    metrics_path = output_dir / getattr(args, "metrics_file", "metrics.json")
    metrics_path.write_text(json.dumps(results, indent=1, allow_nan=False))
    method = "MSCRF" if args.no_distill else "RGB-HS"
    scaling = "median scaling" if args.median_scaling else "metric depth, no median scaling"
    title = f"{method} ({args.mode.capitalize()}) on {'synthetic ' if args.synthetic else ''}MS^2 test sets ({scaling})"
    print("\n" + format_table(results, title), flush=True)
    if baselines is not None:
        print(
            "\n"
            + format_table(
                baselines, f"Mean-depth baseline: predict the training mean depth {mean_depth:.2f} m everywhere"
            ),
            flush=True,
        )
        ours, base = results["avg"]["abs_rel"], baselines["avg"]["abs_rel"]
        verdict = f"{base / ours:.1f}x lower" if ours < base else "NOT below it"
        print(f"\navg test AbsRel {ours:.3f} vs {base:.3f} for the mean-depth predictor ({verdict})", flush=True)
    print(f"wrote {metrics_path}", flush=True)
