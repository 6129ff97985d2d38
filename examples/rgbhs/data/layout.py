"""The MS^2 folder layout: split files, sequences, frames and the calibration (``calib.npy``).

::

    <root>/{train,val,test_day,test_night,test_rainy}_list.txt        one sequence name a line
    <root>/sync_data/<seq>/calib.npy                                   pickled dict, translations in mm
    <root>/sync_data/<seq>/{thr,rgb}/{img_left,img_right}/NNNNNN.png   16-bit thermal, 8-bit RGB
    <root>/proj_depth/<seq>/thr/<depth_folder>/NNNNNN.png              uint16, metres * 256, 0 = missing
"""

from __future__ import annotations

import os
import pickle
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

SPLITS = ("train", "val", "test_day", "test_night", "test_rainy")


# Some MSCRF scripts call the rain split "test_rain"; the file on disk is test_rainy_list.txt.
SPLIT_ALIASES = {"test_rain": "test_rainy"}


DEFAULT_SAMPLE_STEP = {"train": 1, "val": 3, "test_day": 10, "test_night": 10, "test_rainy": 10}


DEPTH_SCALE = 256.0  # depth PNGs store metres * 256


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


def require_dir(path: Path, what: str) -> Path:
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
    seq_dir = require_dir(Path(root) / "sync_data" / seq, "sequence folder")
    folder = require_dir(seq_dir / "thr" / "img_left", "thermal left folder")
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


def principal_point(calib: Mapping[str, Any]) -> tuple[float, float]:
    K = np.asarray(calib["K_thrL"], dtype=np.float64)
    return float(K[0, 2]), float(K[1, 2])
