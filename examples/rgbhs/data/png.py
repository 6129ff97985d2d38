"""PNG decoding for the MS^2 reader: wuffs (``pywuffs``, the ``fast-png`` extra) when installed, else OpenCV,
the same arrays either way (``resolve_png_decoder``); 16-bit thermal and depth, 8-bit RGB."""

from __future__ import annotations

import os
import threading
from pathlib import Path
from typing import Any

import cv2
import numpy as np

PNG_DECODERS = ("auto", "wuffs", "opencv")  # see resolve_png_decoder


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


_PNG_COLOR_TYPES = {0: "greyscale", 2: "RGB", 3: "palette", 4: "greyscale+alpha", 6: "RGBA"}


# kind -> (bit depth, accepted PNG colour types, description)
_PNG_KINDS = {
    "thermal": (16, (0,), "a 16-bit greyscale PNG of raw thermal counts"),
    "depth": (16, (0,), "a 16-bit greyscale PNG of depth * 256"),
    "rgb": (8, (2, 6), "an 8-bit RGB PNG"),
}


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


def _has_chunk_before_data(data: bytes, name: bytes) -> bool:
    """Whether the PNG ``data`` has a ``name`` chunk before its first IDAT (ancillary chunks such as tRNS must)."""
    position = 8
    while position + 8 <= len(data):
        length = int.from_bytes(data[position : position + 4], "big")
        kind = data[position + 4 : position + 8]
        if kind == name:
            return True
        if kind == b"IDAT":
            return False
        position += 12 + length  # length, type, data, CRC
    return False


def _decode_bytes(data: bytes, color_type: int, decoder: str) -> tuple[np.ndarray | None, str]:
    """``(array, "")`` of a PNG's bytes whose header was checked, or ``(None, why)``: by wuffs, or by OpenCV for
    ``decoder="opencv"``, for a file wuffs refuses (it does not take every valid PNG: interlaced 16-bit grey), and for
    an RGB file with a tRNS transparency key (wuffs blanks the keyed pixels).
    RGB (colour types 2 and 6) in R, G, B order, ``(H, W, 3)`` from OpenCV (alpha dropped by libpng) or ``(H, W, 4)``
    from wuffs (a fourth channel, alpha or 255, to be ignored)."""
    wuffs_error = ""
    # An RGB file with a transparency key (tRNS) comes out of wuffs as transparent black where the key matches; its
    # colours are what the reader needs (alpha is ignored), and OpenCV gives them.
    if decoder == "wuffs" and not (color_type == 2 and _has_chunk_before_data(data, b"tRNS")):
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


def decode_png(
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
    return decode_png(Path(path), kind, header_only=True)[1]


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
    array, _ = decode_png(Path(path), kind, decoder=resolve_png_decoder(decoder))
    if kind == "rgb":
        return np.ascontiguousarray(array[..., :3])
    return array
