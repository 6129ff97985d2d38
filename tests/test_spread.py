"""rgbhs.spread: the main job's difference printed beside the measured seed spread, and when that spread applies."""

from __future__ import annotations

import statistics

import pytest

from rgbhs import cli, spread

MEASURED = {"per_seed": [-0.0040, -0.0065, -0.0020], "seeds": [0, 1, 2], "source": "docs/alignment_study.md"}


def _resolve(*argv: str):
    return cli.resolve_args(cli.build_parser().parse_args(["--synthetic", *argv]))


def test_within_and_outside_the_spread() -> None:
    std = statistics.stdev(MEASURED["per_seed"])  # 0.00225
    inside = spread.spread_sentence(+0.002, MEASURED)
    assert "RGB-HS - no teacher): +0.0020" in inside
    assert f"mean -0.0042, std {std:.4f} (seed 0: -0.0040, 1: -0.0065, 2: -0.0020)" in inside
    assert "the teacher helped on every seed" in inside  # |mean| > std, all negative: the first study's rule
    assert "within the seed spread (|+0.0020| <= 2 x 0.0023 = 0.0045): one run cannot tell" in inside
    outside = spread.spread_sentence(-0.010, MEASURED)
    assert "outside the seed spread (|-0.0100| > 2 x 0.0023 = 0.0045): larger than seed noise" in outside
    mixed = {**MEASURED, "per_seed": [-0.004, +0.003, -0.001]}
    text = spread.spread_sentence(+0.020, mixed)
    assert "not distinguishable from zero" in text and "unusual for this configuration" in text


def test_no_spread_for_another_configuration() -> None:
    text = spread.spread_sentence(-0.003, MEASURED, differences=["--lr"])
    assert "No seed spread is known for this configuration (it differs in --lr)" in text
    assert "none was measured for it" in spread.spread_sentence(-0.003, None)


def test_configuration_differences_ignore_paths_logging_and_the_seed(tmp_path) -> None:
    reference = _resolve()
    same = _resolve("--seed", "4", "--output-dir", str(tmp_path), "--workers", "1", "--num-vis", "0")
    assert spread.configuration_differences(same, reference) == []
    assert spread.configuration_differences(_resolve("--lr", "1e-3", "--epochs", "3"), reference) == [
        "--epochs",
        "--lr",
    ]
    assert "--mode" in spread.configuration_differences(_resolve("--mode", "stereo"), reference)
    weights = tmp_path / "w.pt"
    weights.write_bytes(b"")
    assert spread.configuration_differences(_resolve("--teacher-weights", str(weights)), reference) == [
        "--teacher-weights"
    ]


@pytest.mark.parametrize("fraction", sorted(spread.MEASURED_SPREAD))
def test_every_measured_spread_has_three_seeds_and_a_source(fraction: float) -> None:
    measured = spread.MEASURED_SPREAD[fraction]
    assert len(measured["per_seed"]) == len(measured["seeds"]) >= 3 and "alignment_study" in measured["source"]
