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

Only numpy, torch and Pillow are needed.

Example:
    >>> import tempfile
    >>> from synthetic_ms2 import write_synthetic_ms2
    >>> root = write_synthetic_ms2(tempfile.mkdtemp(), thermal_size=(32, 80), rgb_size=(48, 152),
    ...                            frames_per_seq=2).root
    >>> item = MS2Dataset(root, "train", img_size=(32, 80), stereo=True)[0]
    >>> item["thermal"].shape, item["rgb"].shape, item["depth"].shape, item["confidence"].shape
    (torch.Size([3, 32, 80]), torch.Size([3, 32, 80]), torch.Size([1, 32, 80]), torch.Size([]))
"""

from __future__ import annotations

import os
import pickle
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image
from torch import Tensor
from torch.utils.data import Dataset

from thermo_distill.functional import luminance_confidence

__all__ = [
    "DEFAULT_SAMPLE_STEP",
    "DEPTH_SCALE",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "SPLITS",
    "SPLIT_ALIASES",
    "THERMAL_MAX",
    "THERMAL_MEAN",
    "THERMAL_STD",
    "MS2Dataset",
    "adjust_thermal",
    "calib_baseline_fx",
    "canonical_split",
    "list_frames",
    "normalize_rgb",
    "normalize_thermal",
    "read_calib",
    "read_png",
    "read_split_file",
    "resize_bilinear",
    "resize_nearest",
    "split_file_path",
]

SPLITS = ("train", "val", "test_day", "test_night", "test_rainy")
# Some MSCRF scripts call the rain split "test_rain"; the file on disk is test_rainy_list.txt.
SPLIT_ALIASES = {"test_rain": "test_rainy"}
DEFAULT_SAMPLE_STEP = {"train": 1, "val": 3, "test_day": 10, "test_night": 10, "test_rainy": 10}

THERMAL_MAX = 2**14  # the sensor's counts are treated as 14-bit
THERMAL_MEAN, THERMAL_STD = 0.45, 0.225  # MSCRF normalization of the [0, 1] thermal image
IMAGENET_MEAN = (0.485, 0.456, 0.406)  # what the DINOv3 teacher was trained with
IMAGENET_STD = (0.229, 0.224, 0.225)
DEPTH_SCALE = 256.0  # depth PNGs store metres * 256

# Training augmentation ranges of MSCRF.
ZOOM_RANGE = (1.0, 1.15)
BRIGHTNESS_RANGE = 320.0  # raw counts, +-
CONTRAST_RANGE = (0.5, 1.5)

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_COLOR_TYPES = {0: "greyscale", 2: "RGB", 3: "palette", 4: "greyscale+alpha", 6: "RGBA"}
# kind -> (bit depth, accepted PNG colour types, description)
_PNG_KINDS = {
    "thermal": (16, (0,), "a 16-bit greyscale PNG of raw thermal counts"),
    "depth": (16, (0,), "a 16-bit greyscale PNG of depth * 256"),
    "rgb": (8, (2, 6), "an 8-bit RGB PNG"),
}


# --------------------------------------------------------------------------------------------------- files


def canonical_split(split: str) -> str:
    """The split name used on disk: one of ``SPLITS``; ``"test_rain"`` is accepted for ``"test_rainy"``.

    Example:
        >>> canonical_split("test_rain")
        'test_rainy'
    """
    if not isinstance(split, str):
        raise TypeError(f"split must be a str, one of {SPLITS}, got {type(split).__name__}")
    name = SPLIT_ALIASES.get(split, split)
    if name not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS} (or 'test_rain'), got {split!r}")
    return name


def split_file_path(root: str | os.PathLike[str], split: str) -> Path:
    """``<root>/<split>_list.txt`` for a split name (aliases accepted)."""
    return Path(root) / f"{canonical_split(split)}_list.txt"


def read_split_file(path: str | os.PathLike[str]) -> list[str]:
    """Sequence names of a split file: each line stripped, blank lines skipped.

    Unlike the official reader (which cuts the last character of every line) this works with and without a final
    newline and with Windows line ends.

    Raises:
        FileNotFoundError: the file does not exist (the message names it).
        ValueError: the file lists no sequence.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"MS^2 split file not found: {path}")
    names = [line.strip() for line in path.read_text(encoding="utf-8").splitlines()]
    names = [name for name in names if name]
    if not names:
        raise ValueError(f"MS^2 split file {path} lists no sequence")
    return names


def _require_dir(path: Path, what: str) -> Path:
    if not path.is_dir():
        raise FileNotFoundError(f"MS^2 {what} not found: {path}")
    return path


def list_frames(root: str | os.PathLike[str], seq: str) -> list[str]:
    """Frame names (``"000123"``, sorted) of a sequence: the PNG files of ``sync_data/<seq>/thr/img_left``.

    Raises:
        FileNotFoundError: the sequence folder or its ``thr/img_left`` folder is missing (the message names it).
        ValueError: the folder holds no PNG.
    """
    seq_dir = _require_dir(Path(root) / "sync_data" / seq, "sequence folder")
    folder = _require_dir(seq_dir / "thr" / "img_left", "thermal left folder")
    frames = sorted(name[: -len(".png")] for name in os.listdir(folder) if name.endswith(".png"))
    if not frames:
        raise ValueError(f"MS^2 thermal left folder {folder} holds no .png frame")
    return frames


def read_calib(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """Load a sequence's ``calib.npy``: a pickled dict (``np.load(path, allow_pickle=True).item()``).

    Keys include ``K_thrL``, ``K_thrR``, ``K_rgbL``, ``K_rgbR``, ``R_thrR``, ``T_thrR``, ``R_rgbR``, ``T_rgbR``;
    translations are in millimetres. Values are returned as numpy arrays.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: the file is not a pickled dict.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"MS^2 calibration file not found: {path}")
    try:
        loaded = np.load(path, allow_pickle=True)
        calib = loaded.item() if isinstance(loaded, np.ndarray) and loaded.dtype == object else loaded
    except (OSError, ValueError, EOFError, pickle.UnpicklingError) as error:
        raise ValueError(f"cannot read MS^2 calibration file {path}: {error}") from error
    if not isinstance(calib, Mapping):
        raise ValueError(f"MS^2 calibration file {path} must hold a pickled dict, got {type(calib).__name__}")
    return {str(key): np.asarray(value) for key, value in calib.items()}


def calib_baseline_fx(calib: Mapping[str, Any], *, source: str | os.PathLike[str] = "calib") -> tuple[float, float]:
    """Thermal stereo baseline in metres (``abs(T_thrR[0]) * 1e-3``) and left focal length ``K_thrL[0, 0]`` (px).

    ``fx`` is for the image size of the calibration (the raw thermal image); scale it with the image width.

    Example:
        >>> calib = {"K_thrL": np.array([[387.787, 0, 300.82], [0, 387.787, 151.63], [0, 0, 1]]),
        ...          "T_thrR": np.array([-303.9, 0.0, 0.0])}
        >>> calib_baseline_fx(calib)
        (0.3039, 387.787)
    """
    for key in ("K_thrL", "T_thrR"):
        if key not in calib:
            raise ValueError(f"MS^2 calibration {source} has no {key!r} (keys: {sorted(calib)})")
    K = np.asarray(calib["K_thrL"], dtype=np.float64)
    T = np.asarray(calib["T_thrR"], dtype=np.float64).reshape(-1)
    if K.shape != (3, 3) or T.size != 3:
        raise ValueError(
            f"MS^2 calibration {source}: expected K_thrL of shape (3, 3) and T_thrR of 3 values, "
            f"got {K.shape} and {T.size} values"
        )
    baseline = abs(float(T[0])) * 1e-3
    fx = float(K[0, 0])
    if not (baseline > 0 and fx > 0):
        raise ValueError(f"MS^2 calibration {source}: baseline {baseline} m and fx {fx} px must be positive")
    return baseline, fx


def _png_header(path: Path) -> tuple[int, int]:
    """(bit depth, colour type) from the IHDR chunk, which Pillow hides (it reads 16-bit RGB as 8-bit)."""
    with open(path, "rb") as file:
        head = file.read(33)
    if len(head) < 33 or head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR":
        raise ValueError(f"not a readable PNG file: {path}")
    return head[24], head[25]


def read_png(path: str | os.PathLike[str], kind: str) -> np.ndarray:
    """Read an MS^2 PNG and check its bit depth.

    Args:
        path: the PNG file.
        kind: ``"thermal"`` (16-bit greyscale, raw counts), ``"depth"`` (16-bit greyscale, metres * 256) or
            ``"rgb"`` (8-bit RGB; an alpha channel is dropped).

    Returns:
        ``(H, W)`` uint16 for thermal and depth, ``(H, W, 3)`` uint8 for RGB.

    Raises:
        FileNotFoundError: the file is missing.
        ValueError: the file is not a readable PNG or has another bit depth or colour type; the message names the
            path, what was expected and what was found.
    """
    if kind not in _PNG_KINDS:
        raise ValueError(f"kind must be one of {tuple(_PNG_KINDS)}, got {kind!r}")
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"MS^2 {kind} image not found: {path}")
    bit_depth, color_type = _png_header(path)
    want_depth, want_types, description = _PNG_KINDS[kind]
    if bit_depth != want_depth or color_type not in want_types:
        found = f"{bit_depth}-bit {_PNG_COLOR_TYPES.get(color_type, f'colour type {color_type}')}"
        raise ValueError(f"MS^2 {kind} image {path} must be {description}, got a {found} PNG")
    try:
        with Image.open(path) as image:
            image.load()
            array = np.array(image)  # a writable copy: torch.from_numpy warns on read-only arrays
    except (OSError, SyntaxError, ValueError) as error:  # Pillow's errors for truncated or corrupt data
        raise ValueError(f"cannot read PNG {path}: {error}") from error
    if kind == "rgb":
        return np.ascontiguousarray(array[..., :3], dtype=np.uint8)
    return array.astype(np.uint16, copy=False)


# --------------------------------------------------------------------------------------------------- tensors


def _check_size(size: Sequence[int], name: str = "size") -> tuple[int, int]:
    if len(size) != 2 or not all(isinstance(s, (int, np.integer)) and s > 0 for s in size):
        raise ValueError(f"{name} must be two positive ints (H, W), got {size!r}")
    return int(size[0]), int(size[1])


def resize_bilinear(image: Tensor, size: Sequence[int], *, antialias: bool = False) -> Tensor:
    """Bilinear resize of ``(C, H, W)`` with pixel-centre alignment (``align_corners=False``, as cv2.INTER_LINEAR).

    Returns the input unchanged when it already has ``size``.
    """
    size = _check_size(size)
    if tuple(image.shape[-2:]) == size:
        return image
    return F.interpolate(image[None], size=size, mode="bilinear", align_corners=False, antialias=antialias)[0]


def resize_nearest(image: Tensor, size: Sequence[int]) -> Tensor:
    """Nearest-neighbour resize of ``(C, H, W)`` with pixel-centre alignment (values are only ever copied).

    Output pixel ``i`` takes input pixel ``floor((i + 0.5) * in / out)`` (``mode="nearest-exact"``).
    """
    size = _check_size(size)
    if tuple(image.shape[-2:]) == size:
        return image
    return F.interpolate(image[None], size=size, mode="nearest-exact")[0]


def adjust_thermal(raw: Tensor, brightness: float, contrast: float, *, max_value: float = THERMAL_MAX) -> Tensor:
    """Photometric augmentation on raw thermal counts: ``clip((x - mean) * contrast + mean + brightness)``.

    The contrast is taken about the image mean so the counts stay in the sensor's range; the result is clipped to
    ``[0, max_value]``. Note that the percentile min-max of ``normalize_thermal`` undoes any positive affine change
    of the counts (apart from the clip), as it does in MSCRF.

    Shape:
        raw: ``(C, H, W)`` float counts; output the same.
    """
    mean = raw.mean(dim=(-2, -1), keepdim=True)
    return ((raw - mean) * contrast + mean + brightness).clamp(0.0, max_value)


def normalize_thermal(raw: Tensor, *, max_value: float = THERMAL_MAX) -> Tensor:
    """MSCRF normalization of one (already resized) raw thermal image, repeated to 3 channels.

    ``x / max_value`` -> clip to the image's own 1st and 99th percentile (linear interpolation, as numpy) ->
    min-max to [0, 1] -> ``(x - 0.45) / 0.225``. A flat image (1st == 99th percentile) maps to 0 before the mean/std
    step instead of dividing by zero.

    Shape:
        raw: ``(1, H, W)`` or ``(H, W)`` float counts; output ``(3, H, W)`` float32.

    Example:
        >>> out = normalize_thermal(torch.linspace(3000, 6000, 200).reshape(1, 10, 20))
        >>> out.shape, round(out.min().item(), 4), round(out.max().item(), 4)
        (torch.Size([3, 10, 20]), -2.0, 2.4444)
    """
    if raw.ndim == 2:
        raw = raw[None]
    if raw.ndim != 3 or raw.shape[0] != 1:
        raise ValueError(f"raw thermal must have shape (1, H, W) or (H, W), got {tuple(raw.shape)}")
    x = raw.to(torch.float64) / max_value
    low, high = torch.quantile(x.reshape(-1), torch.tensor([0.01, 0.99], dtype=torch.float64))
    x = x.clamp(low, high)
    low, high = x.min(), x.max()
    x = (x - low) / (high - low) if high > low else torch.zeros_like(x)
    return ((x - THERMAL_MEAN) / THERMAL_STD).to(torch.float32).expand(3, -1, -1).contiguous()


def normalize_rgb(rgb: Tensor) -> Tensor:
    """``(3, H, W)`` RGB in [0, 255] -> ``/ 255`` -> ImageNet mean/std, float32 (the DINOv3 teacher's input)."""
    mean = torch.tensor(IMAGENET_MEAN, dtype=torch.float64).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=torch.float64).view(3, 1, 1)
    return ((rgb.to(torch.float64) / 255.0 - mean) / std).to(torch.float32)


# --------------------------------------------------------------------------------------------------- dataset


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

    Item (a dict; ``H, W = img_size``):
        - ``thermal``: ``(3, H, W)`` float32, MSCRF-normalized left thermal; ``thermal_right`` the same, in stereo.
        - ``rgb``: ``(3, H, W)`` float32, left RGB resized to ``img_size`` (bilinear, antialiased: it is a
          downscale), ``/ 255``, ImageNet mean/std; ``rgb_right`` in stereo. Not registered to the thermal image
          (separate rigs): same token grid, not the same pixels.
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
    scaled by the zoom.

    Reproducibility: each item's draws come from its own ``torch.Generator``, seeded from
    ``(seed, epoch, index)`` when ``seed`` is given (independent of workers and order; call ``set_epoch`` each
    epoch, before the ``DataLoader`` iterator is created, to change the draws), and otherwise from one number drawn
    from torch's default generator. The DataLoader seeds that generator in each worker from the main process's RNG
    (``torch.initial_seed()`` of a worker is ``base_seed + worker_id``), so ``torch.manual_seed`` makes a run
    reproducible for a given ``num_workers``, and the draws change every epoch.

    Raises:
        FileNotFoundError: a split file, a listed sequence, its calibration, or a frame's RGB, right or ground-truth
            file is missing (checked at construction; the message names the path).
        ValueError: an unreadable PNG or one of an unexpected bit depth (at load), or a bad argument.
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
    ) -> None:
        self.root = Path(root)
        self.split = canonical_split(split)
        self.img_size = _check_size(img_size, "img_size")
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
        self.epoch = 0

        self.sequences = read_split_file(split_file_path(self.root, self.split))
        self.samples: list[tuple[str, str]] = []
        self.calib: dict[str, tuple[float, float]] = {}  # seq -> (baseline m, raw fx px)
        for seq in self.sequences:
            frames = list_frames(self.root, seq)[:: self.sample_step]
            self._check_frames(seq, frames)
            calib_path = self.root / "sync_data" / seq / "calib.npy"
            self.calib[seq] = calib_baseline_fx(read_calib(calib_path), source=str(calib_path))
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
            present = set(os.listdir(_require_dir(folder, what)))
            missing = [frame for frame in frames if f"{frame}.png" not in present]
            if missing:
                more = f" (and {len(missing) - 1} more frames)" if len(missing) > 1 else ""
                kind = what.removesuffix(" folder")
                raise FileNotFoundError(f"MS^2 {kind} file not found: {folder / (missing[0] + '.png')}{more}")

    def __len__(self) -> int:
        return len(self.samples)

    def set_epoch(self, epoch: int) -> None:
        """Change the augmentation draws of a seeded dataset (as ``DistributedSampler.set_epoch``)."""
        self.epoch = int(epoch)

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

    def __getitem__(self, index: int) -> dict[str, Any]:
        if not -len(self) <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} samples")
        index = index % len(self)
        seq, frame = self.samples[index]
        paths = self.paths(index)
        size = self.img_size

        raw = torch.from_numpy(read_png(paths["thermal"], "thermal").astype(np.float64))[None]
        raw_width = raw.shape[-1]
        thermal = {"thermal": resize_bilinear(raw, size)}
        if self.stereo:
            raw_right = torch.from_numpy(read_png(paths["thermal_right"], "thermal").astype(np.float64))[None]
            thermal["thermal_right"] = resize_bilinear(raw_right, size)
        rgb = {}
        for key in ("rgb", "rgb_right"):
            if key in paths:
                image = torch.from_numpy(read_png(paths[key], "rgb")).permute(2, 0, 1).to(torch.float64)
                rgb[key] = resize_bilinear(image, size, antialias=True).clamp(0.0, 255.0)
        depth = torch.from_numpy(read_png(paths["depth"], "depth").astype(np.float64))[None] / DEPTH_SCALE
        depth = resize_nearest(depth, size)

        baseline, fx_raw = self.calib[seq]
        fx = fx_raw * size[1] / raw_width
        if self.augment:
            thermal, rgb, depth, zoom = self._augment(thermal, rgb, depth, self._generator(index))
            fx *= zoom

        item: dict[str, Any] = {
            key: normalize_thermal(value, max_value=self.max_thermal) for key, value in thermal.items()
        }
        for key, image in rgb.items():
            item[key] = normalize_rgb(image)
            suffix = key.removeprefix("rgb")
            item["confidence" + suffix] = luminance_confidence(image[None].float(), max_value=255.0)[0]
        item["depth"] = depth.to(torch.float32)
        item["baseline"] = torch.tensor(baseline, dtype=torch.float32)
        item["fx"] = torch.tensor(fx, dtype=torch.float32)
        item["seq"] = seq
        item["frame"] = frame
        return item

    def _augment(
        self, thermal: dict[str, Tensor], rgb: dict[str, Tensor], depth: Tensor, generator: torch.Generator
    ) -> tuple[dict[str, Tensor], dict[str, Tensor], Tensor, float]:
        """One draw applied to every image; returns the images and the horizontal zoom factor."""

        def uniform(low: float, high: float) -> float:
            return low + (high - low) * float(torch.rand((), generator=generator, dtype=torch.float64))

        brightness = uniform(-BRIGHTNESS_RANGE, BRIGHTNESS_RANGE)
        contrast = uniform(*CONTRAST_RANGE)
        flip = float(torch.rand((), generator=generator)) < 0.5 and not self.stereo
        zoom = uniform(*ZOOM_RANGE)
        H, W = self.img_size
        zoomed = (round(H * zoom), round(W * zoom))
        top = int(torch.randint(0, zoomed[0] - H + 1, (), generator=generator))
        left = int(torch.randint(0, zoomed[1] - W + 1, (), generator=generator))

        def geometric(image: Tensor, nearest: bool = False) -> Tensor:
            if flip:
                image = image.flip(-1)
            image = resize_nearest(image, zoomed) if nearest else resize_bilinear(image, zoomed)
            return image[:, top : top + H, left : left + W]

        thermal = {
            key: geometric(adjust_thermal(image, brightness, contrast, max_value=self.max_thermal))
            for key, image in thermal.items()
        }
        rgb = {key: geometric(image) for key, image in rgb.items()}
        return thermal, rgb, geometric(depth, nearest=True), zoomed[1] / W
