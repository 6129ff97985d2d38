"""benchmarks/proxy_study.py on a tiny configuration: 2 conditions (+ one data fraction), 1 seed, 2 steps a run,
32 x 64 images, a tiny teacher file (no real teacher is pretrained)."""

from __future__ import annotations

import json

import pytest
import torch

import proxy_study
from rgbhs.synthetic import teacher as pretraining

TINY_FRAMES = {"train": 4, "val": 3, "test_day": 10, "test_night": 10, "test_rainy": 10}


def _reference_cka(x: torch.Tensor, y: torch.Tensor) -> float:
    """HSIC form with the centering matrix, float64: HSIC(K, L) / sqrt(HSIC(K, K) HSIC(L, L)), K = X X^T."""
    n = x.shape[0]
    h = torch.eye(n, dtype=torch.float64) - 1.0 / n
    k, l_ = x.double() @ x.double().T, y.double() @ y.double().T

    def hsic(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return torch.trace(a @ h @ b @ h)

    return float(hsic(k, l_) / torch.sqrt(hsic(k, k) * hsic(l_, l_)))


def test_linear_cka_matches_the_hsic_reference() -> None:
    g = torch.Generator().manual_seed(0)
    x, y = torch.randn(50, 6, generator=g), torch.randn(50, 9, generator=g)
    assert proxy_study.linear_cka(x, y) == pytest.approx(_reference_cka(x, y), rel=1e-9)
    assert proxy_study.linear_cka(x, x + 5.0) == pytest.approx(1.0)  # invariant to a shift
    assert proxy_study.linear_cka(x, y) < 0.5
    with pytest.raises(ValueError, match="same n"):
        proxy_study.linear_cka(x, y[:10])


@pytest.fixture(scope="module")
def tiny_study(tmp_path_factory: pytest.TempPathFactory, one_thread: None) -> dict:
    base = tmp_path_factory.mktemp("study")
    teacher = base / "teacher.pt"
    config = pretraining.TeacherConfig(img_size=(32, 64), num_images=8, epochs=1, batch_size=4, eval_images=2)
    pretraining.pretrain_teacher(config, teacher, log=lambda *a: None)
    out = base / "out"
    argv = ["--out", str(out), "--steps", "2", "--seeds", "0", "--conditions", "B,F", "--fractions", "0.5",
            "--img-size", "32", "64", "--frames", json.dumps(TINY_FRAMES), "--teacher", str(teacher)]  # fmt: skip
    assert proxy_study.main(argv) == 0
    return {"out": out, "argv": argv, "data": json.loads((out / "results.json").read_text())}


@pytest.mark.slow  # reads the study's smoke run (tiny_study: a teacher and 4 training runs)
def test_study_writes_every_run_the_tables_and_the_figure(tiny_study: dict) -> None:
    data, out = tiny_study["data"], tiny_study["out"]
    assert sorted(data["runs"]) == ["B@0.5/seed0", "B@1/seed0", "F@0.5/seed0", "F@1/seed0"]
    for run in data["runs"].values():
        assert run["steps"] == 2 and set(run["metrics"]) == {"test_day", "test_night", "test_rainy", "avg"}
        assert 0 < run["metrics"]["avg"]["abs_rel"] < 10
        assert len(run["alignment_after"]["test_night"]["cka"]) == 4  # one per student block
    full, half = data["runs"]["B@1/seed0"], data["runs"]["B@0.5/seed0"]
    assert half["train_images"] == full["train_images"] // 2
    # Only the distilled runs measure the gradients of the alignment term (per block, at the probe steps).
    f = data["runs"]["F@1/seed0"]
    assert set(f["grad_norms"]) == {"0", "1"} and all(v > 0 for v in f["grad_norms"]["0"]["align"])
    assert data["runs"]["B@1/seed0"]["grad_norms"] == {}
    assert set(data["init"]["0"]) == {"random", "teacher"}
    tables = (out / "tables.md").read_text()
    assert "| F - B | 1 |" in tables and "F - B at 0.5 of the images" in tables
    png = (out / "absrel.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000


@pytest.mark.slow  # reads the study's smoke run (tiny_study: a teacher and 4 training runs)
def test_study_is_resumable(tiny_study: dict, monkeypatch) -> None:
    def no_training(*a, **k):
        raise AssertionError("a run already in results.json was trained again")

    monkeypatch.setattr(proxy_study, "train_one", no_training)
    assert proxy_study.main(tiny_study["argv"]) == 0
    again = json.loads((tiny_study["out"] / "results.json").read_text())
    assert again["runs"] == tiny_study["data"]["runs"]


@pytest.mark.slow  # reads the study's smoke run (tiny_study: a teacher and 4 training runs)
def test_study_refuses_another_protocol_and_unknown_conditions(tiny_study: dict) -> None:
    argv = [a if a != "2" else "3" for a in tiny_study["argv"]]  # --steps 3: another protocol, same folder
    with pytest.raises(ValueError, match="another protocol"):
        proxy_study.main(argv)
    with pytest.raises(ValueError, match="unknown"):
        proxy_study.main(["--out", str(tiny_study["out"]), "--conditions", "B,Z"])
