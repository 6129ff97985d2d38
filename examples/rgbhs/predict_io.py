"""Files of ``predict.py``: raw thermal images and ground truth read and checked, inputs collected and paired,
depth written as MS^2 16-bit PNGs, ``.npy`` and pictures."""

from __future__ import annotations

import glob
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rgbhs.data.layout import DEPTH_SCALE
from rgbhs.data.png import read_png
from rgbhs.figures import prediction_figure

IMAGE_EXTENSIONS = (".png", ".tif", ".tiff", ".npy")


SAVE_CHOICES = ("png", "npy", "vis")


def _bits_hint(path: Path, found: str) -> str:
    return (
        f"{path}: expected raw thermal counts (a 16-bit greyscale image), got {found}; the preprocessing expects the "
        "camera's raw counts, so an 8-bit image (a rendered or compressed picture) is refused. If 8-bit really is "
        "what your camera writes, pass --input-bits 8"
    )


def read_thermal(path: str | os.PathLike[str], input_bits: int = 16) -> np.ndarray:
    """One raw thermal image as ``(H, W)`` float64 counts.

    Args:
        path: a 16-bit greyscale PNG or TIFF, or a 2-D numeric ``.npy`` (uint8 counts as 8-bit).
        input_bits: 16 (default) refuses 8-bit images; 8 accepts only 8-bit ones.

    Raises:
        FileNotFoundError: no such file.
        ValueError: an unreadable file, another extension, a colour image, a non-finite value, or a bit depth other
            than ``input_bits``; the message names the path.
    """
    path = Path(path)
    if input_bits not in (8, 16):
        raise ValueError(f"input_bits must be 8 or 16, got {input_bits!r}")
    if not path.is_file():
        raise FileNotFoundError(f"thermal image not found: {path}")
    ext = path.suffix.lower()
    if ext == ".npy":
        try:
            array = np.load(path, allow_pickle=False)
        except (OSError, ValueError, EOFError) as error:
            raise ValueError(f"cannot read thermal .npy {path}: {error}") from error
        if array.ndim != 2 or not (np.issubdtype(array.dtype, np.number) and not np.iscomplexobj(array)):
            raise ValueError(f"thermal .npy {path} must hold one 2-D real array, got {array.dtype} {array.shape}")
        bits = 8 if array.dtype == np.uint8 else 16
    elif ext in (".png", ".tif", ".tiff"):
        array, bits = _read_image(path)
    else:
        raise ValueError(f"{path}: unsupported extension {path.suffix!r}; expected one of {IMAGE_EXTENSIONS}")
    if bits != input_bits:
        if input_bits == 16:
            raise ValueError(_bits_hint(path, "an 8-bit image"))
        raise ValueError(f"{path}: --input-bits 8 was given but this is a 16-bit image; drop --input-bits 8")
    array = array.astype(np.float64)
    if not np.isfinite(array).all():
        raise ValueError(f"thermal image {path} holds non-finite values (NaN or inf)")
    return array


def _read_image(path: Path) -> tuple[np.ndarray, int]:
    """(array, 8 or 16) of a greyscale PNG or TIFF; colour images are refused."""
    from PIL import Image

    png_error = None
    if path.suffix.lower() == ".png":
        try:
            return read_png(path, "thermal").astype(np.float64), 16
        except ValueError as error:  # not a 16-bit greyscale PNG; an 8-bit greyscale one is read below
            png_error = error
    try:
        with Image.open(path) as image:
            image.load()
            mode = image.mode
            array = np.array(image)
    except (OSError, SyntaxError, ValueError) as error:
        raise (png_error or ValueError(f"cannot read thermal image {path}: {error}")) from error
    if png_error is not None and mode != "L":
        raise png_error  # read_png's message names the path, what it expected and what it found
    if array.ndim != 2:
        raise ValueError(f"thermal image {path} must be greyscale (one channel), got mode {mode} {array.shape}")
    if array.dtype == np.uint8 or mode in ("L", "P", "1"):
        return array, 8
    if array.dtype.kind in "uif":  # I;16 (uint16), I (int32), F (float32): raw values
        return array, 16
    raise ValueError(f"thermal image {path}: unsupported pixel type {array.dtype} (mode {mode})")


def read_depth(path: str | os.PathLike[str]) -> np.ndarray:
    """Ground truth in metres, ``(H, W)`` float64: an MS^2 16-bit PNG (metres x 256, 0 = missing) or ``.npy``."""
    path = Path(path)
    if path.suffix.lower() == ".npy":
        if not path.is_file():
            raise FileNotFoundError(f"ground-truth depth not found: {path}")
        try:
            depth = np.load(path, allow_pickle=False).astype(np.float64)
        except (OSError, ValueError, EOFError) as error:
            raise ValueError(f"cannot read ground-truth depth {path}: {error}") from error
        if depth.ndim != 2:
            raise ValueError(f"ground-truth depth {path} must be one 2-D array, got shape {depth.shape}")
        return depth
    return read_png(path, "depth").astype(np.float64) / DEPTH_SCALE


def depth_to_png(depth: np.ndarray) -> np.ndarray:
    """Metres -> uint16 metres x 256, rounded (the MS^2 convention; 0 = missing, so valid depth stays >= 1/256).

    Example:
        >>> depth_to_png(np.array([[1.0, 0.5 / 256, 300.0]])).tolist()
        [[256, 1, 65535]]
    """
    return np.clip(np.rint(np.asarray(depth, dtype=np.float64) * DEPTH_SCALE), 1, 65535).astype(np.uint16)


@dataclass
class Item:
    name: str  # output stem
    left: Path
    right: Path | None = None
    gt: Path | None = None


def _is_image(path: Path) -> bool:
    return path.is_file() and path.suffix.lower() in IMAGE_EXTENSIONS and not path.name.startswith(".")


def collect_inputs(patterns: Iterable[str]) -> list[Path]:
    """Files of ``--input``: each an image, a folder (its images, sorted) or a glob pattern.

    Raises:
        FileNotFoundError: an argument that is no file, folder or matching pattern (the message names it).
        ValueError: a folder or pattern without any image.
    """
    files: list[Path] = []
    for pattern in patterns:
        path = Path(pattern)
        if path.is_dir():
            found = sorted(p for p in path.iterdir() if _is_image(p))
            if not found:
                raise ValueError(f"--input: folder {path} holds no thermal image ({', '.join(IMAGE_EXTENSIONS)})")
        elif path.is_file():
            found = [path]
        elif glob.has_magic(pattern):
            found = sorted(Path(p) for p in glob.glob(pattern, recursive=True) if _is_image(Path(p)))
            if not found:
                raise FileNotFoundError(f"--input: no thermal image matches {pattern!r}")
        else:
            raise FileNotFoundError(f"--input: no such file or folder: {path}")
        files.extend(found)
    return files


def pair_stereo(left_dir: Path, right_dir: Path) -> list[tuple[Path, Path]]:
    """Left/right pairs of two folders by file name; every image must have its partner.

    Raises:
        FileNotFoundError: a folder is missing.
        ValueError: an image without its partner (the message names it and counts the others), or no image at all.
    """
    for flag, folder in (("--left", left_dir), ("--right", right_dir)):
        if not folder.is_dir():
            raise FileNotFoundError(f"{flag}: no such folder: {folder}")
    left = {p.name: p for p in left_dir.iterdir() if _is_image(p)}
    right = {p.name: p for p in right_dir.iterdir() if _is_image(p)}
    for here, there, names, others in ((left_dir, right_dir, left, right), (right_dir, left_dir, right, left)):
        unpaired = sorted(set(names) - set(others))
        if unpaired:
            more = f" (and {len(unpaired) - 1} more)" if len(unpaired) > 1 else ""
            raise ValueError(
                f"unpaired stereo image: {here / unpaired[0]} has no partner named {unpaired[0]!r} in {there}{more}"
            )
    if not left:
        raise ValueError(f"--left {left_dir} holds no thermal image ({', '.join(IMAGE_EXTENSIONS)})")
    return [(left[name], right[name]) for name in sorted(left)]


def find_gt(gt_dir: Path, image: Path) -> Path:
    for candidate in (gt_dir / image.name, gt_dir / f"{image.stem}.png", gt_dir / f"{image.stem}.npy"):
        if candidate.is_file():
            return candidate
    raise FileNotFoundError(f"--gt: no ground truth for {image} in {gt_dir} (looked for {image.stem}.png / .npy)")


def read_item(item: Item, input_bits: int) -> tuple[np.ndarray, np.ndarray | None]:
    left = read_thermal(item.left, input_bits)
    right = None
    if item.right is not None:
        right = read_thermal(item.right, input_bits)
        if right.shape != left.shape:
            raise ValueError(f"stereo pair of different sizes: {item.left} is {left.shape}, {item.right} {right.shape}")
    return left, right


def check_inputs(items: Sequence[Item], input_bits: int, save: Sequence[str]) -> dict[tuple[int, int], int]:
    """Read every input, pair and ground truth once before the model runs (an unreadable or mismatched file is an
    error naming it, before any output exists); returns how many images there are of each ``(H, W)``."""
    sizes: dict[tuple[int, int], int] = {}
    for item in items:
        left, _ = read_item(item, input_bits)
        if item.gt is not None and "vis" in save:
            gt = read_depth(item.gt)
            if gt.shape != left.shape:
                raise ValueError(f"ground truth {item.gt} is {gt.shape}, the input {item.left} {left.shape}")
        key = (int(left.shape[0]), int(left.shape[1]))
        sizes[key] = sizes.get(key, 0) + 1
    return sizes


def aspect_warnings(sizes: Mapping[tuple[int, int], int], network: Sequence[int], tolerance: float = 0.05) -> list[str]:
    """A warning for each input size whose aspect ratio differs from the network's by more than ``tolerance``: the
    image is resized to the network size without keeping its aspect ratio (the model saw MS^2's frames only).

    Example:
        >>> aspect_warnings({(480, 640): 3, (512, 1280): 1}, (256, 640))[0][:56]
        'WARNING: 3 image(s) of 480x640 (width/height 1.33) are r'
    """
    net_h, net_w = int(network[0]), int(network[1])
    net_aspect = net_w / net_h
    out = []
    for (h, w), count in sorted(sizes.items()):
        aspect = w / h
        if abs(aspect / net_aspect - 1) > tolerance:
            out.append(
                f"WARNING: {count} image(s) of {h}x{w} (width/height {aspect:.2f}) are resized to the network's "
                f"{net_h}x{net_w} ({net_aspect:.2f}) without keeping the aspect ratio, so the scene looks stretched "
                "to a model trained on MS^2 frames and the depth is less reliable; crop or pad them to "
                f"{net_aspect:.2f}:1 first for the model's own geometry (the depth is resized back to {h}x{w})"
            )
    return out


def write_outputs(staging: Path, item: Item, raw: np.ndarray, depth: np.ndarray, save: Sequence[str]) -> list[str]:
    from PIL import Image

    written = []
    if "png" in save:
        Image.fromarray(depth_to_png(depth)).save(staging / f"{item.name}_depth.png")
        written.append(f"{item.name}_depth.png")
    if "npy" in save:
        np.save(staging / f"{item.name}_depth.npy", depth.astype(np.float32))
        written.append(f"{item.name}_depth.npy")
    if "vis" in save:
        gt = None
        if item.gt is not None:
            gt = read_depth(item.gt)
            if gt.shape != depth.shape:
                raise ValueError(f"ground truth {item.gt} is {gt.shape}, the input {item.left} {depth.shape}")
        title = item.left.name if item.right is None else f"{item.left.name} (stereo)"
        prediction_figure(staging / f"{item.name}_vis.png", thermal=raw, depth=depth, gt=gt, title=title)
        written.append(f"{item.name}_vis.png")
    return written


def output_names(item: Item, save: Sequence[str]) -> list[str]:
    return [
        f"{item.name}_{suffix}"
        for key, suffix in (("png", "depth.png"), ("npy", "depth.npy"), ("vis", "vis.png"))
        if key in save
    ]
