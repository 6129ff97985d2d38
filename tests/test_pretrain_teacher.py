"""examples/pretrain_teacher.py and the teacher cache of ``train_ms2.py --synthetic``, on tiny configurations.

No test pretrains the real teacher: the teacher runs here are 8-image, 1-epoch ones at 32 x 64, and the
``--synthetic`` runs find a teacher file already in the cache (or a recording stand-in for the pretraining).
"""

from __future__ import annotations

import contextlib
import importlib
import io
import json
from pathlib import Path

import pytest
import torch

from rgbhs import cli
from rgbhs import run as train_ms2
from rgbhs.models.config import build_encoder
from rgbhs.synthetic import prepare
from rgbhs.synthetic import teacher as pretraining
from rgbhs.synthetic.scene import SPLIT_CONDITIONS
from thermo_distill.weights import load_encoder_weights

TINY_KW = {"embed_dim": 32, "depth": 4, "num_heads": 2}
TINY = dict(encoder_kwargs=TINY_KW, img_size=(32, 64), num_images=8, epochs=1, batch_size=4, eval_images=2)
TINY_FRAMES = {"train": 4, "val": 3, "test_day": 10, "test_night": 10, "test_rainy": 10}


def run(argv: list[str]) -> str:
    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        assert train_ms2.main(argv) == 0
    return buffer.getvalue()


@pytest.fixture(scope="module")
def tiny_teacher(tmp_path_factory: pytest.TempPathFactory, one_thread: None) -> dict:
    path = tmp_path_factory.mktemp("teacher") / "teacher.pt"
    result = pretraining.pretrain_teacher(pretraining.TeacherConfig(**TINY), path, log=lambda *a: None)
    return {"path": path, "result": result}


def test_teacher_file_is_the_whole_encoder_state_dict(tiny_teacher: dict) -> None:
    state = torch.load(tiny_teacher["path"], map_location="cpu", weights_only=True)
    fresh = build_encoder("vit_small_patch16_dinov3", img_size=(32, 64), **TINY_KW)
    assert sorted(state) == sorted(fresh.state_dict())  # every key, nothing dropped, nothing extra
    report = load_encoder_weights(fresh, tiny_teacher["path"])
    assert report.missing_keys == [] and report.unexpected_keys == []
    for key, value in fresh.state_dict().items():
        assert torch.equal(value, state[key]), key
    strict = build_encoder("vit_small_patch16_dinov3", img_size=(32, 64), **TINY_KW)
    strict.load_state_dict(state, strict=True)  # what a strict loader does


def test_teacher_sidecar_reports_quality_per_condition(tiny_teacher: dict) -> None:
    side = json.loads(tiny_teacher["path"].with_suffix(".json").read_text())
    assert side == json.loads(json.dumps(tiny_teacher["result"]))
    assert side["config"] == pretraining.TeacherConfig(**TINY).to_dict()
    for condition in ("day", "night", "rain"):
        q = side["quality"][condition]
        assert 0 < q["abs_rel"] < 10 and q["rmse"] > 0 and 0 <= q["delta1"] <= 1


def test_teacher_is_seeded(tiny_teacher: dict, tmp_path: Path) -> None:
    again = tmp_path / "again.pt"
    torch.manual_seed(123)
    before = torch.get_rng_state()
    pretraining.pretrain_teacher(pretraining.TeacherConfig(**TINY), again, log=lambda *a: None)
    # The caller's RNG is untouched: a --synthetic run that pretrains first initializes its student (and the
    # no-teacher comparison) exactly as a run that finds the teacher cached.
    assert torch.equal(torch.get_rng_state(), before)
    a = torch.load(tiny_teacher["path"], weights_only=True)
    b = torch.load(again, weights_only=True)
    assert all(torch.equal(a[k], b[k]) for k in a)
    other = tmp_path / "other.pt"
    pretraining.pretrain_teacher(pretraining.TeacherConfig(**TINY, seed=7), other, log=lambda *a: None)
    c = torch.load(other, weights_only=True)
    assert not all(torch.equal(a[k], c[k]) for k in a)


def test_corpus_mix_and_scenes_differ_from_the_thermal_splits() -> None:
    config = pretraining.TeacherConfig(img_size=(32, 64))
    rgb, depth, conditions = pretraining.render_corpus(config, 60, 1)
    assert rgb.shape == (60, 3, 32, 64) and depth.shape == (60, 1, 32, 64)
    assert conditions.count("day") > conditions.count("night") and conditions.count("day") > conditions.count("rain")
    assert (depth > 0).any() and depth.max() <= 80
    # Mostly day, as photographs: the thermal train split is half day (4 of 8 sequences).
    assert SPLIT_CONDITIONS["train"].count("day") / 8 < conditions.count("day") / 60


def test_config_key_and_errors() -> None:
    base = pretraining.TeacherConfig()
    assert base.key() == pretraining.TeacherConfig().key()
    assert base.key() != pretraining.TeacherConfig(num_images=100).key()
    assert pretraining.TeacherConfig.from_dict(base.to_dict()) == base
    with pytest.raises(ValueError, match="multiples of 16"):
        pretraining.TeacherConfig(img_size=(30, 64))
    with pytest.raises(ValueError, match="condition_mix"):
        pretraining.TeacherConfig(condition_mix=(0.5, 0.5, 0.5))
    with pytest.raises(ValueError, match="num_images must be >= 1"):
        pretraining.TeacherConfig(num_images=0)


def _fake_pretraining(tiny_teacher: dict, monkeypatch) -> list[Path]:
    """Replace ``pretrain_teacher`` by a copy of the tiny teacher; the returned list records each call's path (the
    real pretraining is tested above; the cache tests ask only whether it is called)."""
    calls: list[Path] = []

    def fake(cfg, path, *, log):
        calls.append(Path(path))
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_bytes(tiny_teacher["path"].read_bytes())
        side = {**tiny_teacher["result"], "config": cfg.to_dict()}
        Path(path).with_suffix(".json").write_text(json.dumps(side))
        return side

    monkeypatch.setattr(pretraining, "pretrain_teacher", fake)
    return calls


def test_cached_teacher_reuses_and_rebuilds(tiny_teacher: dict, tmp_path: Path, monkeypatch) -> None:
    config = pretraining.TeacherConfig(**TINY)
    calls = _fake_pretraining(tiny_teacher, monkeypatch)
    path, _ = pretraining.cached_teacher(config, tmp_path, log=lambda *a: None)
    assert path == tmp_path / config.key() / "teacher.pt" and len(calls) == 1
    pretraining.cached_teacher(config, tmp_path, log=lambda *a: None)
    assert len(calls) == 1  # reused
    pretraining.cached_teacher(config, tmp_path, rebuild=True, log=lambda *a: None)
    assert len(calls) == 2


def test_cache_key_follows_the_code_that_renders_and_trains_the_teacher(
    tiny_teacher: dict, tmp_path: Path, monkeypatch
) -> None:
    """Issue 19: a changed renderer or training must not reuse a teacher of the old code. Each module of
    ``TEACHER_SOURCES`` in turn is replaced by an edited copy of its file: the key changes; back, it is the same."""
    config = pretraining.TeacherConfig(**TINY)
    key = config.key()
    assert (
        "rgbhs.synthetic.render" in pretraining.TEACHER_SOURCES
        and "rgbhs.synthetic.teacher" in pretraining.TEACHER_SOURCES
    )
    for name in pretraining.TEACHER_SOURCES:
        module = importlib.import_module(name)
        edited = tmp_path / f"{name}.py"
        edited.write_text(Path(module.__file__).read_text() + "\n# an edit\n")
        with monkeypatch.context() as patch:
            patch.setattr(module, "__file__", str(edited))
            assert config.key() != key, name
        assert config.key() == key
    # The cache follows the key: a teacher of the old renderer is not reused, the new one is pretrained.
    calls = _fake_pretraining(tiny_teacher, monkeypatch)
    old, _ = pretraining.cached_teacher(config, tmp_path / "cache", log=lambda *a: None)
    render = importlib.import_module("rgbhs.synthetic.render")
    changed = tmp_path / "render_changed.py"
    changed.write_text(Path(render.__file__).read_text().replace("0.35 + 0.75 * np.clip", "0.30 + 0.75 * np.clip"))
    assert changed.read_text() != Path(render.__file__).read_text()  # the day shading of the RGB renderer changed
    monkeypatch.setattr(render, "__file__", str(changed))
    new, _ = pretraining.cached_teacher(config, tmp_path / "cache", log=lambda *a: None)
    assert new != old and calls == [old, new]


def _tiny_synthetic(root: Path, out: Path, cache: Path, *extra: str) -> list[str]:
    return ["--synthetic", "--data-root", str(root), "--output-dir", str(out), "--teacher-cache", str(cache),
            "--encoder-kwargs", json.dumps(TINY_KW), "--img-size", "32", "64", "--batch-size", "2", "--max-steps",
            "2", "--epochs", "1", "--workers", "0", "--num-vis", "0", "--log-every", "1", *extra]  # fmt: skip


@pytest.mark.slow  # two --synthetic training runs (end to end)
def test_synthetic_uses_the_cached_teacher_and_prints_the_comparison(
    tiny_teacher: dict, tmp_path: Path, monkeypatch, one_thread: None
) -> None:
    monkeypatch.setattr(prepare, "SYNTHETIC_FRAMES", TINY_FRAMES)
    root, cache = tmp_path / "data", tmp_path / "cache"
    argv = _tiny_synthetic(root, tmp_path / "run", cache)
    config = prepare.synthetic_teacher_config(cli.resolve_args(cli.build_parser().parse_args(argv)))
    assert config.encoder_kwargs == TINY_KW and config.img_size == (32, 64) and config.num_images == 3200
    cached = cache / config.key() / "teacher.pt"
    cached.parent.mkdir(parents=True)
    cached.write_bytes(tiny_teacher["path"].read_bytes())
    cached.with_suffix(".json").write_text(json.dumps({**tiny_teacher["result"], "config": config.to_dict()}))

    def no_pretraining(*a, **k):
        raise AssertionError("--synthetic retrained a teacher that is in the cache")

    monkeypatch.setattr(pretraining, "pretrain_teacher", no_pretraining)
    stdout = run(argv)
    assert f"reusing {cached}" in stdout
    assert "random weights" not in stdout  # both encoders start from the teacher
    assert "RGB-HS (Mono) vs no teacher (Mono)" in stdout
    ours = json.loads((tmp_path / "run" / "metrics.json").read_text())
    base = json.loads((tmp_path / "run" / "no_teacher" / "metrics.json").read_text())
    assert ours["avg"]["abs_rel"] != base["avg"]["abs_rel"]  # two runs, not one printed twice
    diff_row = next(line for line in stdout.splitlines() if line.startswith("Avg ") and "|" in line)
    assert f"{ours['avg']['abs_rel'] - base['avg']['abs_rel']:+.3f}" in diff_row
    # Issue 19: the difference is never printed alone; this tiny configuration has no measured seed spread.
    spread_line = next(line for line in stdout.splitlines() if line.startswith("No seed spread is known"))
    assert "it differs in" in spread_line and "--img-size" in spread_line and "--epochs" in spread_line
    # Both runs' students started from the teacher's encoder: their first logged depth losses are equal (same
    # init, same first batch); a random encoder would differ.
    first = [
        next(json.loads(line) for line in (d / "log.jsonl").read_text().splitlines() if '"train"' in line)
        for d in (tmp_path / "run", tmp_path / "run" / "no_teacher")
    ]
    assert first[0]["depth_loss"] == pytest.approx(first[1]["depth_loss"], rel=1e-6)


@pytest.mark.slow  # two --synthetic training runs (end to end)
def test_synthetic_rebuild_flag_and_random_teacher_warning(tiny_teacher: dict, tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(prepare, "SYNTHETIC_FRAMES", TINY_FRAMES)
    calls = []

    def fake(cfg, path, *, log):
        calls.append(cfg)
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_bytes(tiny_teacher["path"].read_bytes())
        return {**tiny_teacher["result"], "config": cfg.to_dict()}

    monkeypatch.setattr(pretraining, "pretrain_teacher", fake)
    root, cache = tmp_path / "data", tmp_path / "cache"
    run(_tiny_synthetic(root, tmp_path / "a", cache, "--no-comparison", "--rebuild-teacher"))
    assert len(calls) == 1 and not (tmp_path / "a" / "no_teacher").exists()
    # Another teacher architecture cannot initialize the student: nothing pretrained, random weights said so.
    other = run(_tiny_synthetic(root, tmp_path / "b", cache, "--no-comparison", "--teacher-kwargs",
                                json.dumps({"embed_dim": 16, "depth": 4, "num_heads": 2})))  # fmt: skip
    assert len(calls) == 1
    assert "WARNING: the thermal encoder and the RGB teacher start from random weights" in other
