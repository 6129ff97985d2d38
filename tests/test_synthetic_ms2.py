"""The synthetic MS^2 writer (examples/synthetic_ms2.py): layout, bit depths, determinism and geometry."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from rgbhs.data import layout, ms2
from rgbhs.synthetic import scene as world
from rgbhs.synthetic import writer

THERMAL_SIZE = (40, 100)
RGB_SIZE = (40, 128)
SPLIT_COUNTS = {"train": 8, "val": 3, "test_day": 3, "test_night": 3, "test_rainy": 3}


@pytest.fixture(scope="module")
def tree(tmp_path_factory: pytest.TempPathFactory) -> writer.SyntheticMS2:
    """A default tree (noise, dropout) at a tiny size."""
    root = tmp_path_factory.mktemp("synthetic")
    return writer.write_synthetic_ms2(root, seed=0, thermal_size=THERMAL_SIZE, rgb_size=RGB_SIZE, frames_per_seq=3)


@pytest.fixture(scope="module")
def clean_tree(tmp_path_factory: pytest.TempPathFactory) -> writer.SyntheticMS2:
    """No sensor noise and no depth dropout, for the geometric checks."""
    root = tmp_path_factory.mktemp("synthetic_clean")
    return writer.write_synthetic_ms2(
        root,
        seed=1,
        thermal_size=(48, 120),
        rgb_size=RGB_SIZE,
        frames_per_seq=1,
        thermal_noise=0.0,
        depth_dropout=0.0,
    )


def _png_header(path: Path) -> tuple[int, int, int, int]:
    """(width, height, bit depth, colour type) read from the PNG's IHDR chunk."""
    head = path.read_bytes()[:33]
    assert head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR", path
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big"), head[24], head[25]


def _read(path: Path) -> np.ndarray:
    with Image.open(path) as image:
        return np.array(image)


def _frame_paths(root: Path, seq: str, frame: str) -> dict[str, Path]:
    sync = root / "sync_data" / seq
    return {
        "thr_left": sync / "thr" / "img_left" / f"{frame}.png",
        "thr_right": sync / "thr" / "img_right" / f"{frame}.png",
        "rgb_left": sync / "rgb" / "img_left" / f"{frame}.png",
        "rgb_right": sync / "rgb" / "img_right" / f"{frame}.png",
        "depth": root / "proj_depth" / seq / "thr" / "depth_filtered" / f"{frame}.png",
    }


# --------------------------------------------------------------------------------------------- layout


def test_layout_split_files_and_sequence_names(tree: writer.SyntheticMS2) -> None:
    root = tree.root
    names = []
    for split, count in SPLIT_COUNTS.items():
        path = root / f"{split}_list.txt"
        text = path.read_text()
        assert text.endswith("\n")
        seqs = text.split()
        assert seqs == tree.splits[split] and len(seqs) == count
        names += seqs
    assert len(set(names)) == len(names) == 20
    for name in names:
        assert re.fullmatch(r"_\d{4}-\d{2}-\d{2}-\d{2}-\d{2}-\d{2}", name), name
        assert (root / "sync_data" / name / "calib.npy").is_file()
    assert [tree.conditions[s] for s in tree.splits["test_day"]] == ["day"] * 3
    assert [tree.conditions[s] for s in tree.splits["test_night"]] == ["night"] * 3
    assert [tree.conditions[s] for s in tree.splits["test_rainy"]] == ["rain"] * 3
    for split in ("train", "val"):
        assert {tree.conditions[s] for s in tree.splits[split]} == {"day", "night", "rain"}


def test_every_frame_has_every_file_with_ms2_bit_depths(tree: writer.SyntheticMS2) -> None:
    expected = {  # (width, height, bit depth, PNG colour type: 0 grey, 2 RGB)
        "thr_left": (THERMAL_SIZE[1], THERMAL_SIZE[0], 16, 0),
        "thr_right": (THERMAL_SIZE[1], THERMAL_SIZE[0], 16, 0),
        "rgb_left": (RGB_SIZE[1], RGB_SIZE[0], 8, 2),
        "rgb_right": (RGB_SIZE[1], RGB_SIZE[0], 8, 2),
        "depth": (THERMAL_SIZE[1], THERMAL_SIZE[0], 16, 0),
    }
    for seq, frames in tree.frames.items():
        assert frames == ["000000", "000001", "000002"]
        assert sorted(p.name for p in (tree.root / "sync_data" / seq / "thr" / "img_left").iterdir()) == [
            f"{f}.png" for f in frames
        ]
        for frame in frames:
            for key, path in _frame_paths(tree.root, seq, frame).items():
                assert _png_header(path) == expected[key], path
    thermal = _read(_frame_paths(tree.root, tree.splits["train"][0], "000000")["thr_left"])
    assert thermal.dtype == np.uint16


def test_calibration_dict_matches_ms2(tree: writer.SyntheticMS2) -> None:
    calib = np.load(tree.root / "sync_data" / tree.splits["val"][0] / "calib.npy", allow_pickle=True).item()
    assert isinstance(calib, dict)
    for key in (
        "K_thrL",
        "K_thrR",
        "K_rgbL",
        "K_rgbR",
        "R_thrR",
        "T_thrR",
        "R_rgbR",
        "T_rgbR",
        "R_nir2rgb",
        "T_nir2rgb",
        "R_nir2thr",
        "T_nir2thr",
    ):
        assert key in calib, key
    assert abs(calib["T_thrR"][0, 0]) * 1e-3 == pytest.approx(0.3039)  # millimetres
    np.testing.assert_allclose(calib["T_thrR"][1:], 0.0)  # rectified: a pure x shift
    assert calib["K_thrL"][0, 0] == pytest.approx(387.787 * THERMAL_SIZE[1] / 640)
    np.testing.assert_allclose(calib["K_thrL"], tree.rig.thr_left.K)
    # The RGB rig is about 0.66 m and a few degrees away from the thermal one.
    t = np.asarray(calib["T_nir2rgb"]).ravel() - np.asarray(calib["T_nir2thr"]).ravel()
    assert np.linalg.norm(tree.rig.rgb_left.center) == pytest.approx(0.66, abs=0.03)
    angle = np.degrees(np.arccos((np.trace(tree.rig.rgb_left.R) - 1) / 2))
    assert 2.0 < angle < 10.0
    assert np.linalg.norm(t) > 0  # the NIR keys carry a real relative pose


def test_value_ranges_and_missing_depth(tree: writer.SyntheticMS2) -> None:
    thermal = np.concatenate(
        [_read(_frame_paths(tree.root, seq, "000000")["thr_left"]).ravel() for seq in tree.frames]
    ).astype(np.float64)
    low, high = np.percentile(thermal, [1, 99])
    assert 2800 <= low and high <= 6200 and high - low > 1000  # raw counts around 3000-6000
    for seq in tree.frames:
        depth = _read(_frame_paths(tree.root, seq, "000001")["depth"])
        assert depth.dtype == np.uint16
        valid = depth > 0
        assert 0.1 < valid.mean() < 0.6  # lidar-like: holes, but plenty of ground truth
        assert not valid[0].any()  # the top row is sky: no return
        assert depth[valid].max() / 256.0 < 80.0 and depth[valid].min() / 256.0 > 1.0


def test_written_files_are_deterministic_by_seed(tmp_path: Path) -> None:
    kwargs = dict(thermal_size=(16, 40), rgb_size=(16, 48), frames_per_seq=1)
    a = writer.write_synthetic_ms2(tmp_path / "a", seed=7, **kwargs)
    b = writer.write_synthetic_ms2(tmp_path / "b", seed=7, **kwargs)
    c = writer.write_synthetic_ms2(tmp_path / "c", seed=8, **kwargs)
    files_a = sorted(p.relative_to(a.root) for p in a.root.rglob("*") if p.is_file())
    assert files_a == sorted(p.relative_to(b.root) for p in b.root.rglob("*") if p.is_file())
    assert len(files_a) == 5 + 20 * (1 + 5)  # split files; per sequence calib + 5 PNGs
    for rel in files_a:
        assert (a.root / rel).read_bytes() == (b.root / rel).read_bytes(), rel
    assert a.splits != c.splits  # names come from the seed too
    thermal = lambda info: _read(_frame_paths(info.root, info.splits["train"][0], "000000")["thr_left"])  # noqa: E731
    assert not np.array_equal(thermal(a), thermal(c))


# --------------------------------------------------------------------------------------------- geometry


def _ground_depth(camera: world.Camera, height: float) -> np.ndarray:
    """Pinhole ray depth to the plane y = height: z = height * fy / (v - cy) below the horizon, inf above."""
    H, W = camera.size
    v = np.arange(H, dtype=np.float64)[:, None].repeat(W, axis=1)
    fy, cy = camera.K[1, 1], camera.K[1, 2]
    with np.errstate(divide="ignore"):
        return np.where(v > cy, height * fy / (v - cy), np.inf)


def test_ground_depth_matches_the_pinhole_formula(tmp_path: Path) -> None:
    info = writer.write_synthetic_ms2(
        tmp_path,
        seed=2,
        thermal_size=(30, 75),
        rgb_size=(16, 48),
        frames_per_seq=1,
        num_boxes=(0, 0),
        depth_dropout=0.0,
        max_depth=60.0,
    )
    heights = set()
    for seq in info.frames:
        scene = info.scenes[(seq, "000000")]
        heights.add(scene.camera_height)
        depth = _read(_frame_paths(info.root, seq, "000000")["depth"]).astype(np.float64) / 256.0
        expected = _ground_depth(info.rig.thr_left, scene.camera_height)
        in_range = expected < 60.0
        assert np.array_equal(depth > 0, in_range)  # every ground pixel in range has a return, nothing else
        np.testing.assert_allclose(depth[in_range], expected[in_range], atol=0.5 / 256 + 1e-9)
    assert len(heights) > 1  # the camera height is jittered


def test_boxes_occlude_the_ground_at_their_front_face_depth(clean_tree: writer.SyntheticMS2) -> None:
    camera = clean_tree.rig.thr_left
    fx, fy, cx, cy = camera.K[0, 0], camera.K[1, 1], camera.K[0, 2], camera.K[1, 2]
    checked = 0
    for seq in clean_tree.frames:
        scene = clean_tree.scenes[(seq, "000000")]
        depth = _read(_frame_paths(clean_tree.root, seq, "000000")["depth"]).astype(np.float64) / 256.0
        ground = _ground_depth(camera, scene.camera_height)
        valid = depth > 0
        # Boxes only ever bring surfaces closer than the ground behind them.
        assert np.all(depth[valid] <= ground[valid] + 0.5 / 256 + 1e-9)
        if scene.num_boxes == 0:
            continue
        # Nothing can stand in front of the nearest box's front face (the plane z = z_near).
        k = int(np.argmin(scene.boxes_lo[:, 2]))
        lo, hi = scene.boxes_lo[k], scene.boxes_hi[k]
        z = lo[2]
        u = int(round(fx * (lo[0] + hi[0]) / 2 / z + cx))
        v = int(round(fy * (lo[1] + hi[1]) / 2 / z + cy))
        if not (0 <= u < camera.size[1] and 0 <= v < camera.size[0]):
            continue
        x, y = (u - cx) / fx * z, (v - cy) / fy * z  # where that pixel's ray meets the plane z = z_near
        if lo[0] <= x <= hi[0] and lo[1] <= y <= hi[1] and z < 80.0:
            assert depth[v, u] == pytest.approx(z, abs=0.5 / 256 + 1e-9)
            assert depth[v, u] < ground[v, u] - 0.5
            checked += 1
    assert checked >= 5


def _warp_error(left: np.ndarray, right: np.ndarray, depth: np.ndarray, disparity_scale: float) -> np.ndarray:
    """|left(u) - right(u - d)| with d = disparity_scale / depth, right sampled linearly along the row."""
    v, u = np.nonzero(depth > 0)
    x = u - disparity_scale / depth[v, u]
    W = left.shape[1]
    inside = (x >= 0) & (x <= W - 1)
    v, u, x = v[inside], u[inside], x[inside]
    x0 = np.floor(x).astype(int)
    x1 = np.minimum(x0 + 1, W - 1)
    w = x - x0
    return np.abs(right[v, x0] * (1 - w) + right[v, x1] * w - left[v, u])


def test_right_view_matches_left_through_the_gt_disparity(clean_tree: writer.SyntheticMS2) -> None:
    calib = layout.read_calib(clean_tree.root / "sync_data" / clean_tree.splits["train"][0] / "calib.npy")
    baseline, fx = layout.calib_baseline_fx(calib)
    warped, unwarped = [], []
    for seq in clean_tree.frames:
        paths = _frame_paths(clean_tree.root, seq, "000000")
        left, right = (_read(paths[k]).astype(np.float64) for k in ("thr_left", "thr_right"))
        depth = _read(paths["depth"]).astype(np.float64) / 256.0
        warped.append(_warp_error(left, right, depth, baseline * fx))
        unwarped.append(_warp_error(left, right, depth, 0.0))
    warped_error, unwarped_error = np.concatenate(warped), np.concatenate(unwarped)
    # Occlusion borders differ between the views; everywhere else the right view is the left one shifted (up to
    # the linear interpolation of the fine surface grain: a few counts of a 3000-6000 count image).
    assert np.median(warped_error) < 4.0
    assert np.mean(warped_error) < 0.5 * np.mean(unwarped_error)
    assert np.median(warped_error) < 0.2 * np.median(unwarped_error)


def test_objects_stand_out_from_the_ground_in_thermal(clean_tree: writer.SyntheticMS2) -> None:
    camera = clean_tree.rig.thr_left
    contrasts = []
    for seq in clean_tree.frames:
        scene = clean_tree.scenes[(seq, "000000")]
        hits = world.cast_rays(scene, camera)
        thermal = _read(_frame_paths(clean_tree.root, seq, "000000")["thr_left"]).astype(np.float64)
        for k in range(scene.num_boxes):
            box = hits.surface == k + 1
            if box.sum() >= 4:
                contrasts.append(abs(np.median(thermal[box]) - np.median(thermal[hits.surface == 0])))
    assert len(contrasts) >= 10 and np.median(contrasts) > 200  # counts
    sky = world.cast_rays(clean_tree.scenes[(clean_tree.splits["val"][0], "000000")], camera).surface == -1
    assert sky[0].all() and not sky[-1].any()


def test_conditions_differ_night_is_dark_and_rain_is_blurred(tree: writer.SyntheticMS2) -> None:
    def stats(split: str) -> tuple[float, float, float, float]:
        luminance, contrast, sharpness, saturation = [], [], [], []
        for seq in tree.splits[split]:
            for frame in tree.frames[seq]:
                rgb = _read(_frame_paths(tree.root, seq, frame)["rgb_left"]).astype(np.float64)
                y = rgb @ [0.2126, 0.7152, 0.0722]
                luminance.append(y.mean())
                contrast.append(y.std())
                sharpness.append(np.abs(np.diff(y, axis=1)).mean())
                saturation.append((rgb.max(axis=-1) - rgb.min(axis=-1)).mean())
        return tuple(float(np.mean(values)) for values in (luminance, contrast, sharpness, saturation))

    day, night, rain = stats("test_day"), stats("test_night"), stats("test_rainy")
    assert night[0] < 0.25 * day[0] and night[1] < 0.5 * day[1]  # dark, low contrast
    assert rain[2] < 0.7 * day[2]  # blurred (despite the streaks' edges)
    assert rain[3] < 0.5 * day[3]  # overcast and hazy: washed-out colours
    # Thermal does not go dark at night: the counts stay in the sensor's usual range.
    seq = tree.splits["test_night"][0]
    thermal = _read(_frame_paths(tree.root, seq, "000000")["thr_left"]).astype(np.float64)
    assert 2800 < thermal.mean() < 6200


# --------------------------------------------------------------------------------------------- reader, CLI


def test_reader_reads_the_synthetic_tree(tree: writer.SyntheticMS2) -> None:
    lengths = {"train": 8 * 3, "val": 3 * 1, "test_day": 3, "test_night": 3, "test_rainy": 3}
    for split, length in lengths.items():
        dataset = ms2.MS2Dataset(tree.root, split, img_size=THERMAL_SIZE, stereo=True, augment=split == "train")
        assert len(dataset) == length
        item = dataset[len(dataset) - 1]
        assert item["thermal"].shape == item["thermal_right"].shape == (3, *THERMAL_SIZE)
        assert item["rgb"].shape == item["rgb_right"].shape == (3, *THERMAL_SIZE)
        assert all(torch.isfinite(item[k]).all() for k in ("thermal", "thermal_right", "rgb", "depth"))
        assert item["baseline"].item() == pytest.approx(0.3039, rel=1e-6)
        assert (item["depth"] == 0).any() and (item["depth"] > 0).any()
    plain = ms2.MS2Dataset(tree.root, "test_day", img_size=THERMAL_SIZE)[0]
    gt = _read(_frame_paths(tree.root, plain["seq"], plain["frame"])["depth"]).astype(np.float64) / 256.0
    np.testing.assert_allclose(plain["depth"][0].numpy(), gt, rtol=1e-7)
    assert plain["fx"].item() == pytest.approx(tree.rig.thr_left.K[0, 0], rel=1e-6)
    night = ms2.MS2Dataset(tree.root, "test_night", img_size=THERMAL_SIZE)[0]
    assert night["confidence"] < 0.5 * plain["confidence"]  # the verification sees the dark RGB


def test_command_line_writes_a_tree(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args = [str(tmp_path), "--thermal-size", "16", "40", "--rgb-size", "16", "48", "--frames-per-seq", "1"]
    assert writer.main(args) == 0
    assert "wrote 20 frames in 20 sequences" in capsys.readouterr().out
    assert len(ms2.MS2Dataset(tmp_path, "val", img_size=(16, 40))) == 3


def test_bad_arguments_are_rejected(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="thermal_size"):
        writer.write_synthetic_ms2(tmp_path, thermal_size=(0, 10))
    with pytest.raises(ValueError, match="unknown splits"):
        writer.write_synthetic_ms2(tmp_path, frames_per_seq={"training": 2})
    with pytest.raises(ValueError, match="depth_dropout"):
        writer.write_synthetic_ms2(tmp_path, depth_dropout=1.0)
    with pytest.raises(ValueError, match="num_boxes"):
        writer.write_synthetic_ms2(tmp_path, num_boxes=(2, 1))
    assert not any(tmp_path.iterdir())  # arguments are checked before anything is written
    with pytest.raises(ValueError, match="num_boxes"):
        world.sample_scene(np.random.default_rng(0), "day", world.make_rig().thr_left, num_boxes=(3, 1))
    with pytest.raises(ValueError, match="condition"):
        world.sample_scene(np.random.default_rng(0), "fog", world.make_rig().thr_left)
