"""Reader for the MS^2 (Multi-Spectral Stereo) dataset, thermal depth estimation with an RGB teacher.

The layout, the preprocessing and the sampling follow the public MS^2 release and the MSCRF code
(see ``docs/ms2.md``)::

    <root>/{train,val,test_day,test_night,test_rainy}_list.txt        one sequence name a line
    <root>/sync_data/<seq>/calib.npy                                   pickled dict, translations in mm
    <root>/sync_data/<seq>/{thr,rgb}/{img_left,img_right}/NNNNNN.png   16-bit thermal, 8-bit RGB
    <root>/proj_depth/<seq>/thr/<depth_folder>/NNNNNN.png              uint16, metres * 256, 0 = missing

A sequence's frames are the PNG files of ``thr/img_left``; official sampling keeps every frame of train, every 3rd of
val and every 10th of the test splits (per sequence).

Every item is a dict of tensors (``MS2Dataset.__getitem__``). Thermal preprocessing is the MSCRF one: raw counts as
float -> bilinear resize to ``img_size`` -> divide by ``2**14`` -> clip to the image's own 1st and 99th percentile and
min-max to [0, 1] -> ``(x - 0.45) / 0.225`` -> the channel repeated to 3. The left RGB image, resized to the same
``img_size``, is normalized with ImageNet mean/std for the DINOv3 teacher; the luminance confidence of the paper
(Eq. 8-11) is computed from the same resized image before normalization.

The reader is written for speed (a GPU step wants 100-300 items/s): PNGs decoded by wuffs when ``pywuffs`` is
installed (``pip install 'thermo-distill[fast-png]'``, about half OpenCV's decoding time), else by OpenCV, the same
arrays either way (``resolve_png_decoder``); float32 arithmetic, the zoom/crop of the augmentation folded into the
one resize of each image (thermal bilinear, RGB antialiased bilinear from uint8, depth nearest), percentiles by a
histogram select, fused normalization. With ``preprocess="device"`` the
workers only decode and resample, and ``preprocess_batch`` does the percentile clip, the normalization and the
confidence batched on the training device. ``benchmarks/bench_reader.py`` measures it against the previous float64
pipeline (kept there as the reference); ``docs/ms2.md`` gives the differences.

Needs numpy, torch and OpenCV (``opencv-python-headless``, in the ``examples`` extra); ``pywuffs`` is optional.

Example:
    >>> import tempfile
    >>> from rgbhs.synthetic.writer import write_synthetic_ms2
    >>> root = write_synthetic_ms2(tempfile.mkdtemp(), thermal_size=(32, 80), rgb_size=(48, 152),
    ...                            frames_per_seq=2).root
    >>> item = MS2Dataset(root, "train", img_size=(32, 80), stereo=True)[0]
    >>> item["thermal"].shape, item["rgb"].shape, item["depth"].shape, item["confidence"].shape
    (torch.Size([3, 32, 80]), torch.Size([3, 32, 80]), torch.Size([1, 32, 80]), torch.Size([]))
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor
from torch.utils.data import Dataset

from rgbhs.data.layout import (
    DEFAULT_SAMPLE_STEP,
    DEPTH_SCALE,
    calib_baseline_fx,
    canonical_split,
    list_frames,
    principal_point,
    read_calib,
    read_split_file,
    require_dir,
    split_file_path,
)
from rgbhs.data.png import decode_png, read_png_size, resolve_png_decoder
from rgbhs.data.transforms import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    LUMA_OF_MEAN,
    LUMA_OF_NORMALIZED,
    THERMAL_MAX,
    Draw,
    check_size,
    crop,
    nearest,
    normalize_thermal_np,
    preprocess_thermal,
    resize_linear,
)

# Training augmentation ranges of MSCRF.
ZOOM_RANGE = (1.0, 1.15)


BRIGHTNESS_RANGE = 320.0  # raw counts, +-


CONTRAST_RANGE = (0.5, 1.5)


# "worker": items are network-ready; "device": items hold resampled raw images for preprocess_batch.
PREPROCESS_CHOICES = ("worker", "device")


def worker_init(worker_id: int) -> None:
    """``DataLoader(worker_init_fn=...)``: one OpenCV thread per worker (the workers are the parallelism; OpenCV's
    own thread pool in every worker would oversubscribe the CPUs)."""
    cv2.setNumThreads(1)


class MS2Dataset(Dataset):
    """MS^2 thermal depth dataset: thermal (left, optionally right), RGB for the teacher, depth and calibration.

    Args:
        root: the dataset root (holding the split files, ``sync_data/`` and ``proj_depth/``).
        split: ``"train"``, ``"val"``, ``"test_day"``, ``"test_night"`` or ``"test_rainy"`` (``"test_rain"``
            accepted).
        img_size: ``(H, W)`` of every returned image (thermal, RGB and depth); MS^2 thermal is 256 x 640.
        depth_folder: the ground-truth folder under ``proj_depth/<seq>/thr/`` (``"depth_filtered"``, or the name of
            a cleaner variant such as MonoTher-Depth's).
        stereo: also return the right thermal view (and the right RGB view when ``with_rgb``).
        with_rgb: return the RGB view(s) and the luminance confidence (the RGB files are then required).
        augment: training augmentation (below).
        sample_step: keep every n-th frame of each sequence; default 1 for train, 3 for val, 10 for the tests.
        max_thermal: the divisor of the raw counts (the sensor is treated as 14-bit).
        seed: seed of the augmentation; ``None`` draws it from torch's default generator (see below).
        preprocess: ``"worker"`` (the items below) or ``"device"``: the items hold the resampled raw images
            (``thermal`` ``(1, H, W)`` float32 counts after the photometric augmentation, ``rgb`` ``(3, H, W)``
            uint8, no ``confidence``) and ``preprocess_batch`` finishes a batch on the training device.
        png_decoder: ``"auto"`` (wuffs when ``pywuffs`` is installed, else OpenCV), ``"wuffs"`` or ``"opencv"``
            (``resolve_png_decoder``); the items are the same bit for bit with either, wuffs is faster.

    Item (a dict; ``H, W = img_size``):
        - ``thermal``: ``(3, H, W)`` float32, MSCRF-normalized left thermal (the 3 channels are a stride-0 view of
          one); ``thermal_right`` the same, in stereo.
        - ``rgb``: ``(3, H, W)`` float32, left RGB resized to ``img_size`` (bilinear, antialiased: it is a
          downscale; resampled from uint8 to uint8), ``/ 255``, ImageNet mean/std; ``rgb_right`` in stereo. Not
          registered to the thermal image (separate rigs): same token grid, not the same pixels.
        - ``confidence``: ``()`` float32, ``luminance_confidence`` of the resized 0..255 left RGB (as augmented);
          ``confidence_right`` for the right RGB in stereo.
        - ``depth``: ``(1, H, W)`` float32 metres of the left thermal view, 0 where missing (nearest-neighbour
          resized when its size differs from ``img_size``).
        - ``baseline``: ``()`` float32 metres; ``fx``: ``()`` float32 focal length in pixels of the returned image
          (``K_thrL[0, 0] * W / raw width``, times the zoom factor), so ``disparity = baseline * fx / depth``.
        - ``seq``, ``frame``: str.

    Augmentation (``augment=True``), the same draw for every image of an item: brightness +-320 counts and contrast
    0.5-1.5 on the raw thermal counts (both views), before normalization; a horizontal flip with probability 0.5 of
    thermal, RGB and depth, in mono only (ground truth exists for the left view alone, so a stereo flip, which must
    swap the views, would leave the new left view without ground truth: in stereo the flip is off); a zoom of
    1-1.15x (bilinear for images, nearest for depth so depth values are kept) and a random crop back to
    ``img_size``, the same window for both views so the disparity stays ``baseline * fx / depth`` with ``fx``
    scaled by the zoom. The zoom and crop are folded into the one resize of each file: every image is resampled
    once, from its own size to the zoomed grid, then cropped (the same window for every modality).

    Reproducibility: each item's draws come from its own ``torch.Generator``, seeded from
    ``(seed, epoch, index)`` when ``seed`` is given (independent of workers and order; call ``set_epoch`` each
    epoch, before the ``DataLoader`` iterator is created, to change the draws), and otherwise from one number drawn
    from torch's default generator. The DataLoader seeds that generator in each worker from the main process's RNG
    (``torch.initial_seed()`` of a worker is ``base_seed + worker_id``), so ``torch.manual_seed`` makes a run
    reproducible for a given ``num_workers``, and the draws change every epoch. The epoch lives in shared memory,
    so ``set_epoch`` also reaches ``persistent_workers``.

    Image sizes: within a sequence, every thermal, right thermal and depth file must have the size of the
    sequence's first thermal frame, and every RGB file the size of its first RGB frame (checked from each file's
    header at load); the calibration's principal point must lie inside that thermal image (a calibration of
    another image size would scale ``fx`` wrongly).

    Raises:
        FileNotFoundError: a split file, a listed sequence, its calibration, or a frame's RGB, right or ground-truth
            file is missing (checked at construction; the message names the path).
        ValueError: an unreadable PNG, one of an unexpected bit depth or of another size than its modality's in
            the sequence (at load; the message names the file and both sizes), or a bad argument.
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        split: str,
        *,
        img_size: Sequence[int] = (256, 640),
        depth_folder: str = "depth_filtered",
        stereo: bool = False,
        with_rgb: bool = True,
        augment: bool = False,
        sample_step: int | None = None,
        max_thermal: float = THERMAL_MAX,
        seed: int | None = None,
        preprocess: str = "worker",
        png_decoder: str = "auto",
    ) -> None:
        self.root = Path(root)
        self.split = canonical_split(split)
        self.img_size = check_size(img_size, "img_size")
        if not isinstance(depth_folder, str) or not depth_folder:
            raise ValueError(f"depth_folder must be a non-empty folder name, got {depth_folder!r}")
        self.depth_folder = depth_folder
        self.stereo = bool(stereo)
        self.with_rgb = bool(with_rgb)
        self.augment = bool(augment)
        step = DEFAULT_SAMPLE_STEP[self.split] if sample_step is None else sample_step
        if not isinstance(step, int) or isinstance(step, bool) or step < 1:
            raise ValueError(f"sample_step must be a positive int, got {sample_step!r}")
        self.sample_step = step
        if not max_thermal > 0:
            raise ValueError(f"max_thermal must be positive, got {max_thermal}")
        self.max_thermal = float(max_thermal)
        if seed is not None and not isinstance(seed, int):
            raise ValueError(f"seed must be an int or None, got {seed!r}")
        self.seed = seed
        if preprocess not in PREPROCESS_CHOICES:
            raise ValueError(f"preprocess must be one of {PREPROCESS_CHOICES}, got {preprocess!r}")
        self.preprocess = preprocess
        self.png_decoder = resolve_png_decoder(png_decoder)  # resolved here: the workers use the same one
        self._epoch = torch.zeros((), dtype=torch.int64).share_memory_()

        self.sequences = read_split_file(split_file_path(self.root, self.split))
        self.samples: list[tuple[str, str]] = []
        self.calib: dict[str, tuple[float, float]] = {}  # seq -> (baseline m, raw fx px)
        self.image_sizes: dict[str, dict[str, tuple[int, int]]] = {}  # seq -> {"thermal": (H, W), "rgb": (H, W)}
        for seq in self.sequences:
            frames = list_frames(self.root, seq)[:: self.sample_step]
            self._check_frames(seq, frames)
            calib_path = self.root / "sync_data" / seq / "calib.npy"
            calib = read_calib(calib_path)
            self.calib[seq] = calib_baseline_fx(calib, source=str(calib_path))
            first = {key: folder / f"{frames[0]}.png" for key, (folder, _) in self._folders(seq).items()}
            sizes = {"thermal": read_png_size(first["thermal"], "thermal")}
            if self.with_rgb:
                sizes["rgb"] = read_png_size(first["rgb"], "rgb")
            (height, width), (cx, cy) = sizes["thermal"], principal_point(calib)
            if not (0 < cx < width and 0 < cy < height):
                raise ValueError(
                    f"MS^2 calibration {calib_path}: the principal point ({cx:.4g}, {cy:.4g}) lies outside the "
                    f"{width}x{height} thermal images of the sequence (as {first['thermal']}): the calibration is "
                    "of another image size"
                )
            self.image_sizes[seq] = sizes
            self.samples.extend((seq, frame) for frame in frames)

    def _folders(self, seq: str) -> dict[str, tuple[Path, str]]:
        """Image key -> (folder, what) for everything an item of ``seq`` reads."""
        sync = self.root / "sync_data" / seq
        folders = {"thermal": (sync / "thr" / "img_left", "thermal left folder")}
        if self.stereo:
            folders["thermal_right"] = (sync / "thr" / "img_right", "thermal right folder")
        if self.with_rgb:
            folders["rgb"] = (sync / "rgb" / "img_left", "RGB left folder")
            if self.stereo:
                folders["rgb_right"] = (sync / "rgb" / "img_right", "RGB right folder")
        depth_dir = self.root / "proj_depth" / seq / "thr" / self.depth_folder
        folders["depth"] = (depth_dir, "ground-truth depth folder")
        return folders

    def _check_frames(self, seq: str, frames: list[str]) -> None:
        # One listdir per folder instead of a stat per file: cheap even for 30k-frame splits on network disks.
        for folder, what in self._folders(seq).values():
            present = set(os.listdir(require_dir(folder, what)))
            missing = [frame for frame in frames if f"{frame}.png" not in present]
            if missing:
                more = f" (and {len(missing) - 1} more frames)" if len(missing) > 1 else ""
                kind = what.removesuffix(" folder")
                raise FileNotFoundError(f"MS^2 {kind} file not found: {folder / (missing[0] + '.png')}{more}")

    def __len__(self) -> int:
        return len(self.samples)

    @property
    def epoch(self) -> int:
        return int(self._epoch)

    def set_epoch(self, epoch: int) -> None:
        """Change the augmentation draws of a seeded dataset (as ``DistributedSampler.set_epoch``)."""
        self._epoch.fill_(int(epoch))

    def paths(self, index: int) -> dict[str, Path]:
        """The files item ``index`` reads, by item key (``thermal``, ``thermal_right``, ``rgb``, ... ``depth``)."""
        seq, frame = self.samples[index]
        return {key: folder / f"{frame}.png" for key, (folder, _) in self._folders(seq).items()}

    def _generator(self, index: int) -> torch.Generator:
        if self.seed is None:
            base = int(torch.randint(0, 2**62, (1,)).item())
            entropy = [base, index]
        else:
            entropy = [self.seed, self.epoch, index]
        state = np.random.SeedSequence(entropy).generate_state(2, dtype=np.uint32)
        return torch.Generator().manual_seed(int(state[0]) << 31 | int(state[1]) >> 1)

    def _draw(self, generator: torch.Generator) -> Draw:
        """MSCRF's augmentation draws, in the order (and from the generator calls) of the previous reader, so a seed
        gives the same brightness, contrast, flip, zoom and crop window as before."""

        def uniform(low: float, high: float) -> float:
            return low + (high - low) * float(torch.rand((), generator=generator, dtype=torch.float64))

        brightness = uniform(-BRIGHTNESS_RANGE, BRIGHTNESS_RANGE)
        contrast = uniform(*CONTRAST_RANGE)
        flip = float(torch.rand((), generator=generator)) < 0.5 and not self.stereo
        zoom = uniform(*ZOOM_RANGE)
        H, W = self.img_size
        grid = (round(H * zoom), round(W * zoom))
        top = int(torch.randint(0, grid[0] - H + 1, (), generator=generator))
        left = int(torch.randint(0, grid[1] - W + 1, (), generator=generator))
        return Draw(grid, top, left, flip, brightness, contrast)

    def __getitem__(self, index: int) -> dict[str, Any]:
        if not -len(self) <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} samples")
        index = index % len(self)
        seq, frame = self.samples[index]
        paths = self.paths(index)
        sizes = self.image_sizes[seq]
        draw = self._draw(self._generator(index)) if self.augment else Draw(self.img_size, 0, 0, False, 0.0, 1.0)
        device = self.preprocess == "device"
        item: dict[str, Any] = {}
        for key in ("thermal", "thermal_right"):
            if key in paths:
                raw = self._load(paths[key], "thermal", sizes["thermal"], seq)
                item[key] = self._thermal(raw, draw, device)
        for key in ("rgb", "rgb_right"):
            if key in paths:
                rgb = self._load(paths[key], "rgb", sizes["rgb"], seq)
                item.update(self._rgb(rgb, draw, key, device))
        depth = self._load(paths["depth"], "depth", sizes["thermal"], seq)
        metres = np.multiply(nearest(depth, draw, self.img_size), np.float32(1.0 / DEPTH_SCALE), dtype=np.float32)
        item["depth"] = torch.from_numpy(metres)[None]  # / 256 is exact in float32: a power of two
        baseline, fx_raw = self.calib[seq]
        # fx of the returned pixels: scaled by the resize and the zoom (the grid is the zoomed image).
        item["baseline"] = torch.tensor(baseline, dtype=torch.float32)
        item["fx"] = torch.tensor(fx_raw * draw.grid[1] / sizes["thermal"][1], dtype=torch.float32)
        item["seq"] = seq
        item["frame"] = frame
        return item

    def _load(self, path: Path, kind: str, size: tuple[int, int], seq: str) -> np.ndarray:
        array, found = decode_png(path, kind, decoder=self.png_decoder)
        if found != size:
            modality = "RGB" if kind == "rgb" else "thermal and depth"
            raise ValueError(
                f"MS^2 {kind} image {path} is {found[1]}x{found[0]} (W x H), but the {modality} images of sequence "
                f"{seq} are {size[1]}x{size[0]} (its first frame): every file of a frame must have its modality's "
                "size, or the ground truth would be misaligned"
            )
        return array

    def _thermal(self, raw: np.ndarray, draw: Draw, device: bool) -> Tensor:
        if not (device or self.augment):  # evaluation: the one function that predict.py also calls
            return preprocess_thermal(raw, self.img_size)
        # Shift by the integer minimum first (exact, in uint16), which keeps the float32 resolution of the counts (the
        # percentile min-max that follows is shift invariant; the augmentation's clip is shifted with it).
        offset = 0 if device else int(cv2.minMaxLoc(raw)[0])
        counts = raw - np.uint16(offset) if offset else raw
        if self.augment:
            # adjust_thermal, (x - mean) * contrast + mean + brightness, as one pass from the integer counts before
            # the resize (an affine map commutes with the bilinear resize); its clip to the sensor range after it.
            mean = cv2.mean(counts)[0]  # float64
            bias = mean * (1.0 - draw.contrast) + draw.brightness
            x = cv2.addWeighted(counts, draw.contrast, counts, 0.0, bias, dtype=cv2.CV_32F)
        else:
            x = counts.astype(np.float32)
        x = crop(resize_linear(x, draw.grid), draw, self.img_size)
        x = np.clip(x, -offset, self.max_thermal - offset) if self.augment else np.ascontiguousarray(x)
        if device:
            return torch.from_numpy(x)[None]
        return torch.from_numpy(normalize_thermal_np(x))[None].expand(3, -1, -1)

    def _rgb(self, rgb: np.ndarray, draw: Draw, key: str, device: bool) -> dict[str, Tensor]:
        image = torch.from_numpy(rgb).permute(2, 0, 1)[None]  # a channels-last view: torch's fast uint8 path
        if tuple(image.shape[-2:]) != draw.grid:  # 3 or 4 channels (the 4th, if any, is dropped below)
            image = F.interpolate(image, size=draw.grid, mode="bilinear", align_corners=False, antialias=True)
        chw = crop(image[0, :3].numpy(), draw, self.img_size)  # (3, H, W) R, G, B (a view)
        if device:  # the crop as a view (the batch collation copies it); a flipped one has negative strides
            return {key: torch.from_numpy(np.ascontiguousarray(chw) if draw.flip else chw)}
        out = np.empty((3, *self.img_size), dtype=np.float32)
        for channel in range(3):  # (v / 255 - mean) / std: one pass from uint8 (src * a + src * 0 + b)
            src, a = chw[channel], 1.0 / (255.0 * IMAGENET_STD[channel])
            b = -IMAGENET_MEAN[channel] / IMAGENET_STD[channel]
            cv2.addWeighted(src, a, src, 0.0, b, dst=out[channel], dtype=cv2.CV_32F)
        # Eq. 8's luminance of v / 255 from the normalized planes: sum_c w_c (std_c * out_c + mean_c). Two OpenCV
        # passes, not a matrix product: numpy's BLAS would start threads that spin in every loader worker.
        w = LUMA_OF_NORMALIZED
        luminance = cv2.addWeighted(out[0], w[0], out[1], w[1], 0.0)
        cv2.scaleAdd(out[2], w[2], luminance, dst=luminance)
        mean, std = cv2.meanStdDev(luminance)  # float64 sums; the population std, as luminance_confidence
        mean = float(mean[0, 0]) + LUMA_OF_MEAN
        confidence = (mean + float(std[0, 0]) / 0.5) / 2  # Eq. 11, contrast_norm="max"
        suffix = key.removeprefix("rgb")
        return {key: torch.from_numpy(out), "confidence" + suffix: torch.tensor(confidence, dtype=torch.float32)}
