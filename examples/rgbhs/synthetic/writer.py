"""Write a synthetic dataset in exactly the MS^2 layout, with scenes whose depth can be learned.

Every frame is a small street scene ray-cast with numpy: a ground plane at the thermal camera's height (jittered per
frame) and a few axis-aligned boxes (cars, pedestrians, buildings) standing on it at random positions and sizes. The
same scene is rendered by four pinhole cameras laid out as the MS^2 rig:

- the thermal stereo pair (left = the world frame, right shifted by the 0.3039 m baseline, rectified), 16-bit PNGs of
  raw counts around 3000-6000: a smooth temperature per object with a vertical gradient, a face offset, a mild
  distance falloff, a faint surface texture (fixed in world coordinates, so the two views agree; its fine 0.2-0.25 m
  component is what stereo matching can lock onto) and sensor noise;
- the RGB stereo pair, a separate rig about 0.66 m and a few degrees away from the thermal one (so RGB is not
  pixel-aligned with thermal, as in MS^2), 8-bit PNGs: textured road, lane markings, grass, coloured boxes with
  windows or stripes, Lambertian sun light; ``night`` is dark and low-contrast (headlights only), ``rain`` overcast,
  hazy, streaked and blurred.

The ground truth is the exact z depth of the left thermal camera (``proj_depth/<seq>/thr/depth_filtered``, uint16
metres * 256), with lidar-like holes: sky, beyond ``max_depth``, and random dropout. The right thermal view is the
same scene seen from the right camera, so ``disparity = baseline * fx / depth`` holds between the views.

Splits: train 8 sequences (a day/night/rain mix), val 3 (one of each), test_day, test_night and test_rainy 3 each.
Everything is deterministic given ``seed`` (one generator per frame, so frames do not depend on each other).

Example:
    >>> import tempfile
    >>> info = write_synthetic_ms2(tempfile.mkdtemp(), thermal_size=(32, 80), rgb_size=(48, 152), frames_per_seq=2)
    >>> sorted(p.name for p in info.root.glob("*_list.txt"))
    ['test_day_list.txt', 'test_night_list.txt', 'test_rainy_list.txt', 'train_list.txt', 'val_list.txt']
    >>> len(info.splits["train"]), info.conditions[info.splits["test_night"][0]]
    (8, 'night')

Command line::

    python examples/synthetic_ms2.py OUT_DIR --thermal-size 128 320 --rgb-size 192 612 --frames-per-seq 10
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from rgbhs.synthetic.render import encode_depth, render_rgb, render_thermal
from rgbhs.synthetic.scene import (
    SPLIT_CONDITIONS,
    THERMAL_LEVELS,
    Rig,
    Scene,
    cast_rays,
    check_size,
    make_rig,
    rig_calibration,
    sample_scene,
)


@dataclass
class SyntheticMS2:
    """What ``write_synthetic_ms2`` wrote: the root, the sequences of each split, each sequence's condition and frame
    names, the rig, and every frame's ``Scene`` (keyed by ``(seq, frame)``) for tests and inspection."""

    root: Path
    splits: dict[str, list[str]]
    conditions: dict[str, str]
    frames: dict[str, list[str]]
    rig: Rig
    scenes: dict[tuple[str, str], Scene]


def _sequence_name(rng: np.random.Generator, number: int, condition: str) -> str:
    """``_YYYY-MM-DD-HH-MM-SS`` as MS^2; a different day per sequence keeps names unique, hours match the condition."""
    hour = int(rng.integers(20, 24)) if condition == "night" else int(rng.integers(9, 17))
    when = dt.datetime(2021, 8, 1) + dt.timedelta(
        days=number, hours=hour, minutes=int(rng.integers(60)), seconds=int(rng.integers(60))
    )
    return when.strftime("_%Y-%m-%d-%H-%M-%S")


def _save_png(path: Path, array: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    # compress_level 1: a few times faster than the default and only slightly larger files.
    Image.fromarray(array).save(path, compress_level=1)


def write_synthetic_ms2(
    root: str | os.PathLike[str],
    *,
    seed: int = 0,
    thermal_size: Sequence[int] = (256, 640),
    rgb_size: Sequence[int] = (384, 1224),
    frames_per_seq: int | Mapping[str, int] = 10,
    num_boxes: tuple[int, int] = (2, 7),
    thermal_noise: float = 12.0,
    depth_dropout: float = 0.3,
    max_depth: float = 80.0,
    depth_folder: str = "depth_filtered",
) -> SyntheticMS2:
    """Write a synthetic MS^2 tree under ``root`` (created if needed) and describe it.

    Args:
        root: output folder; existing files of the same names are overwritten.
        seed: everything written is a function of the seed and the arguments.
        thermal_size: ``(H, W)`` of the thermal images and the depth ground truth (MS^2: 256 x 640).
        rgb_size: ``(H, W)`` of the RGB images (MS^2: 384 x 1224).
        frames_per_seq: frames per sequence, one int or a dict by split name (splits left out get 10).
            The reader keeps every 3rd val frame and every 10th test frame by default.
        num_boxes: (min, max) boxes per frame.
        thermal_noise: std of the thermal sensor noise in counts (0 for noise-free images).
        depth_dropout: fraction of valid ground-truth pixels dropped at random (lidar sparsity).
        max_depth: ground truth beyond this depth (m) is missing, as a lidar's range.
        depth_folder: the ground-truth folder name under ``proj_depth/<seq>/thr/``.

    Returns:
        A ``SyntheticMS2`` with the root, splits, conditions, frame names, rig and scenes.
    """
    root = Path(root)
    thermal_size = check_size(thermal_size, "thermal_size")
    rgb_size = check_size(rgb_size, "rgb_size")
    if isinstance(frames_per_seq, Mapping):
        unknown = set(frames_per_seq) - set(SPLIT_CONDITIONS)
        if unknown:
            raise ValueError(f"frames_per_seq has unknown splits {sorted(unknown)}; splits: {tuple(SPLIT_CONDITIONS)}")
        counts = {split: int(frames_per_seq.get(split, 10)) for split in SPLIT_CONDITIONS}
    else:
        counts = {split: int(frames_per_seq) for split in SPLIT_CONDITIONS}
    if min(counts.values()) < 1:
        raise ValueError(f"frames_per_seq must be >= 1 for every split, got {counts}")
    if thermal_noise < 0:
        raise ValueError(f"thermal_noise must be >= 0, got {thermal_noise}")
    if not 0.0 <= depth_dropout < 1.0:
        raise ValueError(f"depth_dropout must be in [0, 1), got {depth_dropout}")
    if not max_depth > 0:
        raise ValueError(f"max_depth must be positive, got {max_depth}")
    if not (len(num_boxes) == 2 and 0 <= num_boxes[0] <= num_boxes[1]):
        raise ValueError(f"num_boxes must be (min, max) with 0 <= min <= max, got {num_boxes!r}")

    rig = make_rig(thermal_size, rgb_size)
    calib = rig_calibration(rig)
    names_rng = np.random.default_rng([seed, 7919])
    info = SyntheticMS2(root=root, splits={}, conditions={}, frames={}, rig=rig, scenes={})
    number = 0
    root.mkdir(parents=True, exist_ok=True)
    for split_index, (split, conditions) in enumerate(SPLIT_CONDITIONS.items()):
        info.splits[split] = []
        for seq_index, condition in enumerate(conditions):
            seq = _sequence_name(names_rng, number, condition)
            number += 1
            info.splits[split].append(seq)
            info.conditions[seq] = condition
            seq_rng = np.random.default_rng([seed, split_index, seq_index])
            sky_t, ground_t = THERMAL_LEVELS[condition]
            sky_t += float(seq_rng.uniform(-100, 100))
            ground_t += float(seq_rng.uniform(-250, 250))
            sync = root / "sync_data" / seq
            sync.mkdir(parents=True, exist_ok=True)
            np.save(sync / "calib.npy", np.array(calib, dtype=object), allow_pickle=True)
            frames = [f"{i:06d}" for i in range(counts[split])]
            info.frames[seq] = frames
            for frame_index, frame in enumerate(frames):
                rng = np.random.default_rng([seed, split_index, seq_index, frame_index])
                scene = sample_scene(
                    rng,
                    condition,
                    rig.thr_left,
                    num_boxes=num_boxes,
                    sky_temperature=sky_t,
                    ground_temperature=ground_t,
                )
                info.scenes[(seq, frame)] = scene
                left = cast_rays(scene, rig.thr_left)
                name = f"{frame}.png"
                _save_png(
                    sync / "thr" / "img_left" / name,
                    render_thermal(scene, rig.thr_left, left, rng, noise=thermal_noise),
                )
                right = cast_rays(scene, rig.thr_right)
                _save_png(
                    sync / "thr" / "img_right" / name,
                    render_thermal(scene, rig.thr_right, right, rng, noise=thermal_noise),
                )
                for side, camera in (("img_left", rig.rgb_left), ("img_right", rig.rgb_right)):
                    _save_png(sync / "rgb" / side / name, render_rgb(scene, camera, cast_rays(scene, camera), rng))
                depth = encode_depth(left, rng, max_depth=max_depth, dropout=depth_dropout)
                _save_png(root / "proj_depth" / seq / "thr" / depth_folder / name, depth)
        (root / f"{split}_list.txt").write_text("".join(f"{seq}\n" for seq in info.splits[split]), encoding="utf-8")
    return info


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: write a synthetic MS^2 tree and print what was written."""
    parser = argparse.ArgumentParser(description="Write a synthetic dataset in the MS^2 layout.")
    parser.add_argument("root", type=Path, help="output folder")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--thermal-size", type=int, nargs=2, default=(256, 640), metavar=("H", "W"))
    parser.add_argument("--rgb-size", type=int, nargs=2, default=(384, 1224), metavar=("H", "W"))
    parser.add_argument("--frames-per-seq", type=int, default=10)
    parser.add_argument("--thermal-noise", type=float, default=12.0, help="sensor noise std, raw counts")
    parser.add_argument("--depth-dropout", type=float, default=0.3)
    args = parser.parse_args(argv)
    start = time.perf_counter()
    info = write_synthetic_ms2(
        args.root,
        seed=args.seed,
        thermal_size=tuple(args.thermal_size),
        rgb_size=tuple(args.rgb_size),
        frames_per_seq=args.frames_per_seq,
        thermal_noise=args.thermal_noise,
        depth_dropout=args.depth_dropout,
    )
    frames = sum(len(f) for f in info.frames.values())
    print(
        f"wrote {frames} frames in {len(info.frames)} sequences to {info.root} in {time.perf_counter() - start:.1f} s"
    )
    for split, seqs in info.splits.items():
        print(f"  {split:<11} {', '.join(f'{s} ({info.conditions[s]})' for s in seqs)}")
    return 0
