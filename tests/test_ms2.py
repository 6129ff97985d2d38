"""The MS^2 reader (examples/ms2.py) on tiny trees written by hand with known values."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from rgbhs.data import layout, ms2, png, transforms
from rgbhs.data.ms2 import MS2Dataset

RAW_SIZE = (8, 12)  # thermal and depth PNGs (H, W)
RGB_SIZE = (6, 10)
FX, CX, CY = 387.787 * 12 / 640, 5.6, 4.7
T_THR_R_MM = -303.9


# --------------------------------------------------------------------------------------------- tree writer


def _save(path: Path, array: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(array).save(path)


def _calib() -> dict[str, np.ndarray]:
    K = np.array([[FX, 0.0, CX], [0.0, FX, CY], [0.0, 0.0, 1.0]])
    return {
        "K_thrL": K,
        "K_thrR": K.copy(),
        "K_rgbL": K.copy(),
        "K_rgbR": K.copy(),
        "R_thrR": np.eye(3),
        "T_thrR": np.array([[T_THR_R_MM], [0.0], [0.0]]),  # (3, 1) as OpenCV writes it
        "R_rgbR": np.eye(3),
        "T_rgbR": np.array([[-299.0], [0.0], [0.0]]),
    }


class Tree:
    """A hand-written MS^2 tree whose every pixel value is kept here for the references."""

    def __init__(self, root: Path, *, frames: int = 3, final_newline: bool = True, seed: int = 0) -> None:
        self.root = root
        rng = np.random.default_rng(seed)
        self.splits = {
            "train": ["_2021-08-06-10-59-33", "_2021-08-06-11-23-45"],
            "val": ["_2021-08-13-15-29-10"],
            "test_day": ["_2021-08-13-16-14-48"],
            "test_night": ["_2021-08-13-21-18-04"],
            "test_rainy": ["_2021-08-27-16-49-27"],
        }
        self.thermal: dict[tuple[str, str, str], np.ndarray] = {}
        self.rgb: dict[tuple[str, str, str], np.ndarray] = {}
        self.depth: dict[tuple[str, str], np.ndarray] = {}
        for split, seqs in self.splits.items():
            end = "\n" if final_newline else ""
            (root / f"{split}_list.txt").write_text("\n".join(seqs) + end)
            for seq in seqs:
                sync = root / "sync_data" / seq
                sync.mkdir(parents=True)
                np.save(sync / "calib.npy", np.array(_calib(), dtype=object), allow_pickle=True)
                for i in range(frames):
                    frame = f"{i:06d}"
                    for side in ("img_left", "img_right"):
                        thr = rng.integers(3000, 6000, size=RAW_SIZE).astype(np.uint16)
                        rgb = rng.integers(0, 256, size=(*RGB_SIZE, 3)).astype(np.uint8)
                        _save(sync / "thr" / side / f"{frame}.png", thr)
                        _save(sync / "rgb" / side / f"{frame}.png", rgb)
                        self.thermal[(seq, frame, side)] = thr
                        self.rgb[(seq, frame, side)] = rgb
                    depth = rng.integers(256, 80 * 256, size=RAW_SIZE).astype(np.uint16)
                    depth[rng.random(RAW_SIZE) < 0.3] = 0
                    _save(root / "proj_depth" / seq / "thr" / "depth_filtered" / f"{frame}.png", depth)
                    self.depth[(seq, frame)] = depth

    def seq(self, split: str = "train") -> str:
        return self.splits[split][0]


@pytest.fixture
def tree(tmp_path: Path) -> Tree:
    return Tree(tmp_path)


# --------------------------------------------------------------------------------------------- references


def _bilinear_reference(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Half-pixel bilinear resize (cv2.INTER_LINEAR / align_corners=False), float64, one channel (H, W)."""

    def axis_weights(n_in: int, n_out: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        src = np.maximum((np.arange(n_out) + 0.5) * n_in / n_out - 0.5, 0.0)
        i0 = np.minimum(np.floor(src).astype(int), n_in - 1)
        i1 = np.minimum(i0 + 1, n_in - 1)
        return i0, i1, src - i0

    r0, r1, wr = axis_weights(image.shape[0], size[0])
    c0, c1, wc = axis_weights(image.shape[1], size[1])
    rows = image[r0] * (1 - wr)[:, None] + image[r1] * wr[:, None]
    return rows[:, c0] * (1 - wc) + rows[:, c1] * wc


def _thermal_reference(raw: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """MS2.md: float -> bilinear resize -> / 2**14 -> clip to own 1st/99th percentile -> min-max -> mean/std."""
    x = _bilinear_reference(raw.astype(np.float64), size) / 2**14
    low, high = np.percentile(x, [1, 99])
    x = np.clip(x, low, high)
    x = (x - x.min()) / (x.max() - x.min())
    return np.repeat(((x - 0.45) / 0.225)[None], 3, axis=0)


def _nearest_reference(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    rows = np.floor((np.arange(size[0]) + 0.5) * image.shape[0] / size[0]).astype(int)
    cols = np.floor((np.arange(size[1]) + 0.5) * image.shape[1] / size[1]).astype(int)
    return image[rows][:, cols]


def _confidence_reference(rgb: np.ndarray) -> float:
    """Paper Eq. 8-11 with the contrast divided by 0.5 (DESIGN.md, contrast_norm="max")."""
    y = (0.2126 * rgb[0] + 0.7152 * rgb[1] + 0.0722 * rgb[2]) / 255.0
    return (y.mean() + y.std() / 0.5) / 2


# --------------------------------------------------------------------------------------------- split files


@pytest.mark.parametrize("text", ["a\nb\n", "a\nb", "  a \r\n\n b\t\n\n"])
def test_split_file_is_stripped_with_or_without_final_newline(tmp_path: Path, text: str) -> None:
    path = tmp_path / "train_list.txt"
    path.write_bytes(text.encode())
    assert layout.read_split_file(path) == ["a", "b"]


@pytest.mark.parametrize("final_newline", [True, False])
def test_dataset_reads_split_files_with_or_without_final_newline(tmp_path: Path, final_newline: bool) -> None:
    tree = Tree(tmp_path, final_newline=final_newline)
    dataset = MS2Dataset(tmp_path, "train", img_size=RAW_SIZE)
    assert dataset.sequences == tree.splits["train"]
    assert len(dataset) == 2 * 3


def test_test_rain_is_an_alias_of_test_rainy(tree: Tree) -> None:
    dataset = MS2Dataset(tree.root, "test_rain", img_size=RAW_SIZE)
    assert dataset.split == "test_rainy"
    assert dataset.sequences == tree.splits["test_rainy"]


def test_unknown_split_is_rejected(tree: Tree) -> None:
    with pytest.raises(ValueError, match="split must be one of"):
        MS2Dataset(tree.root, "testing", img_size=RAW_SIZE)


def test_official_sampling_steps_and_override(tmp_path: Path) -> None:
    Tree(tmp_path, frames=11)
    frames = {
        split: [item for item in MS2Dataset(tmp_path, split, img_size=RAW_SIZE).samples]
        for split in ("train", "val", "test_day", "test_night", "test_rainy")
    }
    all_frames = [f"{i:06d}" for i in range(11)]
    assert [f for _, f in frames["train"]] == all_frames * 2  # every frame, both sequences
    assert [f for _, f in frames["val"]] == all_frames[::3]
    for split in ("test_day", "test_night", "test_rainy"):
        assert [f for _, f in frames[split]] == ["000000", "000010"]
    dataset = MS2Dataset(tmp_path, "val", img_size=RAW_SIZE, sample_step=4)
    assert [f for _, f in dataset.samples] == ["000000", "000004", "000008"]
    with pytest.raises(ValueError, match="sample_step"):
        MS2Dataset(tmp_path, "val", img_size=RAW_SIZE, sample_step=0)


# --------------------------------------------------------------------------------------------- values


@pytest.mark.parametrize("img_size", [RAW_SIZE, (6, 9), (10, 16)])
def test_thermal_and_rgb_preprocessing_match_numpy_reference(tree: Tree, img_size: tuple[int, int]) -> None:
    dataset = MS2Dataset(tree.root, "train", img_size=img_size, stereo=True)
    item = dataset[1]
    seq, frame = tree.seq(), "000001"
    assert (item["seq"], item["frame"]) == (seq, frame)
    for key, side in (("thermal", "img_left"), ("thermal_right", "img_right")):
        assert item[key].dtype == torch.float32 and item[key].shape == (3, *img_size)
        expected = _thermal_reference(tree.thermal[(seq, frame, side)], img_size)
        np.testing.assert_allclose(item[key].numpy(), expected, atol=1e-5)
    if img_size == RGB_SIZE:  # antialiasing changes nothing without a resize: compare exactly
        mean, std = np.array(transforms.IMAGENET_MEAN)[:, None, None], np.array(transforms.IMAGENET_STD)[:, None, None]
        rgb = tree.rgb[(seq, frame, "img_left")].transpose(2, 0, 1).astype(np.float64)
        np.testing.assert_allclose(item["rgb"].numpy(), (rgb / 255 - mean) / std, atol=1e-6)
    assert item["rgb"].shape == item["rgb_right"].shape == (3, *img_size)


def test_rgb_at_thermal_size_imagenet_normalized_and_confidence(tmp_path: Path) -> None:
    tree = Tree(tmp_path)
    dataset = MS2Dataset(tmp_path, "train", img_size=RGB_SIZE, stereo=True)
    item = dataset[0]
    seq = tree.seq()
    mean, std = np.array(transforms.IMAGENET_MEAN)[:, None, None], np.array(transforms.IMAGENET_STD)[:, None, None]
    for key, side in (("rgb", "img_left"), ("rgb_right", "img_right")):
        rgb = tree.rgb[(seq, "000000", side)].transpose(2, 0, 1).astype(np.float64)
        assert item[key].dtype == torch.float32
        np.testing.assert_allclose(item[key].numpy(), (rgb / 255 - mean) / std, atol=1e-6)
        suffix = key.removeprefix("rgb")
        assert item["confidence" + suffix].shape == ()
        assert item["confidence" + suffix].item() == pytest.approx(_confidence_reference(rgb), abs=1e-6)


def test_rgb_downscale_is_antialiased(tmp_path: Path) -> None:
    """A 2x downscale of RGB filters with the triangle kernel [1, 3, 3, 1] / 8 (a plain bilinear would take the
    mean of 2 pixels and alias the 1.9x MS^2 downscale). The resize is uint8 to uint8: within one grey level."""
    Tree(tmp_path)
    dataset = MS2Dataset(tmp_path, "train", img_size=(RGB_SIZE[0] // 2, RGB_SIZE[1] // 2))
    rgb = png.read_png(dataset.paths(0)["rgb"], "rgb").transpose(2, 0, 1).astype(np.float64)
    kernel = np.array([1.0, 3.0, 3.0, 1.0]) / 8
    # Output (i, j) covers input rows 2i-1 .. 2i+2; keep the interior where the kernel is whole.
    rows = np.stack([rgb[:, 2 * i - 1 : 2 * i + 3] for i in range(1, RGB_SIZE[0] // 2 - 1)], axis=1)
    reference = np.einsum("r,cirw->ciw", kernel, rows)
    reference = np.stack([reference[..., 2 * j - 1 : 2 * j + 3] @ kernel for j in range(1, RGB_SIZE[1] // 2 - 1)], -1)
    mean, std = np.array(transforms.IMAGENET_MEAN)[:, None, None], np.array(transforms.IMAGENET_STD)[:, None, None]
    got = dataset[0]["rgb"].numpy()[:, 1:-1, 1:-1] * std + mean
    np.testing.assert_allclose(got * 255, reference, atol=1.0)
    assert np.abs(got * 255 - np.round(got * 255)).max() < 1e-3  # whole grey levels


def test_depth_is_png_over_256_and_nearest_resized(tree: Tree) -> None:
    seq = tree.seq()
    item = MS2Dataset(tree.root, "train", img_size=RAW_SIZE)[0]
    gt = tree.depth[(seq, "000000")].astype(np.float64) / 256.0
    assert item["depth"].dtype == torch.float32 and item["depth"].shape == (1, *RAW_SIZE)
    np.testing.assert_allclose(item["depth"][0].numpy(), gt, rtol=1e-7)
    assert (item["depth"] == 0).sum() == (gt == 0).sum()  # missing stays missing
    small = MS2Dataset(tree.root, "train", img_size=(4, 5))[0]["depth"][0].numpy()
    np.testing.assert_allclose(small, _nearest_reference(gt, (4, 5)), rtol=1e-7)


def test_depth_folder_is_a_parameter(tree: Tree) -> None:
    seq = tree.seq()
    clean = np.full(RAW_SIZE, 5 * 256, dtype=np.uint16)
    for frame in ("000000", "000001", "000002"):
        _save(tree.root / "proj_depth" / seq / "thr" / "depth_clean" / f"{frame}.png", clean)
    for other in tree.splits["train"][1:]:
        for frame in ("000000", "000001", "000002"):
            _save(tree.root / "proj_depth" / other / "thr" / "depth_clean" / f"{frame}.png", clean)
    item = MS2Dataset(tree.root, "train", img_size=RAW_SIZE, depth_folder="depth_clean")[0]
    assert torch.equal(item["depth"], torch.full((1, *RAW_SIZE), 5.0))


def test_calibration_baseline_and_fx_scaled_to_image_width(tree: Tree) -> None:
    calib = layout.read_calib(tree.root / "sync_data" / tree.seq() / "calib.npy")
    assert set(_calib()) <= set(calib)
    assert layout.calib_baseline_fx(calib) == pytest.approx((0.3039, FX))
    for img_size in (RAW_SIZE, (8, 30), (4, 6)):
        item = MS2Dataset(tree.root, "train", img_size=img_size)[0]
        assert item["baseline"].dtype == torch.float32 and item["baseline"].shape == ()
        assert item["baseline"].item() == pytest.approx(0.3039, rel=1e-6)
        assert item["fx"].item() == pytest.approx(FX * img_size[1] / RAW_SIZE[1], rel=1e-6)


def test_calibration_without_needed_keys_names_the_file(tree: Tree) -> None:
    path = tree.root / "sync_data" / tree.seq() / "calib.npy"
    calib = _calib()
    del calib["T_thrR"]
    np.save(path, np.array(calib, dtype=object), allow_pickle=True)
    with pytest.raises(ValueError, match=re.escape(str(path)) + ".*T_thrR"):
        MS2Dataset(tree.root, "train", img_size=RAW_SIZE)


@pytest.mark.parametrize("content", [b"garbage, not numpy", "array"])
def test_unreadable_calibration_names_the_file(tree: Tree, content: bytes | str) -> None:
    path = tree.root / "sync_data" / tree.seq() / "calib.npy"
    if content == "array":  # a valid .npy that is not a pickled dict
        np.save(path, np.zeros(3))
    else:
        path.write_bytes(content)
    with _raises(ValueError, path):
        MS2Dataset(tree.root, "train", img_size=RAW_SIZE)


def test_stereo_and_rgb_keys(tree: Tree) -> None:
    mono = MS2Dataset(tree.root, "train", img_size=RAW_SIZE)[0]
    assert set(mono) == {"thermal", "rgb", "confidence", "depth", "baseline", "fx", "seq", "frame"}
    stereo = MS2Dataset(tree.root, "train", img_size=RAW_SIZE, stereo=True)[0]
    assert set(stereo) == set(mono) | {"thermal_right", "rgb_right", "confidence_right"}
    assert not torch.equal(stereo["thermal"], stereo["thermal_right"])
    # Without RGB no RGB file is needed at all.
    for seq in tree.splits["train"]:
        for side in ("img_left", "img_right"):
            for file in (tree.root / "sync_data" / seq / "rgb" / side).iterdir():
                file.unlink()
    thermal_only = MS2Dataset(tree.root, "train", img_size=RAW_SIZE, stereo=True, with_rgb=False)[0]
    assert set(thermal_only) == {"thermal", "thermal_right", "depth", "baseline", "fx", "seq", "frame"}


def test_default_collate_batches_items(tree: Tree) -> None:
    loader = torch.utils.data.DataLoader(MS2Dataset(tree.root, "train", img_size=RAW_SIZE), batch_size=4)
    batch = next(iter(loader))
    assert batch["thermal"].shape == (4, 3, *RAW_SIZE) and batch["depth"].shape == (4, 1, *RAW_SIZE)
    assert batch["confidence"].shape == batch["fx"].shape == batch["baseline"].shape == (4,)
    assert batch["frame"] == ["000000", "000001", "000002", "000000"]


# --------------------------------------------------------------------------------------------- augmentation


def test_adjust_thermal_formula_and_normalization_invariance() -> None:
    raw = torch.tensor(np.random.default_rng(0).uniform(3000, 6000, size=(1, 7, 9)))
    out = transforms.adjust_thermal(raw, 250.0, 1.3)
    mean = raw.numpy().mean()
    np.testing.assert_allclose(out.numpy(), (raw.numpy() - mean) * 1.3 + mean + 250.0)
    clipped = transforms.adjust_thermal(raw, 20000.0, 1.0)
    assert torch.all(clipped == 2**14)
    # The per-image percentile min-max undoes positive affine changes of the counts (as in MSCRF).
    np.testing.assert_allclose(
        transforms.normalize_thermal(out).numpy(), transforms.normalize_thermal(raw).numpy(), atol=1e-5
    )


def _edge_tree(root: Path, size: tuple[int, int] = (16, 40), frames: int = 6) -> None:
    """A tree whose thermal, RGB and depth all have a vertical edge at column 15 (cold/near | hot/far)."""
    H, W = size
    cols = np.arange(W)[None, :].repeat(H, axis=0)
    thermal = np.where(cols < 15, 3500, 5500).astype(np.uint16)
    rgb = np.repeat(np.where(cols < 15, 20, 230).astype(np.uint8)[..., None], 3, axis=-1)
    depth = np.where(cols < 15, 10 * 256, 20 * 256).astype(np.uint16)
    depth[:, 30:] = 0
    for split in layout.SPLITS:
        (root / f"{split}_list.txt").write_text("_seq\n")
    sync = root / "sync_data" / "_seq"
    sync.mkdir(parents=True)
    np.save(sync / "calib.npy", np.array(_calib(), dtype=object), allow_pickle=True)
    for i in range(frames):
        for side in ("img_left", "img_right"):
            _save(sync / "thr" / side / f"{i:06d}.png", thermal)
            _save(sync / "rgb" / side / f"{i:06d}.png", rgb)
        _save(root / "proj_depth" / "_seq" / "thr" / "depth_filtered" / f"{i:06d}.png", depth)


def _edge_column(row: torch.Tensor) -> float:
    """Sub-pixel column where a 1-D profile crosses the middle of its range."""
    row = row.double()
    level = (row.max() + row.min()) / 2
    above = (row > level).numpy()
    k = int(np.argmax(above != above[0]))  # first index on the other side
    a, b = row[k - 1].item(), row[k].item()
    return k - 1 + (level.item() - a) / (b - a)


def test_augmentation_is_consistent_across_thermal_rgb_and_depth(tmp_path: Path) -> None:
    _edge_tree(tmp_path)
    plain = MS2Dataset(tmp_path, "train", img_size=(16, 40))
    augmented = MS2Dataset(tmp_path, "train", img_size=(16, 40), augment=True, seed=3)
    flips, zooms = 0, []
    for epoch in range(4):
        augmented.set_epoch(epoch)
        for index in range(len(augmented)):
            item = augmented[index]
            zoom = item["fx"].item() / plain[index]["fx"].item()
            assert 1.0 <= zoom <= 1.16
            zooms.append(zoom)
            edges = [_edge_column(item[key][0, 8]) for key in ("thermal", "rgb")]
            depth_row = item["depth"][0, 8]
            near_is_left = bool(depth_row[0] == 10.0)
            flips += not near_is_left
            depth_edge = _edge_column(torch.where(depth_row > 0, depth_row, 20.0))
            # The three modalities keep their edge at the same column (nearest vs bilinear: within a pixel).
            assert abs(edges[0] - edges[1]) < 0.05
            assert abs(edges[0] - depth_edge) <= 1.0
            # Thermal is cold where depth is near: a flip flipped all of them.
            assert (item["thermal"][0, 8, 0] < 0) == near_is_left
            assert (item["rgb"][0, 8, 0] < 0) == near_is_left
            # Zoom resamples depth by nearest neighbour: no value is invented.
            assert set(item["depth"].unique().tolist()) <= {0.0, 10.0, 20.0}
    assert 0 < flips < len(zooms)  # both flipped and unflipped items occur
    assert max(zooms) > 1.05 and len(set(zooms)) > 1


def test_zoom_scales_fx_with_the_edge_position(tmp_path: Path) -> None:
    """After a zoom about any crop window, distances between image features grow by the fx factor."""
    _edge_tree(tmp_path, size=(16, 80))
    plain = MS2Dataset(tmp_path, "train", img_size=(16, 80), stereo=True)[0]
    dataset = MS2Dataset(tmp_path, "train", img_size=(16, 80), stereo=True, augment=True, seed=0)
    for epoch in range(6):
        dataset.set_epoch(epoch)
        item = dataset[0]
        zoom = item["fx"].item() / plain["fx"].item()
        # The distance from the depth edge (col 15) to the start of the missing region (col 30) scales by zoom.
        row = item["depth"][0, 8].numpy()
        first_far = int(np.argmax(row == 20.0))
        first_missing = first_far + int(np.argmax(row[first_far:] == 0.0))
        assert first_missing - first_far == pytest.approx(15 * zoom, abs=1.0)


def test_stereo_augmentation_never_flips(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _edge_tree(tmp_path)
    monkeypatch.setattr(ms2, "ZOOM_RANGE", (1.0, 1.0))  # isolate the flip
    plain = MS2Dataset(tmp_path, "train", img_size=(16, 40), stereo=True)
    for stereo in (True, False):
        dataset = MS2Dataset(tmp_path, "train", img_size=(16, 40), stereo=stereo, augment=True, seed=1)
        # Brightness and contrast change the float32 normalized values by rounding only (< 1e-5).
        same = [torch.allclose(dataset[i]["thermal"], plain[i]["thermal"], atol=1e-5) for i in range(len(dataset))]
        if stereo:
            assert all(same)
            assert torch.allclose(dataset[0]["thermal_right"], plain[0]["thermal_right"], atol=1e-5)
        else:
            assert not all(same)


def test_augmentation_is_reproducible(tmp_path: Path) -> None:
    _edge_tree(tmp_path)
    first = MS2Dataset(tmp_path, "train", img_size=(16, 40), augment=True, seed=5)
    second = MS2Dataset(tmp_path, "train", img_size=(16, 40), augment=True, seed=5)
    fx = [first[i]["fx"].item() for i in range(len(first))]
    assert fx == [second[i]["fx"].item() for i in range(len(second))]
    second.set_epoch(1)
    assert fx != [second[i]["fx"].item() for i in range(len(second))]
    # Unseeded: drawn from torch's default generator, so torch.manual_seed reproduces it.
    unseeded = MS2Dataset(tmp_path, "train", img_size=(16, 40), augment=True)
    torch.manual_seed(0)
    run1 = [unseeded[i]["fx"].item() for i in range(len(unseeded))]
    torch.manual_seed(0)
    run2 = [unseeded[i]["fx"].item() for i in range(len(unseeded))]
    assert run1 == run2 and len(set(run1)) > 1


def test_augmentation_is_reproducible_through_dataloader_workers(tmp_path: Path) -> None:
    _edge_tree(tmp_path)
    dataset = MS2Dataset(tmp_path, "train", img_size=(16, 40), augment=True)

    def run() -> list[float]:
        torch.manual_seed(123)
        loader = torch.utils.data.DataLoader(dataset, batch_size=2, num_workers=2, shuffle=True)
        return [v for batch in loader for v in batch["fx"].tolist()]

    assert run() == run()


# --------------------------------------------------------------------------------------------- errors


def _raises(exception: type[Exception], path: Path):
    return pytest.raises(exception, match=re.escape(str(path)))


def test_missing_split_file_names_it(tree: Tree) -> None:
    path = tree.root / "val_list.txt"
    path.unlink()
    with _raises(FileNotFoundError, path):
        MS2Dataset(tree.root, "val", img_size=RAW_SIZE)


def test_empty_split_file_names_it(tree: Tree) -> None:
    path = tree.root / "val_list.txt"
    path.write_text("\n  \n")
    with _raises(ValueError, path):
        MS2Dataset(tree.root, "val", img_size=RAW_SIZE)


def test_listed_sequence_that_is_absent_is_named(tree: Tree) -> None:
    (tree.root / "val_list.txt").write_text(tree.seq("val") + "\n_2021-09-09-09-09-09\n")
    with _raises(FileNotFoundError, tree.root / "sync_data" / "_2021-09-09-09-09-09"):
        MS2Dataset(tree.root, "val", img_size=RAW_SIZE)


def test_sequence_without_frames_is_named(tree: Tree) -> None:
    folder = tree.root / "sync_data" / tree.seq("val") / "thr" / "img_left"
    for file in folder.iterdir():
        file.unlink()
    with _raises(ValueError, folder):
        MS2Dataset(tree.root, "val", img_size=RAW_SIZE)


def test_missing_calibration_is_named(tree: Tree) -> None:
    path = tree.root / "sync_data" / tree.seq("val") / "calib.npy"
    path.unlink()
    with _raises(FileNotFoundError, path):
        MS2Dataset(tree.root, "val", img_size=RAW_SIZE)


@pytest.mark.parametrize(
    ("relative", "stereo"),
    [
        ("sync_data/{seq}/rgb/img_left/000001.png", False),
        ("sync_data/{seq}/thr/img_right/000001.png", True),
        ("sync_data/{seq}/rgb/img_right/000001.png", True),
        ("proj_depth/{seq}/thr/depth_filtered/000001.png", False),
    ],
)
def test_missing_frame_file_is_named(tree: Tree, relative: str, stereo: bool) -> None:
    path = tree.root / relative.format(seq=tree.seq())
    path.unlink()
    with _raises(FileNotFoundError, path):
        MS2Dataset(tree.root, "train", img_size=RAW_SIZE, stereo=stereo)
    if not stereo and "rgb" in relative:
        MS2Dataset(tree.root, "train", img_size=RAW_SIZE, with_rgb=False)  # not needed without RGB


def test_missing_ground_truth_folder_is_named(tree: Tree) -> None:
    with _raises(FileNotFoundError, tree.root / "proj_depth" / tree.seq() / "thr" / "depth_clean"):
        MS2Dataset(tree.root, "train", img_size=RAW_SIZE, depth_folder="depth_clean")


def test_file_removed_after_construction_is_named_at_load(tree: Tree) -> None:
    dataset = MS2Dataset(tree.root, "train", img_size=RAW_SIZE)
    path = dataset.paths(0)["depth"]
    path.unlink()
    with _raises(FileNotFoundError, path):
        dataset[0]


@pytest.mark.parametrize("damage", ["garbage", "truncated"])
@pytest.mark.parametrize("key", ["thermal", "rgb", "depth"])
def test_unreadable_png_is_named(tree: Tree, key: str, damage: str) -> None:
    dataset = MS2Dataset(tree.root, "train", img_size=RAW_SIZE)
    path = dataset.paths(0)[key]
    data = path.read_bytes()
    path.write_bytes(b"not a png at all, just text" if damage == "garbage" else data[: len(data) // 2])
    with _raises(ValueError, path):
        dataset[0]


@pytest.mark.parametrize(
    ("key", "array", "found"),
    [
        ("thermal", np.full(RAW_SIZE, 200, dtype=np.uint8), "8-bit greyscale"),
        ("thermal", np.full((*RAW_SIZE, 3), 200, dtype=np.uint8), "8-bit RGB"),
        ("depth", np.full(RAW_SIZE, 200, dtype=np.uint8), "8-bit greyscale"),
        ("rgb", np.full(RGB_SIZE, 4000, dtype=np.uint16), "16-bit greyscale"),
        ("rgb", np.full(RGB_SIZE, 200, dtype=np.uint8), "8-bit greyscale"),
    ],
)
def test_unexpected_bit_depth_is_named(tree: Tree, key: str, array: np.ndarray, found: str) -> None:
    dataset = MS2Dataset(tree.root, "train", img_size=RAW_SIZE)
    path = dataset.paths(0)[key]
    _save(path, array)
    with pytest.raises(ValueError, match=re.escape(str(path)) + ".*" + found):
        dataset[0]


def test_read_png_returns_documented_dtypes(tree: Tree) -> None:
    paths = MS2Dataset(tree.root, "train", img_size=RAW_SIZE).paths(0)
    thermal, rgb, depth = (png.read_png(paths[k], k) for k in ("thermal", "rgb", "depth"))
    assert thermal.dtype == np.uint16 and thermal.shape == RAW_SIZE
    assert rgb.dtype == np.uint8 and rgb.shape == (*RGB_SIZE, 3)
    np.testing.assert_array_equal(depth, tree.depth[(tree.seq(), "000000")])
    with pytest.raises(ValueError, match="kind must be one of"):
        png.read_png(paths["rgb"], "nir")


def test_bad_arguments_are_rejected(tree: Tree) -> None:
    with pytest.raises(ValueError, match="img_size"):
        MS2Dataset(tree.root, "train", img_size=(0, 10))
    with pytest.raises(ValueError, match="depth_folder"):
        MS2Dataset(tree.root, "train", depth_folder="")
    with pytest.raises(IndexError):
        MS2Dataset(tree.root, "val", img_size=RAW_SIZE)[5]


# ------------------------------------------------------------------------------------ sizes, calib, split files


def _replace_png(path: Path, array: np.ndarray) -> None:
    path.unlink()
    _save(path, array)


@pytest.mark.parametrize(
    ("relative", "array", "stereo"),
    [
        ("proj_depth/{seq}/thr/depth_filtered/000001.png", np.full((4, 6), 2560, dtype=np.uint16), False),
        ("proj_depth/{seq}/thr/depth_filtered/000001.png", np.full((8, 8), 2560, dtype=np.uint16), False),
        ("sync_data/{seq}/thr/img_right/000001.png", np.full((4, 6), 4000, dtype=np.uint16), True),
        ("sync_data/{seq}/thr/img_left/000001.png", np.full((1, 1), 4000, dtype=np.uint16), False),
        ("sync_data/{seq}/rgb/img_left/000001.png", np.full((3, 5, 3), 100, dtype=np.uint8), False),
        ("sync_data/{seq}/rgb/img_right/000001.png", np.full((*RAW_SIZE, 3), 100, dtype=np.uint8), True),
    ],
)
def test_a_file_of_another_size_than_its_modality_is_named_with_both_sizes(
    tree: Tree, relative: str, array: np.ndarray, stereo: bool
) -> None:
    dataset = MS2Dataset(tree.root, "train", img_size=(16, 24), stereo=stereo)
    dataset[0]  # frame 000000 is fine
    path = tree.root / relative.format(seq=tree.seq())
    _replace_png(path, array)
    expected = RGB_SIZE if "rgb" in relative else RAW_SIZE
    found = f"{array.shape[1]}x{array.shape[0]}"
    with pytest.raises(ValueError, match=re.escape(str(path)) + f" is {found}.*{expected[1]}x{expected[0]}"):
        dataset[1]


def test_calibration_of_another_image_size_is_refused(tree: Tree) -> None:
    """A sequence of 1 x 1 thermal frames with a calibration of 12 x 8 images would scale fx by 80 (issue 11: fx
    3877.9 instead of 48.5): the principal point outside the image names the calibration and the size."""
    seq = tree.seq()
    for folder in (
        "sync_data/{seq}/thr/img_left",
        "sync_data/{seq}/thr/img_right",
        "proj_depth/{seq}/thr/depth_filtered",
    ):
        for path in (tree.root / folder.format(seq=seq)).iterdir():
            _replace_png(path, np.full((1, 1), 4000, dtype=np.uint16))
    with pytest.raises(ValueError, match=re.escape(str(tree.root / "sync_data" / seq / "calib.npy")) + ".*1x1"):
        MS2Dataset(tree.root, "train", img_size=(32, 80))


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("K_thrL", np.array([[np.inf, 0, CX], [0, FX, CY], [0, 0, 1]]), "non-finite"),
        ("K_thrL", np.array([[np.nan, 0, CX], [0, FX, CY], [0, 0, 1]]), "non-finite"),
        ("T_thrR", np.array([-np.inf, 0.0, 0.0]), "non-finite"),
        ("K_thrL", np.array([["387.7", "0", "5.6"], ["0", "387.7", "4.7"], ["0", "0", "1"]]), "dtype <U5"),
        ("K_thrL", "not a matrix", "dtype <U12"),
        ("T_thrR", np.array([None, 0.0, 0.0], dtype=object), "dtype object"),
        ("T_thrR", np.array([-303.9 + 1j, 0, 0]), "dtype complex128"),
        ("T_thrR", np.array([True, False, False]), "dtype bool"),
    ],
)
def test_calibration_values_that_are_not_finite_numbers_are_refused(
    tree: Tree, key: str, value: object, message: str
) -> None:
    path = tree.root / "sync_data" / tree.seq() / "calib.npy"
    calib = _calib()
    calib[key] = value
    np.save(path, np.array(calib, dtype=object), allow_pickle=True)
    with pytest.raises(ValueError, match=re.escape(str(path)) + f".*{key}.*{re.escape(message)}"):
        MS2Dataset(tree.root, "train", img_size=RAW_SIZE)


def test_a_sequence_listed_twice_is_refused_with_both_lines(tree: Tree) -> None:
    path = tree.root / "train_list.txt"
    a, b = tree.splits["train"]
    path.write_text(f"{a}\n{b}\n\n {a} \n")
    with pytest.raises(ValueError, match=re.escape(str(path)) + f".*{a}.*twice.*lines 1 and 4"):
        MS2Dataset(tree.root, "train", img_size=RAW_SIZE)


def test_split_file_with_a_utf8_bom_is_read(tree: Tree) -> None:
    path = tree.root / "train_list.txt"
    path.write_bytes(b"\xef\xbb\xbf" + "\r\n".join(tree.splits["train"]).encode())
    assert MS2Dataset(tree.root, "train", img_size=RAW_SIZE).sequences == tree.splits["train"]


@pytest.mark.parametrize("content", ["_2021-08-06-10-59-33\n".encode("utf-16"), b"_2021-08-06-\xe9t\xe9\n"])
def test_split_file_that_is_not_utf8_is_named(tree: Tree, content: bytes) -> None:
    path = tree.root / "train_list.txt"
    path.write_bytes(content)
    with pytest.raises(ValueError, match=re.escape(str(path)) + " is not UTF-8"):
        MS2Dataset(tree.root, "train", img_size=RAW_SIZE)


@pytest.mark.parametrize("name", ["000003.PNG", "000003.Png", ".png", ".PNG"])
def test_frame_file_with_an_upper_case_or_no_name_is_refused_by_name(tree: Tree, name: str) -> None:
    folder = tree.root / "sync_data" / tree.seq() / "thr" / "img_left"
    (folder / name).write_bytes((folder / "000000.png").read_bytes())
    with pytest.raises(ValueError, match=re.escape(str(folder / name)) + " is not named NNNNNN.png"):
        MS2Dataset(tree.root, "train", img_size=RAW_SIZE)
    (folder / name).unlink()
    (folder / "notes.txt").write_text("other files are ignored")
    assert len(MS2Dataset(tree.root, "train", img_size=RAW_SIZE)) == 6


# --------------------------------------------------------------------------------------------- speed paths


from bench_reader import reference_item  # the previous float64 reader, kept as the reference  # noqa: E402


def _grey_levels(x: torch.Tensor) -> torch.Tensor:
    std, mean = (
        torch.tensor(transforms.IMAGENET_STD).view(3, 1, 1),
        torch.tensor(transforms.IMAGENET_MEAN).view(3, 1, 1),
    )
    return (x.double() * std + mean) * 255


@pytest.mark.parametrize("img_size", [RAW_SIZE, (6, 9), (10, 16), (3, 4)])
def test_reader_equals_the_previous_float64_reader(tree: Tree, img_size: tuple[int, int]) -> None:
    """The same operations in float32: within 1e-5 (thermal, normalized units), exactly (depth, fx, baseline); the
    RGB resize is uint8 to uint8: within one grey level, and the confidence within 1e-3."""
    dataset = MS2Dataset(tree.root, "train", img_size=img_size, stereo=True)
    for index in range(len(dataset)):
        new, old = dataset[index], reference_item(dataset, index)
        assert set(new) == set(old)
        for key in ("thermal", "thermal_right"):
            torch.testing.assert_close(new[key], old[key], atol=1e-5, rtol=0)
        for key in ("depth", "fx", "baseline"):
            assert torch.equal(new[key], old[key]), key
        for key in ("rgb", "rgb_right"):
            assert (_grey_levels(new[key]) - _grey_levels(old[key])).abs().max() <= 1.0 + 1e-4
            suffix = key.removeprefix("rgb")
            assert new["confidence" + suffix].item() == pytest.approx(old["confidence" + suffix].item(), abs=1e-3)


def test_augmented_reader_keeps_the_previous_draws(tmp_path: Path) -> None:
    """The same seed gives the same brightness, contrast, flip, zoom and crop as the previous reader: at the PNG
    size (one resample in both) thermal within 1e-5, depth and fx exactly; the RGB, resampled once instead of
    twice, differs where the old double resample blurred (measured in docs/ms2.md)."""
    tree = Tree(tmp_path, frames=6)
    for stereo in (False, True):
        dataset = MS2Dataset(tree.root, "train", img_size=RAW_SIZE, stereo=stereo, augment=True, seed=4)
        for epoch in range(2):
            dataset.set_epoch(epoch)
            for index in range(len(dataset)):
                new, old = dataset[index], reference_item(dataset, index)
                assert torch.equal(new["fx"], old["fx"]) and torch.equal(new["depth"], old["depth"])
                torch.testing.assert_close(new["thermal"], old["thermal"], atol=1e-5, rtol=0)
                assert (_grey_levels(new["rgb"]) - _grey_levels(old["rgb"])).abs().mean() < 40


@pytest.mark.parametrize(
    ("stereo", "augment", "img_size"),
    [(False, False, (10, 16)), (False, False, RAW_SIZE), (False, True, (10, 16)), (True, True, (10, 16))],
)
def test_device_preprocessing_equals_the_worker_side(
    tree: Tree, stereo: bool, augment: bool, img_size: tuple[int, int]
) -> None:
    options = dict(img_size=img_size, stereo=stereo, augment=augment, seed=2)
    worker = MS2Dataset(tree.root, "train", **options)
    device = MS2Dataset(tree.root, "train", preprocess="device", **options)
    raw = torch.utils.data.default_collate([device[i] for i in range(4)])
    assert raw["thermal"].shape == (4, 1, *img_size) and raw["thermal"].dtype == torch.float32
    assert raw["rgb"].dtype == torch.uint8 and "confidence" not in raw
    batch = transforms.preprocess_batch(raw)  # the training device here is the CPU
    expected = torch.utils.data.default_collate([worker[i] for i in range(4)])
    assert set(batch) == set(expected)
    for key, value in expected.items():
        if isinstance(value, torch.Tensor):
            assert batch[key].dtype == value.dtype and batch[key].shape == value.shape, key
            torch.testing.assert_close(batch[key], value, atol=1e-5, rtol=0)
        else:
            assert batch[key] == value


def test_preprocess_batch_refuses_a_worker_side_batch(tree: Tree) -> None:
    batch = torch.utils.data.default_collate([MS2Dataset(tree.root, "train", img_size=RAW_SIZE)[0]])
    with pytest.raises(ValueError, match="preprocess='device'"):
        transforms.preprocess_batch(batch)
    with pytest.raises(ValueError, match="preprocess must be one of"):
        MS2Dataset(tree.root, "train", preprocess="gpu")


@pytest.mark.parametrize("shape", [(1, 1), (1, 2), (3, 3), (7, 11), (64, 160)])
def test_thermal_normalization_equals_numpy_percentiles(shape: tuple[int, int]) -> None:
    rng = np.random.default_rng(sum(shape))
    raw = rng.uniform(0, 5000, size=shape).astype(np.float32)
    raw[0, 0] = raw.flat[-1]  # a tie
    x = raw.astype(np.float64)
    low, high = np.percentile(x, [1, 99])
    clipped = np.clip(x, low, high)
    span = clipped.max() - clipped.min()
    unit = (clipped - clipped.min()) / span if span > 0 else np.zeros_like(x)
    expected = (unit - 0.45) / 0.225
    np.testing.assert_allclose(transforms.normalize_thermal_np(raw), expected, atol=1e-5)
    counts = np.round(raw).astype(np.uint16)  # integer counts (an image at the PNG size): the lookup-table path
    c = counts.astype(np.float64)
    low_c, high_c = np.percentile(c, [1, 99])
    clipped_c = np.clip(c, low_c, high_c)
    span_c = clipped_c.max() - clipped_c.min()
    unit_c = (clipped_c - clipped_c.min()) / span_c if span_c > 0 else np.zeros_like(c)
    np.testing.assert_allclose(transforms._normalize_counts_np(counts), (unit_c - 0.45) / 0.225, atol=1e-6)
    batch = transforms.normalize_thermal_batch(torch.from_numpy(np.stack([raw, raw[::-1].copy()]))[:, None])
    np.testing.assert_allclose(batch[0, 0].numpy(), expected, atol=1e-5)
    assert batch.shape == (2, 3, *shape)


def test_set_epoch_reaches_persistent_workers(tmp_path: Path) -> None:
    _edge_tree(tmp_path)
    dataset = MS2Dataset(tmp_path, "train", img_size=(16, 40), augment=True, seed=7)
    loader = torch.utils.data.DataLoader(dataset, batch_size=3, num_workers=1, persistent_workers=True)
    seen = []
    for epoch in range(2):
        dataset.set_epoch(epoch)
        seen.append([v for batch in loader for v in batch["fx"].tolist()])
    expected = []
    for epoch in range(2):
        dataset.set_epoch(epoch)
        expected.append([dataset[i]["fx"].item() for i in range(len(dataset))])
    assert seen == expected and seen[0] != seen[1]


@pytest.mark.parametrize(
    "values",
    [
        np.array([5.0]),
        np.array([2.0, 1.0]),
        np.full(1000, 7.25),
        np.r_[np.zeros(900), np.ones(100) * 1e4],  # two values: most bins empty
        np.random.default_rng(1).normal(-300, 50, 5000),  # negative counts (a shift by the minimum)
        np.random.default_rng(2).integers(0, 30, 4096).astype(float),  # heavy ties
        np.r_[np.random.default_rng(3).uniform(0, 1, 2000), [1e9]],  # one outlier: everything in bin 0
    ],
)
@pytest.mark.parametrize("bins", [4096, 2**16 + 1])  # OpenCV's histogram of uint16 indices; np.bincount above
def test_histogram_select_equals_the_sorted_order(values: np.ndarray, bins: int) -> None:
    flat = values.astype(np.float32)
    ranks = sorted({0, flat.size // 3, flat.size - 1, min(1, flat.size - 1)})
    assert transforms._order_statistics(flat, ranks, bins=bins) == [float(np.sort(flat)[r]) for r in ranks]
