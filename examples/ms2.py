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
import threading
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import numpy as np
import torch
import torch.nn.functional as F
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
    "PNG_DECODERS",
    "PREPROCESS_CHOICES",
    "adjust_thermal",
    "calib_baseline_fx",
    "canonical_split",
    "list_frames",
    "normalize_rgb",
    "normalize_thermal",
    "normalize_thermal_batch",
    "preprocess_batch",
    "preprocess_thermal",
    "read_calib",
    "read_png",
    "read_png_size",
    "resolve_png_decoder",
    "read_split_file",
    "resize_bilinear",
    "resize_nearest",
    "split_file_path",
    "worker_init",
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

# "worker": items are network-ready; "device": items hold resampled raw images for preprocess_batch.
PREPROCESS_CHOICES = ("worker", "device")
PNG_DECODERS = ("auto", "wuffs", "opencv")  # see resolve_png_decoder
_LUMA = (0.2126, 0.7152, 0.0722)  # Eq. 8's weights of R, G, B
_LUMA_OF_NORMALIZED = tuple(w * s for w, s in zip(_LUMA, IMAGENET_STD, strict=True))
_LUMA_OF_MEAN = sum(w * m for w, m in zip(_LUMA, IMAGENET_MEAN, strict=True))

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
    newline and with Windows line ends. A UTF-8 byte order mark (as Windows editors write) is stripped.

    Raises:
        FileNotFoundError: the file does not exist (the message names it).
        ValueError: the file is not UTF-8 text, lists no sequence, or lists a sequence twice (which would count its
            frames twice; the message names the file, the sequence and both line numbers).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"MS^2 split file not found: {path}")
    try:
        text = path.read_bytes().decode("utf-8-sig")
    except UnicodeDecodeError as error:
        raise ValueError(
            f"MS^2 split file {path} is not UTF-8 text (byte {error.start} is {error.object[error.start]:#04x}): "
            "it must list one sequence name a line"
        ) from None
    names: list[str] = []
    first_line: dict[str, int] = {}
    for number, line in enumerate(text.splitlines(), start=1):
        name = line.strip()
        if not name:
            continue
        if name in first_line:
            raise ValueError(
                f"MS^2 split file {path} lists sequence {name!r} twice (lines {first_line[name]} and {number}): "
                "its frames would be counted twice; remove the duplicate"
            )
        first_line[name] = number
        names.append(name)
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
        ValueError: the folder holds no PNG, or a PNG whose extension is not the lower-case ``.png`` of MS^2 (such as
            ``000123.PNG``, which the other folders' ``.png`` paths would not find) or without a name (``.png``).
    """
    seq_dir = _require_dir(Path(root) / "sync_data" / seq, "sequence folder")
    folder = _require_dir(seq_dir / "thr" / "img_left", "thermal left folder")
    frames = []
    for name in os.listdir(folder):
        stem, ext = os.path.splitext(name)
        if name.lower() == ".png" or (ext.lower() == ".png" and ext != ".png"):
            raise ValueError(
                f"MS^2 frame file {folder / name} is not named NNNNNN.png (a frame name, then the lower-case "
                "extension .png): rename it"
            )
        if ext == ".png":
            frames.append(stem)
    if not frames:
        raise ValueError(f"MS^2 thermal left folder {folder} holds no .png frame")
    return sorted(frames)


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
    values = {}
    for key in ("K_thrL", "T_thrR"):
        value = np.asarray(calib[key])
        if value.dtype.kind not in "iuf":  # bool, complex, strings and objects are not a calibration
            raise ValueError(
                f"MS^2 calibration {source}: {key} must hold real numbers, got an array of dtype {value.dtype}"
            )
        if not np.isfinite(value).all():
            raise ValueError(f"MS^2 calibration {source}: {key} holds non-finite values: {value.tolist()}")
        values[key] = value.astype(np.float64)
    K, T = values["K_thrL"], values["T_thrR"].reshape(-1)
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


def _principal_point(calib: Mapping[str, Any]) -> tuple[float, float]:
    K = np.asarray(calib["K_thrL"], dtype=np.float64)
    return float(K[0, 2]), float(K[1, 2])


def _png_header(data: bytes, path: Path) -> tuple[int, int, int, int]:
    """(bit depth, colour type, height, width) from the IHDR chunk, which decoders hide (Pillow reads 16-bit RGB as
    8-bit, OpenCV converts silently)."""
    if len(data) < 33 or data[:8] != _PNG_SIGNATURE or data[12:16] != b"IHDR":
        raise ValueError(f"not a readable PNG file: {path}")
    width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    return data[24], data[25], height, width


def resolve_png_decoder(decoder: str = "auto") -> str:
    """The PNG decoder that ``decoder`` names: ``"wuffs"`` or ``"opencv"``; ``"auto"`` is wuffs when ``pywuffs``
    is installed (the ``fast-png`` extra), else OpenCV.

    Both decode losslessly, so the arrays are the same bit for bit (tested); wuffs (Google's memory-safe decoder,
    with its checksum checks turned on here) takes about half OpenCV's time on the MS^2 files
    (``benchmarks/bench_reader.py``).

    Raises:
        ValueError: an unknown name, or ``"wuffs"`` without ``pywuffs`` installed.
    """
    if decoder not in PNG_DECODERS:
        raise ValueError(f"png decoder must be one of {PNG_DECODERS}, got {decoder!r}")
    if decoder == "opencv":
        return decoder
    available = _wuffs_module() is not None
    if decoder == "wuffs" and not available:
        raise ValueError(
            "png decoder 'wuffs' needs the pywuffs package: pip install 'thermo-distill[fast-png]' (it builds from "
            "source: a C++ compiler is needed), or use 'opencv'"
        )
    return "wuffs" if available else "opencv"


_WUFFS: dict[str, Any] = {}  # "module": the pywuffs module or None, once looked up
_WUFFS_DECODERS = threading.local()  # a decoder object is reused, one per thread and pixel format


def _wuffs_module() -> Any:
    if "module" not in _WUFFS:
        try:
            import pywuffs
            import pywuffs.aux
        except ImportError:
            pywuffs = None
        _WUFFS["module"] = pywuffs
    return _WUFFS["module"]


def _wuffs_decode(data: bytes, color_type: int) -> tuple[np.ndarray | None, str]:
    """``(array, error)`` of a PNG by wuffs: an RGB or RGBA file as ``(H, W, 4)`` R, G, B, A (A = 255 for RGB: wuffs
    writes four channels faster than three, and so does the antialiased resize that follows), 16-bit greyscale as
    native uint16. The PNG's CRC-32 and zlib Adler-32 checksums are verified (pywuffs turns them off by default;
    libpng, OpenCV's decoder, checks them): a damaged file is an error, not wrong pixels."""
    pywuffs = _wuffs_module()
    cache = _WUFFS_DECODERS.__dict__.setdefault("decoders", {})
    pixel_format = "Y_16LE" if color_type == 0 else "RGBA_NONPREMUL"  # no value is converted or blended
    if pixel_format not in cache:
        config = pywuffs.aux.ImageDecoderConfig()
        config.enabled_decoders = [pywuffs.ImageDecoderType.PNG]
        config.quirks = {pywuffs.ImageDecoderQuirks.IGNORE_CHECKSUM: 0}
        config.pixel_format = getattr(pywuffs.PixelFormat, pixel_format)
        cache[pixel_format] = pywuffs.aux.ImageDecoder(config)
    result = cache[pixel_format].decode(data)
    if result.error_message:
        return None, result.error_message
    pixels = result.pixbuf
    if color_type == 0:  # (H, W, 2) little-endian bytes
        return pixels.view("<u2")[..., 0].astype(np.uint16, copy=False), ""
    return pixels, ""


def _decode_bytes(data: bytes, color_type: int, decoder: str) -> tuple[np.ndarray | None, str]:
    """``(array, "")`` of a PNG's bytes whose header was checked, or ``(None, why)``: by wuffs, or by OpenCV for
    ``decoder="opencv"`` and for a file wuffs refuses (it does not take every valid PNG: interlaced 16-bit grey).
    RGB (colour types 2 and 6) in R, G, B order, ``(H, W, 3)`` from OpenCV (alpha dropped by libpng) or ``(H, W, 4)``
    from wuffs (a fourth channel, alpha or 255, to be ignored)."""
    wuffs_error = ""
    if decoder == "wuffs":
        array, wuffs_error = _wuffs_decode(data, color_type)
        if array is not None:
            return array, ""
    also = f"; wuffs: {wuffs_error}" if wuffs_error else ""
    flags = cv2.IMREAD_COLOR_RGB if color_type in (2, 6) else cv2.IMREAD_UNCHANGED
    try:
        array = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flags)
    except cv2.error as error:
        return None, f"{error}{also}"
    if array is None:  # OpenCV returns None for truncated or corrupt data
        return None, f"OpenCV could not decode it (truncated or corrupt data{also})"
    return array, ""


def _decode_png(
    path: Path, kind: str, *, header_only: bool = False, decoder: str = "opencv"
) -> tuple[np.ndarray | None, tuple[int, int]]:
    """Check an MS^2 PNG's header and decode it (``decoder``: ``"wuffs"`` or ``"opencv"``, as resolved by
    ``resolve_png_decoder``): ``(array, (H, W))``; RGB as ``(H, W, 3)`` or ``(H, W, 4)`` (wuffs: a fourth channel,
    alpha or 255, to be ignored), in R, G, B order.

    The file is read once (its header is checked from the same bytes that are decoded).
    """
    if kind not in _PNG_KINDS:
        raise ValueError(f"kind must be one of {tuple(_PNG_KINDS)}, got {kind!r}")
    try:
        with open(path, "rb") as file:
            data = file.read(33) if header_only else file.read()
    except FileNotFoundError:
        raise FileNotFoundError(f"MS^2 {kind} image not found: {path}") from None
    except IsADirectoryError:
        raise ValueError(f"MS^2 {kind} image {path} is a folder, not a PNG file") from None
    bit_depth, color_type, height, width = _png_header(data, path)
    want_depth, want_types, description = _PNG_KINDS[kind]
    if bit_depth != want_depth or color_type not in want_types:
        found = f"{bit_depth}-bit {_PNG_COLOR_TYPES.get(color_type, f'colour type {color_type}')}"
        raise ValueError(f"MS^2 {kind} image {path} must be {description}, got a {found} PNG")
    if header_only:
        return None, (height, width)
    array, why = _decode_bytes(data, color_type, decoder)
    if array is None:
        raise ValueError(f"cannot read PNG {path}: {why}")
    if array.shape[:2] != (height, width):
        raise ValueError(f"cannot read PNG {path}: decoded {array.shape[:2]}, its header says {(height, width)}")
    return array, (height, width)


def read_png_size(path: str | os.PathLike[str], kind: str) -> tuple[int, int]:
    """``(H, W)`` of an MS^2 PNG from its header (nothing is decoded); the bit depth is checked as in ``read_png``."""
    return _decode_png(Path(path), kind, header_only=True)[1]


def read_png(path: str | os.PathLike[str], kind: str, *, decoder: str = "auto") -> np.ndarray:
    """Read an MS^2 PNG and check its bit depth.

    Args:
        path: the PNG file.
        kind: ``"thermal"`` (16-bit greyscale, raw counts), ``"depth"`` (16-bit greyscale, metres * 256) or
            ``"rgb"`` (8-bit RGB; an alpha channel is dropped).
        decoder: ``"auto"``, ``"wuffs"`` or ``"opencv"`` (``resolve_png_decoder``); the same array with either.

    Returns:
        ``(H, W)`` uint16 for thermal and depth, ``(H, W, 3)`` uint8 for RGB (in R, G, B order).

    Raises:
        FileNotFoundError: the file is missing.
        ValueError: the file is not a readable PNG or has another bit depth or colour type; the message names the
            path, what was expected and what was found.
    """
    array, _ = _decode_png(Path(path), kind, decoder=resolve_png_decoder(decoder))
    if kind == "rgb":
        return np.ascontiguousarray(array[..., :3])
    return array


def worker_init(worker_id: int) -> None:
    """``DataLoader(worker_init_fn=...)``: one OpenCV thread per worker (the workers are the parallelism; OpenCV's
    own thread pool in every worker would oversubscribe the CPUs)."""
    cv2.setNumThreads(1)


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


def normalize_thermal_batch(raw: Tensor) -> Tensor:
    """``normalize_thermal`` of a batch, on any device: ``(B, 1, H, W)`` float counts -> ``(B, 3, H, W)`` float32.

    Each image is clipped to its own 1st and 99th percentile (linear interpolation, as numpy), min-maxed to [0, 1]
    and mean/std normalized (the division by ``2**14`` is left out: the min-max undoes it). A flat image maps to 0
    before the mean/std step. The 3 channels are a stride-0 view of one.

    Example:
        >>> raw = torch.linspace(3000, 6000, 200).reshape(1, 1, 10, 20)
        >>> torch.allclose(normalize_thermal_batch(raw)[0], normalize_thermal(raw[0]), atol=1e-5)
        True
    """
    if raw.ndim != 4 or raw.shape[1] != 1 or not raw.is_floating_point():
        raise ValueError(
            f"raw thermal must be a float tensor of shape (B, 1, H, W), got {raw.dtype} {tuple(raw.shape)}"
        )
    x = raw.float()
    flat = x.flatten(1)
    n = flat.shape[1]
    ordered = flat.sort(dim=1).values
    bounds = []
    for q in (0.01, 0.99):  # numpy's "linear" method: the value at the fractional position q * (n - 1)
        position = q * (n - 1)
        below = int(position)
        above = min(below + 1, n - 1)
        a, b = ordered[:, below], ordered[:, above]
        bounds.append(a + (b - a) * (position - below))
    low, high = (bound.view(-1, 1, 1, 1) for bound in bounds)
    span = high - low
    scale = torch.where(span > 0, 1.0 / (THERMAL_STD * torch.where(span > 0, span, 1.0)), 0.0)
    out = (torch.minimum(torch.maximum(x, low), high) - low) * scale - THERMAL_MEAN / THERMAL_STD
    return out.expand(-1, 3, -1, -1)


def preprocess_batch(batch: Mapping[str, Any]) -> dict[str, Any]:
    """Finish a batch of ``MS2Dataset(..., preprocess="device")`` on its device: the same keys and values as the
    worker-side preprocessing (``preprocess="worker"``).

    Thermal ``(B, 1, H, W)`` float counts -> ``normalize_thermal_batch``; RGB ``(B, 3, H, W)`` uint8 -> ImageNet
    mean/std float32, and ``confidence`` (``confidence_right``) = ``luminance_confidence`` of the uint8 image. Other
    keys are passed through. Call it after moving the batch to the device (the uint8 images are 4x smaller to move).

    Example:
        >>> batch = {"thermal": torch.rand(2, 1, 8, 12) * 1000, "rgb": torch.zeros(2, 3, 8, 12, dtype=torch.uint8)}
        >>> out = preprocess_batch(batch)
        >>> out["thermal"].shape, out["rgb"].dtype, out["confidence"].tolist()
        (torch.Size([2, 3, 8, 12]), torch.float32, [0.0, 0.0])
    """
    out = dict(batch)
    for key in ("thermal", "thermal_right"):
        if key not in batch:
            continue
        raw = batch[key]
        if raw.ndim != 4 or raw.shape[1] != 1 or not raw.is_floating_point():
            raise ValueError(
                f"preprocess_batch: {key} must be float (B, 1, H, W) counts (a preprocess='device' batch), "
                f"got {raw.dtype} {tuple(raw.shape)}"
            )
        out[key] = normalize_thermal_batch(raw)
    for key in ("rgb", "rgb_right"):
        if key not in batch:
            continue
        image = batch[key]
        if image.dtype != torch.uint8 or image.ndim != 4 or image.shape[1] != 3:
            raise ValueError(
                f"preprocess_batch: {key} must be uint8 (B, 3, H, W) (a preprocess='device' batch), "
                f"got {image.dtype} {tuple(image.shape)}"
            )
        out["confidence" + key.removeprefix("rgb")] = luminance_confidence(image, max_value=255.0)
        mean = torch.tensor(IMAGENET_MEAN, device=image.device).view(1, 3, 1, 1)
        std = torch.tensor(IMAGENET_STD, device=image.device).view(1, 3, 1, 1)
        out[key] = (image.float() / 255.0 - mean) / std
    return out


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
            (height, width), (cx, cy) = sizes["thermal"], _principal_point(calib)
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
            present = set(os.listdir(_require_dir(folder, what)))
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

    def _draw(self, generator: torch.Generator) -> _Draw:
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
        return _Draw(grid, top, left, flip, brightness, contrast)

    def __getitem__(self, index: int) -> dict[str, Any]:
        if not -len(self) <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} samples")
        index = index % len(self)
        seq, frame = self.samples[index]
        paths = self.paths(index)
        sizes = self.image_sizes[seq]
        draw = self._draw(self._generator(index)) if self.augment else _Draw(self.img_size, 0, 0, False, 0.0, 1.0)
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
        metres = np.multiply(_nearest(depth, draw, self.img_size), np.float32(1.0 / DEPTH_SCALE), dtype=np.float32)
        item["depth"] = torch.from_numpy(metres)[None]  # / 256 is exact in float32: a power of two
        baseline, fx_raw = self.calib[seq]
        # fx of the returned pixels: scaled by the resize and the zoom (the grid is the zoomed image).
        item["baseline"] = torch.tensor(baseline, dtype=torch.float32)
        item["fx"] = torch.tensor(fx_raw * draw.grid[1] / sizes["thermal"][1], dtype=torch.float32)
        item["seq"] = seq
        item["frame"] = frame
        return item

    def _load(self, path: Path, kind: str, size: tuple[int, int], seq: str) -> np.ndarray:
        array, found = _decode_png(path, kind, decoder=self.png_decoder)
        if found != size:
            modality = "RGB" if kind == "rgb" else "thermal and depth"
            raise ValueError(
                f"MS^2 {kind} image {path} is {found[1]}x{found[0]} (W x H), but the {modality} images of sequence "
                f"{seq} are {size[1]}x{size[0]} (its first frame): every file of a frame must have its modality's "
                "size, or the ground truth would be misaligned"
            )
        return array

    def _thermal(self, raw: np.ndarray, draw: _Draw, device: bool) -> Tensor:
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
        x = _crop(_resize_linear(x, draw.grid), draw, self.img_size)
        x = np.clip(x, -offset, self.max_thermal - offset) if self.augment else np.ascontiguousarray(x)
        if device:
            return torch.from_numpy(x)[None]
        return torch.from_numpy(_normalize_thermal_np(x))[None].expand(3, -1, -1)

    def _rgb(self, rgb: np.ndarray, draw: _Draw, key: str, device: bool) -> dict[str, Tensor]:
        image = torch.from_numpy(rgb).permute(2, 0, 1)[None]  # a channels-last view: torch's fast uint8 path
        if tuple(image.shape[-2:]) != draw.grid:  # 3 or 4 channels (the 4th, if any, is dropped below)
            image = F.interpolate(image, size=draw.grid, mode="bilinear", align_corners=False, antialias=True)
        chw = _crop(image[0, :3].numpy(), draw, self.img_size)  # (3, H, W) R, G, B (a view)
        if device:  # the crop as a view (the batch collation copies it); a flipped one has negative strides
            return {key: torch.from_numpy(np.ascontiguousarray(chw) if draw.flip else chw)}
        out = np.empty((3, *self.img_size), dtype=np.float32)
        for channel in range(3):  # (v / 255 - mean) / std: one pass from uint8 (src * a + src * 0 + b)
            src, a = chw[channel], 1.0 / (255.0 * IMAGENET_STD[channel])
            b = -IMAGENET_MEAN[channel] / IMAGENET_STD[channel]
            cv2.addWeighted(src, a, src, 0.0, b, dst=out[channel], dtype=cv2.CV_32F)
        # Eq. 8's luminance of v / 255 from the normalized planes: sum_c w_c (std_c * out_c + mean_c). Two OpenCV
        # passes, not a matrix product: numpy's BLAS would start threads that spin in every loader worker.
        w = _LUMA_OF_NORMALIZED
        luminance = cv2.addWeighted(out[0], w[0], out[1], w[1], 0.0)
        cv2.scaleAdd(out[2], w[2], luminance, dst=luminance)
        mean, std = cv2.meanStdDev(luminance)  # float64 sums; the population std, as luminance_confidence
        mean = float(mean[0, 0]) + _LUMA_OF_MEAN
        confidence = (mean + float(std[0, 0]) / 0.5) / 2  # Eq. 11, contrast_norm="max"
        suffix = key.removeprefix("rgb")
        return {key: torch.from_numpy(out), "confidence" + suffix: torch.tensor(confidence, dtype=torch.float32)}


class _Draw(NamedTuple):
    """One item's augmentation: every image is resized to ``grid`` and cropped at ``(top, left)`` to ``img_size``
    (mirrored when ``flip``); brightness and contrast act on the thermal counts."""

    grid: tuple[int, int]
    top: int
    left: int
    flip: bool
    brightness: float
    contrast: float


def preprocess_thermal(raw: np.ndarray, size: Sequence[int]) -> Tensor:
    """One raw thermal image -> the network input, exactly as ``MS2Dataset`` reads an evaluation frame.

    Raw counts ``(H, W)`` (any integer or float dtype) are resized bilinearly (half-pixel) to ``size`` and normalized
    as ``normalize_thermal`` (the image's own 1st-99th percentile clip, min-max, mean/std), in float32. Integer counts
    at the network size take the exact histogram path; everything else is shifted by its minimum first (exact, and it
    keeps float32's resolution of the counts). ``examples/predict.py`` calls this function, so a user's images are
    preprocessed as in training.

    Shape:
        raw: ``(H, W)``; output ``(3, *size)`` float32 (the 3 channels are a stride-0 view of one).

    Example:
        >>> x = preprocess_thermal(np.arange(200, dtype=np.uint16).reshape(10, 20) + 3000, (10, 20))
        >>> x.shape, x.dtype, round(x.min().item(), 4), round(x.max().item(), 4)
        (torch.Size([3, 10, 20]), torch.float32, -2.0, 2.4444)
    """
    size = _check_size(size)
    raw = np.asarray(raw)
    if raw.ndim != 2 or not (np.issubdtype(raw.dtype, np.integer) or np.issubdtype(raw.dtype, np.floating)):
        raise ValueError(f"raw thermal must be a 2-D array of counts, got {raw.dtype} of shape {raw.shape}")
    if raw.shape == size and np.issubdtype(raw.dtype, np.unsignedinteger):  # the counts themselves: integers
        return torch.from_numpy(_normalize_counts_np(raw))[None].expand(3, -1, -1)
    x = raw.astype(np.float32)
    x -= np.float32(raw.min())
    return torch.from_numpy(_normalize_thermal_np(_resize_linear(x, size)))[None].expand(3, -1, -1)


def _resize_linear(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Half-pixel bilinear (as ``resize_bilinear``), float32 weights in OpenCV; no copy at the same size."""
    if image.shape[:2] == size:
        return image
    return cv2.resize(image, (size[1], size[0]), interpolation=cv2.INTER_LINEAR)


def _crop(image: np.ndarray, draw: _Draw, size: tuple[int, int]) -> np.ndarray:
    """The ``size`` window of a ``draw.grid`` image, in its last two axes (a view). A flip of the grid image
    followed by the crop at ``left`` is the mirrored crop at ``grid_w - left - W``, flipped: the resize commutes
    with the flip."""
    H, W = size
    if image.shape[-2:] == size:
        return image[..., ::-1] if draw.flip else image
    rows = slice(draw.top, draw.top + H)
    if draw.flip:
        start = draw.grid[1] - draw.left - W
        return image[..., rows, start : start + W][..., ::-1]
    return image[..., rows, draw.left : draw.left + W]


def _nearest(depth: np.ndarray, draw: _Draw, size: tuple[int, int]) -> np.ndarray:
    """Nearest-neighbour resample (as ``resize_nearest``: input index ``floor((i + 0.5) * in / out)``) of the crop
    window of the grid, by index arrays: only the kept pixels are gathered, and values are only ever copied. A flip
    mirrors the input first, as the previous reader did (mirroring the output instead differs at exact ties)."""
    H, W = size
    height, width = depth.shape
    if depth.shape == size == draw.grid and not draw.flip:
        return depth
    rows = np.arange(draw.top, draw.top + H)
    cols = np.arange(draw.left, draw.left + W)
    src_rows = np.minimum(((rows + 0.5) * (height / draw.grid[0])).astype(np.int64), height - 1)
    src_cols = np.minimum(((cols + 0.5) * (width / draw.grid[1])).astype(np.int64), width - 1)
    if draw.flip:
        src_cols = width - 1 - src_cols
    return depth.take(src_rows, axis=0).take(src_cols, axis=1)


def _order_statistics(flat: np.ndarray, ranks: Sequence[int], bins: int = 4096) -> list[float]:
    """The ``ranks``-th smallest values (0-based) of a 1-D float array, exactly, by a histogram select: the values
    are binned monotonically (one pass each for min, max, binning and counting), the bin holding each rank is found
    from the cumulative counts, and only that bin's values are partitioned. 3-10x faster than ``np.partition`` on a
    256 x 640 image, whose introselect moves the whole array several times."""
    low, high = float(flat.min()), float(flat.max())
    if not high > low:
        return [low] * len(ranks)
    index = flat - np.float32(low)
    index *= np.float32((bins - 1) / (high - low))
    if flat.size < 2**24 and bins <= 2**16:  # OpenCV's histogram counts in float32: exact below 2**24
        index = index.astype(np.uint16)  # truncation of values >= 0: floor, monotone in the value
        counts = cv2.calcHist([index.reshape(1, -1)], [0], None, [bins], [0, bins]).reshape(-1).astype(np.int64)
    else:
        index = index.astype(np.intp)
        counts = np.bincount(index, minlength=bins)
    cumulative = np.cumsum(counts)
    members: dict[int, np.ndarray] = {}
    values = []
    for rank in ranks:
        b = int(np.searchsorted(cumulative, rank, side="right"))
        if b not in members:
            members[b] = flat[index == b]
        offset = rank - (int(cumulative[b - 1]) if b else 0)
        values.append(float(np.partition(members[b], offset)[offset]))
    return values


def _normalize_thermal_np(x: np.ndarray) -> np.ndarray:
    """``normalize_thermal`` of one ``(H, W)`` float32 image (any shift of the counts), one channel, float32.

    The percentiles are interpolated linearly between order statistics, as numpy's default method, found by a
    histogram select (``_order_statistics``) instead of a sort; the clip, min-max and mean/std are one fused
    multiply-add (after the clip the minimum and maximum are the percentiles themselves).
    """
    flat = x.reshape(-1)
    n = flat.size
    positions = (0.01 * (n - 1), 0.99 * (n - 1))
    ranks = sorted({r for p in positions for r in (int(p), min(int(p) + 1, n - 1))})
    value = dict(zip(ranks, _order_statistics(flat, ranks), strict=True))
    low, high = (value[int(p)] + (value[min(int(p) + 1, n - 1)] - value[int(p)]) * (p - int(p)) for p in positions)
    if not high > low:
        return np.full(x.shape, -THERMAL_MEAN / THERMAL_STD, dtype=np.float32)
    out = np.clip(x, np.float32(low), np.float32(high))
    out -= np.float32(low)
    out *= np.float32(1.0 / (THERMAL_STD * (high - low)))
    out -= np.float32(THERMAL_MEAN / THERMAL_STD)
    return out


def _normalize_counts_np(raw: np.ndarray) -> np.ndarray:
    """``_normalize_thermal_np`` of integer counts (an image not resampled), exactly, by a histogram and a lookup
    table: the order statistics come from the cumulative counts, and the normalized value of every count in
    ``[0, max]`` is computed once, in float64, then gathered (one pass over the image instead of five)."""
    cumulative = np.cumsum(np.bincount(raw.reshape(-1)))
    n = raw.size

    def order_statistic(rank: int) -> float:
        return float(np.searchsorted(cumulative, rank, side="right"))

    bounds = []
    for p in (0.01 * (n - 1), 0.99 * (n - 1)):
        a, b = order_statistic(int(p)), order_statistic(min(int(p) + 1, n - 1))
        bounds.append(a + (b - a) * (p - int(p)))
    low, high = bounds
    if not high > low:
        return np.full(raw.shape, -THERMAL_MEAN / THERMAL_STD, dtype=np.float32)
    counts = np.arange(cumulative.size, dtype=np.float64)
    table = ((np.clip(counts, low, high) - low) / (high - low) - THERMAL_MEAN) / THERMAL_STD
    return table.astype(np.float32).take(raw)
