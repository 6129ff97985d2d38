"""examples/predict.py on raw thermal images (mono and stereo), and the pictures of examples/figures.py and
train_ms2.save_visual.

The models are the ``tiny`` MSCRF preset with random weights at 32 x 64, written as ``student.pt`` by
``train_ms2.student_checkpoint`` (what training writes); the images come from a synthetic MS^2 tree at 40 x 88, so
the network size differs from the input size in both directions.
"""

from __future__ import annotations

import contextlib
import io
import shutil
import types
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from PIL import Image

from rgbhs import checkpoint as ckpts
from rgbhs import predict, predict_io, visuals
from rgbhs.data.ms2 import MS2Dataset
from rgbhs.data.png import read_png
from rgbhs.figures import abs_rel_map, evaluation_figure, prediction_figure
from rgbhs.models.config import MSCRFConfig
from rgbhs.models.mscrf import build_mscrf
from rgbhs.synthetic.writer import write_synthetic_ms2

NET = (32, 64)
RAW = (40, 88)


@pytest.fixture(scope="module")
def tree(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("ms2")
    frames = {"train": 1, "val": 3, "test_day": 1, "test_night": 1, "test_rainy": 1}
    write_synthetic_ms2(root, thermal_size=RAW, rgb_size=(48, 104), frames_per_seq=frames)
    return root


def _student(path: Path, stereo: bool) -> Path:
    torch.manual_seed(1 if stereo else 0)
    overrides = {"img_size": NET, "stereo": stereo}
    if stereo:
        overrides["max_disp"] = 32
    model = build_mscrf(MSCRFConfig.preset("tiny", **overrides)).eval()
    args = types.SimpleNamespace(
        mode="stereo" if stereo else "mono",
        img_size=NET,
        depth_folder="depth_filtered",
        median_scaling=False,
        seed=0,
        synthetic=True,
    )
    torch.save(ckpts.student_checkpoint(model, args, {"epoch": 1}), path)
    return path


@pytest.fixture(scope="module")
def mono_ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _student(tmp_path_factory.mktemp("mono") / "student.pt", stereo=False)


@pytest.fixture(scope="module")
def stereo_ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _student(tmp_path_factory.mktemp("stereo") / "student.pt", stereo=True)


def _val_seq(tree: Path) -> str:
    return (tree / "val_list.txt").read_text().split()[0]


def run(argv: list[str]) -> str:
    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        assert predict.main([*argv, "--no-progress"]) == 0
    return buffer.getvalue()


def flat_folder(tree: Path, out: Path) -> list[Path]:
    """The val sequence's left thermal frames copied to a folder that is not in the MS^2 layout."""
    out.mkdir()
    src = tree / "sync_data" / _val_seq(tree) / "thr" / "img_left"
    files = []
    for i, frame in enumerate(sorted(src.glob("*.png"))):
        files.append(out / f"camera_{i:02d}.png")
        shutil.copyfile(frame, files[-1])
    return files


def test_mono_folder_writes_png_npy_vis_at_the_input_size(tree: Path, mono_ckpt: Path, tmp_path: Path, one_thread):
    inputs = flat_folder(tree, tmp_path / "frames")
    out = tmp_path / "out"
    stdout = run(["--checkpoint", str(mono_ckpt), "--input", str(tmp_path / "frames"), "--output", str(out)])
    assert f"predicted {len(inputs)} image(s)" in stdout and "ms per image" in stdout and str(out) in stdout
    model, _ = predict.load_student(mono_ckpt)
    dataset = MS2Dataset(tree, "val", img_size=NET, with_rgb=False, sample_step=1)
    for i, path in enumerate(inputs):
        assert dataset.samples[i][0] == _val_seq(tree)
        png = np.array(Image.open(out / f"{path.stem}_depth.png"))
        depth = np.load(out / f"{path.stem}_depth.npy")
        assert png.dtype == np.uint16 and png.shape == RAW
        assert depth.dtype == np.float32 and depth.shape == RAW
        # The MS^2 convention round-trips to the float prediction within half a 1/256 m step.
        assert np.abs(png / 256.0 - depth).max() <= 0.5 / 256 + 1e-6
        # The same numbers as the model on the training reader's input, resized back bilinearly.
        with torch.no_grad():
            want = model(dataset[i]["thermal"][None])
        want = F.interpolate(want.double(), size=RAW, mode="bilinear", align_corners=False)[0, 0].numpy()
        np.testing.assert_allclose(depth, want, rtol=1e-5, atol=1e-5)
        vis = Image.open(out / f"{path.stem}_vis.png")
        assert vis.size[0] >= 2 * NET[1] and vis.size[1] >= NET[0]
    assert not [p for p in out.iterdir() if p.name.startswith(".predict-")]  # the staging folder is gone


def test_preprocess_is_the_training_readers(tree: Path):
    dataset = MS2Dataset(tree, "val", img_size=NET, with_rgb=False, sample_step=1)
    raw = predict_io.read_thermal(dataset.paths(0)["thermal"])
    assert torch.equal(predict.preprocess(raw, NET), dataset[0]["thermal"])


def test_tiff_npy_and_glob_inputs_give_the_png_result(tree: Path, mono_ckpt: Path, tmp_path: Path, one_thread):
    src = flat_folder(tree, tmp_path / "frames")[0]
    counts = read_png(src, "thermal")
    (tmp_path / "other").mkdir()
    Image.fromarray(counts).save(tmp_path / "other" / "a.tif")  # 16-bit TIFF (mode I;16), as cameras write
    np.save(tmp_path / "other" / "b.npy", counts)
    run(["--checkpoint", str(mono_ckpt), "--input", str(src), "--output", str(tmp_path / "png"), "--save", "npy"])
    pattern = str(tmp_path / "other" / "*")
    run(["--checkpoint", str(mono_ckpt), "--input", pattern, "--output", str(tmp_path / "o"), "--save", "npy"])
    want = np.load(tmp_path / "png" / f"{src.stem}_depth.npy")
    for name in ("a", "b"):
        assert np.array_equal(
            predict_io.read_thermal(tmp_path / "other" / f"{name}.{'tif' if name == 'a' else 'npy'}"), counts
        )
        # Batch 2 here, batch 1 above: the same numbers up to float32 rounding of batched kernels.
        np.testing.assert_allclose(np.load(tmp_path / "o" / f"{name}_depth.npy"), want, rtol=1e-5, atol=1e-5)
    assert sorted(p.name for p in (tmp_path / "o").iterdir()) == ["a_depth.npy", "b_depth.npy"]  # --save npy only


def test_eight_bit_input_is_refused_unless_said(mono_ckpt: Path, tmp_path: Path, one_thread):
    image = tmp_path / "eight.png"
    Image.fromarray((np.random.default_rng(0).random(RAW) * 255).astype(np.uint8)).save(image)
    argv = ["--checkpoint", str(mono_ckpt), "--input", str(image), "--output", str(tmp_path / "out")]
    with pytest.raises(ValueError, match=r"eight\.png.*8-bit.*--input-bits 8"):
        run(argv)
    assert not list((tmp_path / "out").glob("*"))
    run([*argv, "--input-bits", "8", "--save", "npy"])
    assert np.load(tmp_path / "out" / "eight_depth.npy").shape == RAW
    with pytest.raises(ValueError, match="is a 16-bit image"):  # and --input-bits 8 on raw 16-bit counts
        predict_io.read_thermal(_write16(tmp_path / "raw16.png"), input_bits=8)


def _write16(path: Path) -> Path:
    Image.fromarray(np.full(RAW, 4000, dtype=np.uint16)).save(path)
    return path


def test_bad_inputs_name_the_path_and_leave_nothing(mono_ckpt: Path, tmp_path: Path, one_thread):
    frames = tmp_path / "frames"
    frames.mkdir()
    _write16(frames / "a_good.png")
    (frames / "b_broken.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 40)  # a PNG signature, no image
    out = tmp_path / "out"
    argv = ["--checkpoint", str(mono_ckpt), "--output", str(out), "--batch-size", "1"]
    with pytest.raises(ValueError, match="b_broken.png"):
        run([*argv, "--input", str(frames)])
    assert not list(out.iterdir())  # nothing written
    calls = []
    real = predict.predict_batch
    predict.predict_batch = lambda *a, **k: calls.append(1) or real(*a, **k)
    try:
        with pytest.raises(ValueError, match="b_broken.png"):
            run([*argv, "--input", str(frames)])
    finally:
        predict.predict_batch = real
    assert calls == []  # every input is read before the model runs (a_good.png first in the order)
    with pytest.raises(FileNotFoundError, match="nowhere.png"):
        run([*argv, "--input", str(tmp_path / "nowhere.png")])
    (frames / "b_broken.png").unlink()
    with pytest.raises(ValueError, match="stereo model"):  # mono checkpoint, stereo flags
        run([*argv, "--input", str(frames), "--baseline", "0.3", "--fx", "100"])
    with pytest.raises(FileNotFoundError, match="no ground truth for .*a_good.png"):
        run([*argv, "--input", str(frames), "--gt", str(tmp_path)])


def test_other_aspect_ratios_are_predicted_with_a_warning(mono_ckpt: Path, tmp_path: Path, one_thread):
    """A 4:3 frame (a FLIR Boson, say) is resized to the network's 2:1 with a warning that says so, once per size."""
    frames = tmp_path / "frames"
    frames.mkdir()
    for name in ("a", "b"):
        Image.fromarray(np.full((48, 64), 4000, dtype=np.uint16)).save(frames / f"{name}.png")
    Image.fromarray(np.full((64, 128), 4000, dtype=np.uint16)).save(frames / "c_native.png")  # the network's 2:1
    stdout = run(["--checkpoint", str(mono_ckpt), "--output", str(tmp_path / "out"), "--input", str(frames)])
    warnings = [line for line in stdout.splitlines() if line.startswith("WARNING:")]
    assert len(warnings) == 1 and "2 image(s) of 48x64 (width/height 1.33)" in warnings[0]
    assert "network's 32x64 (2.00)" in warnings[0]
    assert np.load(tmp_path / "out" / "a_depth.npy").shape == (48, 64)  # the depth is at the input size


def _stereo_folders(tree: Path, tmp_path: Path) -> tuple[Path, Path, Path, Path]:
    seq = tree / "sync_data" / _val_seq(tree)
    left, right = tmp_path / "L", tmp_path / "R"
    shutil.copytree(seq / "thr" / "img_left", left)
    shutil.copytree(seq / "thr" / "img_right", right)
    return left, right, seq / "calib.npy", tree / "proj_depth" / _val_seq(tree) / "thr" / "depth_filtered"


def test_stereo_pairs_by_name_with_calibration(tree: Path, stereo_ckpt: Path, tmp_path: Path, one_thread):
    left, right, calib, gt = _stereo_folders(tree, tmp_path)
    out = tmp_path / "out"
    base = ["--checkpoint", str(stereo_ckpt), "--left", str(left), "--right", str(right)]
    run([*base, "--calib", str(calib), "--gt", str(gt), "--output", str(out)])
    model, _ = predict.load_student(stereo_ckpt)
    dataset = MS2Dataset(tree, "val", img_size=NET, with_rgb=False, stereo=True, sample_step=1)
    names = sorted(p.stem for p in left.glob("*.png"))
    for i, name in enumerate(names):
        assert dataset.samples[i] == (_val_seq(tree), name)
        item = dataset[i]
        with torch.no_grad():  # the training reader's inputs and fx (scaled to the network width)
            args = (item["thermal"][None], item["thermal_right"][None], item["baseline"][None], item["fx"][None])
            want = model(*args, with_mono=False)["depth"]
        want = F.interpolate(want.double(), size=RAW, mode="bilinear", align_corners=False)[0, 0].numpy()
        depth = np.load(out / f"{name}_depth.npy")
        np.testing.assert_allclose(depth, want, rtol=1e-5, atol=1e-5)
        assert np.array(Image.open(out / f"{name}_depth.png")).shape == RAW
    wide = Image.open(out / f"{names[0]}_vis.png").size  # with ground truth: 4 panels
    # --baseline/--fx instead of calib.npy: the same numbers for the same calibration.
    baseline, fx = dataset.calib[_val_seq(tree)]
    run([*base, "--baseline", str(baseline), "--fx", repr(fx), "--output", str(tmp_path / "o2")])
    first = f"{names[0]}_depth.npy"
    np.testing.assert_array_equal(np.load(tmp_path / "o2" / first), np.load(out / first))
    narrow = Image.open(tmp_path / "o2" / f"{names[0]}_vis.png").size  # thermal | depth
    assert wide[0] > 1.5 * narrow[0]


def test_stereo_refuses_unpaired_names_and_missing_calibration(tree: Path, stereo_ckpt: Path, tmp_path: Path):
    left, right, _, _ = _stereo_folders(tree, tmp_path)
    extra = sorted(left.glob("*.png"))[0]
    shutil.copyfile(extra, left / "lonely.png")
    base = ["--checkpoint", str(stereo_ckpt), "--left", str(left), "--right", str(right), "--output", str(tmp_path)]
    with pytest.raises(ValueError, match=r"unpaired stereo image: .*lonely\.png has no partner"):
        run([*base, "--baseline", "0.3", "--fx", "100"])
    (left / "lonely.png").unlink()
    with pytest.raises(ValueError, match="needs the calibration"):
        run(base)
    with pytest.raises(ValueError, match="--left DIR and --right DIR"):
        run(["--checkpoint", str(stereo_ckpt), "--input", str(left), "--output", str(tmp_path)])


def test_depth_png_convention():
    depth = np.array([[0.0, 1e-3, 1.0, 17.3, 80.0, 300.0]])
    png = predict_io.depth_to_png(depth)
    assert png.dtype == np.uint16 and png.tolist() == [[1, 1, 256, round(17.3 * 256), 80 * 256, 65535]]


# ---------------------------------------------------------------------------------------------------- pictures


def test_abs_rel_map_against_the_definition():
    rng = np.random.default_rng(0)
    gt = rng.uniform(0.5, 90.0, (8, 12))
    gt[0, :4] = 0.0
    pred = rng.uniform(-1.0, 100.0, (8, 12))
    got = abs_rel_map(pred, gt)
    for (y, x), g in np.ndenumerate(gt):
        if 1e-3 < g < 80:
            assert got[y, x] == pytest.approx(abs(min(max(pred[y, x], 1e-3), 80.0) - g) / g, rel=1e-12)
        else:
            assert np.isnan(got[y, x])


def test_evaluation_figure_has_the_panels_and_a_readable_size(tmp_path: Path):
    gt = np.linspace(2.0, 40.0, NET[0] * NET[1]).reshape(NET)
    gt[:5] = 0.0
    info = evaluation_figure(
        tmp_path / "f.png",
        thermal=np.random.default_rng(0).random(NET),
        pred=gt * 1.2,
        gt=gt,
        rgb=np.full((*NET, 3), 100.0),
        confidence=0.42,
        split="test_night",
        frame="seq/000007",
    )
    assert info["panels"] == [
        "RGB (teacher input)",
        "thermal input",
        "prediction",
        "per pixel: predicted vs true",
        "AbsRel error |d - d*| / d* (grey: no ground truth)",
        "ground truth (grey: missing)",
    ]
    assert info["title"] == "test_night | frame seq/000007 | AbsRel 0.200"
    assert info["confidence_text"] == "luminance confidence 0.42"
    width, height = Image.open(tmp_path / "f.png").size
    assert width >= 3 * 2 * NET[1] and height >= 2 * 2 * NET[0]  # each panel at least twice the network size
    no_gt = prediction_figure(tmp_path / "p.png", thermal=gt, depth=gt + 1)
    assert no_gt["panels"] == ["thermal input", "predicted depth"] and no_gt["abs_rel"] is None


def test_save_visual_reads_the_rgb_and_confidence_of_training(tree: Path, tmp_path: Path, one_thread):
    evaluated = MS2Dataset(tree, "val", img_size=NET, with_rgb=False)  # what validation reads: no RGB
    with_rgb = MS2Dataset(tree, "val", img_size=NET, with_rgb=True)
    batch = torch.utils.data.default_collate([evaluated[0], evaluated[1]])
    pred = batch["depth"] * 1.1 + 0.5
    source = visuals.VisualRGB(evaluated)
    info = visuals.save_visual(tmp_path / "v.png", batch, pred, 1, split="val", rgb_source=source)
    seq, frame = evaluated.samples[1]
    want = with_rgb[1]
    rgb, confidence = source(seq, frame)
    assert confidence == pytest.approx(float(want["confidence"]), rel=1e-6)
    assert info["confidence_text"] == f"luminance confidence {float(want['confidence']):.2f}"
    mean, std = torch.tensor([0.485, 0.456, 0.406]), torch.tensor([0.229, 0.224, 0.225])
    np.testing.assert_allclose(rgb, ((want["rgb"].permute(1, 2, 0) * std + mean) * 255).numpy(), atol=1e-3)
    assert info["title"].startswith(f"val | frame {seq}/{frame} | AbsRel ")
    gt = batch["depth"][1, 0].double().numpy()
    want_abs_rel = np.nanmean(abs_rel_map(pred[1, 0].numpy(), gt))
    assert float(info["title"].rsplit(" ", 1)[1]) == pytest.approx(want_abs_rel, abs=5e-4)
    assert len(info["panels"]) == 6 and Path(info["path"]).is_file()


def test_pictures_are_skipped_with_a_warning_without_matplotlib(monkeypatch, capsys):
    visuals.can_draw.cache_clear()
    real = visuals.importlib.util.find_spec

    def find_spec(name: str):
        return None if name == "matplotlib" else real(name)

    monkeypatch.setattr(visuals.importlib.util, "find_spec", find_spec)
    try:
        assert visuals.can_draw() is False and visuals.can_draw() is False
        assert capsys.readouterr().out.count("matplotlib is not installed") == 1  # said once
    finally:
        visuals.can_draw.cache_clear()
    monkeypatch.undo()
    assert visuals.can_draw() is True
