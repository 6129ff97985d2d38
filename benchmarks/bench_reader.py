"""Speed of the MS^2 reader (examples/ms2.py) against the previous implementation and the PNG-decode floor.

On a tree at the real MS^2 sizes (640 x 256 16-bit thermal, 1224 x 384 RGB, uint16 depth) written by
``examples/synthetic_ms2.py``, per case (train / eval x mono / stereo; with RGB, as training with the teacher reads
it, and eval without RGB, as the evaluation reads it), interleaved item by item in one run:

- ``reference``: the previous reader, kept here as ``reference_item`` (Pillow decoding, float64 arithmetic, the RGB
  resized from float64 with antialiasing, augmentation as a second resize and crop, ``torch.quantile``);
- ``reader``: ``MS2Dataset`` (``preprocess="worker"``, network-ready items), with each PNG decoder: ``opencv``
  (the ``examples`` extra) and ``wuffs`` (``pywuffs``, the ``fast-png`` extra; its rows are left out when it is not
  installed);
- ``worker``: ``MS2Dataset(preprocess="device")``, the part the DataLoader workers run when ``--preprocess device``
  leaves the percentile clip, the normalization and the confidence to the training device (each decoder);
- ``decode``: the same PNGs read and decoded by that decoder and nothing else (the floor of a reader of these
  files with that decoder).

A reader's ratio to the decode floor is taken against its own decoder's floor.

One thread for torch and OpenCV (a DataLoader worker is one process on one core). Times are CPU time of the
process (user + system), so other load on the machine inflates them little. Printed: median CPU ms per item,
items/s of one worker, the ratios to the decode floor and to the reference (medians of per-item ratios), and the
workers needed for 100 and 300 items/s. Then the differences between the reader and the reference (and between the
device-side and the worker-side preprocessing), in the units of docs/ms2.md.

Usage::

    python benchmarks/bench_reader.py                      # writes a 24-frame tree in a temporary folder
    python benchmarks/bench_reader.py --root /tmp/ms2_real --items 24 --rounds 3
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from PIL import Image

import _examples  # noqa: F401  (examples/ on sys.path: the rgbhs package)
from _measure import machine_description
from rgbhs.data import layout, ms2, png, transforms
from rgbhs.data.ms2 import MS2Dataset
from rgbhs.synthetic.writer import write_synthetic_ms2
from thermo_distill.functional import luminance_confidence

FLOOR_GOAL, DEVICE_GOAL, SPEEDUP_GOAL = 1.6, 1.3, 2.5


# ------------------------------------------------------------------------------------------ the previous reader


def _read_png_pil(path: Path, kind: str) -> np.ndarray:
    with Image.open(path) as image:
        image.load()
        array = np.array(image)
    return np.ascontiguousarray(array[..., :3], dtype=np.uint8) if kind == "rgb" else array.astype(np.uint16)


def reference_item(dataset: MS2Dataset, index: int) -> dict[str, Any]:
    """The previous ``MS2Dataset.__getitem__`` (float64 throughout), verbatim but for the reads: the same files,
    calibration and augmentation draws (the dataset's own generator) as ``dataset[index]``."""
    seq, frame = dataset.samples[index]
    paths = dataset.paths(index)
    size = dataset.img_size
    raw = torch.from_numpy(_read_png_pil(paths["thermal"], "thermal").astype(np.float64))[None]
    raw_width = raw.shape[-1]
    thermal = {"thermal": transforms.resize_bilinear(raw, size)}
    if dataset.stereo:
        raw_right = torch.from_numpy(_read_png_pil(paths["thermal_right"], "thermal").astype(np.float64))[None]
        thermal["thermal_right"] = transforms.resize_bilinear(raw_right, size)
    rgb = {}
    for key in ("rgb", "rgb_right"):
        if key in paths:
            image = torch.from_numpy(_read_png_pil(paths[key], "rgb")).permute(2, 0, 1).to(torch.float64)
            rgb[key] = transforms.resize_bilinear(image, size, antialias=True).clamp(0.0, 255.0)
    depth = torch.from_numpy(_read_png_pil(paths["depth"], "depth").astype(np.float64))[None] / layout.DEPTH_SCALE
    depth = transforms.resize_nearest(depth, size)
    baseline, fx_raw = dataset.calib[seq]
    fx = fx_raw * size[1] / raw_width
    if dataset.augment:
        thermal, rgb, depth, zoom = _reference_augment(dataset, thermal, rgb, depth, dataset._generator(index))
        fx *= zoom
    item: dict[str, Any] = {
        key: transforms.normalize_thermal(value, max_value=dataset.max_thermal) for key, value in thermal.items()
    }
    for key, image in rgb.items():
        item[key] = transforms.normalize_rgb(image)
        item["confidence" + key.removeprefix("rgb")] = luminance_confidence(image[None].float(), max_value=255.0)[0]
    item["depth"] = depth.to(torch.float32)
    item["baseline"] = torch.tensor(baseline, dtype=torch.float32)
    item["fx"] = torch.tensor(fx, dtype=torch.float32)
    item["seq"], item["frame"] = seq, frame
    return item


def _reference_augment(dataset: MS2Dataset, thermal: dict, rgb: dict, depth: torch.Tensor, generator) -> tuple:
    def uniform(low: float, high: float) -> float:
        return low + (high - low) * float(torch.rand((), generator=generator, dtype=torch.float64))

    brightness = uniform(-ms2.BRIGHTNESS_RANGE, ms2.BRIGHTNESS_RANGE)
    contrast = uniform(*ms2.CONTRAST_RANGE)
    flip = float(torch.rand((), generator=generator)) < 0.5 and not dataset.stereo
    zoom = uniform(*ms2.ZOOM_RANGE)
    H, W = dataset.img_size
    zoomed = (round(H * zoom), round(W * zoom))
    top = int(torch.randint(0, zoomed[0] - H + 1, (), generator=generator))
    left = int(torch.randint(0, zoomed[1] - W + 1, (), generator=generator))

    def geometric(image: torch.Tensor, nearest: bool = False) -> torch.Tensor:
        if flip:
            image = image.flip(-1)
        image = transforms.resize_nearest(image, zoomed) if nearest else transforms.resize_bilinear(image, zoomed)
        return image[:, top : top + H, left : left + W]

    thermal = {
        key: geometric(transforms.adjust_thermal(image, brightness, contrast, max_value=dataset.max_thermal))
        for key, image in thermal.items()
    }
    rgb = {key: geometric(image) for key, image in rgb.items()}
    return thermal, rgb, geometric(depth, nearest=True), zoomed[1] / W


def decode_only(dataset: MS2Dataset, index: int, decoder: str) -> None:
    """Read and decode the item's PNGs, nothing else (no header check, no size check)."""
    for path in dataset.paths(index).values():
        data = path.read_bytes()
        array, _ = png._decode_bytes(data, data[25], decoder)  # data[25]: the IHDR colour type
        if array is None:
            raise RuntimeError(f"cannot decode {path}")


# ------------------------------------------------------------------------------------------ measuring


def measure(variants: dict[str, Callable[[int], object]], indices: list[int]) -> dict[str, list[float]]:
    """CPU seconds (user + system, ``time.process_time``) per item of every variant: what a worker process spends,
    not counting the time other processes of a loaded machine hold the core. The variants run back to back on the
    same item, in an order rotated by one each item, so a change of machine state falls on all of them alike."""
    names = list(variants)
    for name in names:  # warm up: page cache, thread pools, lazy imports
        variants[name](indices[0])
    times: dict[str, list[float]] = {name: [] for name in names}
    for turn, index in enumerate(indices):
        for name in names[turn % len(names) :] + names[: turn % len(names)]:
            start = time.process_time()
            variants[name](index)
            times[name].append(time.process_time() - start)
    return times


def _ratio(times: dict[str, list[float]], a: str, b: str) -> float:
    return statistics.median(x / y for x, y in zip(times[a], times[b], strict=True))


def _grey(x: torch.Tensor) -> torch.Tensor:
    """ImageNet-normalized RGB back to 0..255 grey levels."""
    std = torch.tensor(transforms.IMAGENET_STD).view(3, 1, 1)
    mean = torch.tensor(transforms.IMAGENET_MEAN).view(3, 1, 1)
    return (x.double() * std + mean) * 255


def parity(datasets: dict[str, MS2Dataset], indices: list[int]) -> dict[str, float]:
    """Largest differences of the reader from the reference and of the device path from the worker path."""
    reader, device = datasets["reader"], datasets["device"]
    worst: dict[str, float] = {}

    def keep(name: str, value: float) -> None:
        worst[name] = max(worst.get(name, 0.0), float(value))

    for index in indices:
        new, old = reader[index], reference_item(reader, index)
        raw = [device[index]]
        batch = transforms.preprocess_batch(torch.utils.data.default_collate(raw))
        for key in new:
            if not isinstance(new[key], torch.Tensor):
                continue
            ref, dev = old[key], batch[key][0]
            if key.startswith("rgb"):
                keep("rgb grey levels vs reference", (_grey(new[key]) - _grey(ref)).abs().max())
                keep("rgb grey levels mean vs reference", (_grey(new[key]) - _grey(ref)).abs().mean())
                keep("rgb device vs worker", (dev - new[key]).abs().max())
            elif key == "depth":
                keep("depth pixels differing from reference", (new[key] != ref).double().mean())
                keep("depth device vs worker", (dev - new[key]).abs().max())
            else:
                keep(f"{key.split('_')[0]} vs reference", (new[key] - ref).abs().max())
                keep(f"{key.split('_')[0]} device vs worker", (dev - new[key]).abs().max())
    return worst


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=None, help="an MS^2 tree at the real sizes (else one is written)")
    parser.add_argument("--frames", type=int, default=3, help="train frames per sequence of the written tree [3]")
    parser.add_argument("--items", type=int, default=24, help="items timed per case and round [24]")
    parser.add_argument("--rounds", type=int, default=2, help="passes over the items per case [2]")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    cv2.setNumThreads(1)

    temp = None
    root = args.root
    if root is None or not (root / "train_list.txt").is_file():
        if root is None:
            temp = tempfile.TemporaryDirectory(prefix="bench_reader_")
            root = Path(temp.name)
        start = time.perf_counter()
        frames = {"train": args.frames, "val": 1, "test_day": 1, "test_night": 1, "test_rainy": 1}
        write_synthetic_ms2(root, frames_per_seq=frames)  # 640 x 256 thermal, 1224 x 384 RGB by default
        print(f"wrote an MS^2 tree at the real sizes to {root} in {time.perf_counter() - start:.0f} s")
    print(f"machine: {machine_description()}; torch and OpenCV {cv2.__version__} on 1 thread")

    cases = [
        ("train mono", dict(augment=True, stereo=False, with_rgb=True)),
        ("eval mono", dict(augment=False, stereo=False, with_rgb=True)),
        ("train stereo", dict(augment=True, stereo=True, with_rgb=True)),
        ("eval stereo", dict(augment=False, stereo=True, with_rgb=True)),
        ("eval mono, no RGB", dict(augment=False, stereo=False, with_rgb=False)),
        ("eval stereo, no RGB", dict(augment=False, stereo=True, with_rgb=False)),
    ]
    decoders = ["opencv"] + (["wuffs"] if png._wuffs_module() is not None else [])
    print(f"PNG decoders: {', '.join(decoders)}" + ("" if "wuffs" in decoders else " (pywuffs is not installed)"))
    rows, differences = [], {}
    for name, options in cases:
        datasets = {
            (kind, decoder): MS2Dataset(
                root, "train", img_size=(256, 640), seed=0, preprocess=preprocess, png_decoder=decoder, **options
            )
            for kind, preprocess in (("reader", "worker"), ("worker", "device"))
            for decoder in decoders
        }
        reader = datasets["reader", "opencv"]
        indices = [i % len(reader) for i in range(args.items)] * args.rounds
        variants: dict[str, Callable[[int], object]] = {"reference": lambda i, d=reader: reference_item(d, i)}
        for decoder in decoders:
            variants[f"reader {decoder}"] = datasets["reader", decoder].__getitem__
            variants[f"worker {decoder}"] = datasets["worker", decoder].__getitem__
            variants[f"decode {decoder}"] = lambda i, d=reader, c=decoder: decode_only(d, i, c)
        times = measure(variants, indices)
        for decoder in decoders:
            rows.append((name, decoder, {key: statistics.median(values) for key, values in times.items()}, times))
        best = decoders[-1]
        differences[name] = parity(
            {"reader": datasets["reader", best], "device": datasets["worker", best]}, sorted(set(indices))[:6]
        )

    print()
    print("median CPU ms per item (one worker process on one core); ratios are medians of per-item ratios:")
    print(
        "| case | decoder | reference | reader | worker (--preprocess device) | decode | reader / decode "
        "| worker / decode | reader / OpenCV decode | worker / OpenCV decode | reference / reader | reader items/s "
        "| workers for 100 / 300 items/s |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    # Goals per decoder, against two floors: the decoder's own (its decode-only time) and OpenCV's decode-only time
    # (the floor the "3.9x today" was measured against).
    goals = {(decoder, floor): {} for decoder in decoders for floor in ("own", "opencv")}
    for name, decoder, medians, times in rows:
        reader, worker = f"reader {decoder}", f"worker {decoder}"
        ratios = {"speedup": _ratio(times, "reference", reader)}
        for floor, decode in (("own", f"decode {decoder}"), ("opencv", "decode opencv")):
            ratios["floor", floor] = _ratio(times, reader, decode)
            ratios["device", floor] = _ratio(times, worker, decode)
            met = goals[decoder, floor]
            if "no RGB" not in name:  # the floor goal: train/eval x mono/stereo with RGB
                met["floor"] = met.get("floor", True) and ratios["floor", floor] <= FLOOR_GOAL
            met["device"] = met.get("device", True) and ratios["device", floor] <= DEVICE_GOAL
            met["speedup"] = met.get("speedup", True) and ratios["speedup"] >= SPEEDUP_GOAL
        rate = 1.0 / medians[reader]
        print(
            f"| {name} | {decoder} | {medians['reference'] * 1e3:.1f} | {medians[reader] * 1e3:.1f} | "
            f"{medians[worker] * 1e3:.1f} | {medians[f'decode {decoder}'] * 1e3:.1f} | "
            f"{ratios['floor', 'own']:.2f} | {ratios['device', 'own']:.2f} | {ratios['floor', 'opencv']:.2f} | "
            f"{ratios['device', 'opencv']:.2f} | {ratios['speedup']:.2f}x | {rate:.0f} | "
            f"{math.ceil(100 / rate)} / {math.ceil(300 / rate)} |"
        )
    print()

    def verdict(ok: bool) -> str:
        return "met" if ok else "NOT met"

    for (decoder, floor), met in goals.items():
        if decoder == "opencv" and floor == "opencv":
            continue  # the same as its own floor
        against = "its own decode" if floor == "own" else "OpenCV's decode"
        print(
            f"{decoder} reader, against {against}: reader / decode <= {FLOOR_GOAL} (with RGB) "
            f"{verdict(met['floor'])}; worker / decode <= {DEVICE_GOAL} {verdict(met['device'])}; "
            f"reference / reader >= {SPEEDUP_GOAL} {verdict(met['speedup'])}"
        )
    print(f"differences below: the reader with {decoders[-1]} (the arrays decoded are the same with either)")
    print()
    print("largest differences over 6 items (normalized units unless said otherwise):")
    for name, worst in differences.items():
        print(f"  {name}: " + ", ".join(f"{key} {value:.3g}" for key, value in worst.items()))
    if temp is not None:
        temp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
