"""The two PNG decoders of the MS^2 reader (examples/ms2.py): OpenCV and wuffs (pywuffs, the ``fast-png`` extra).

Both decode losslessly, so every array must be the same bit for bit; wuffs must refuse damaged files as libpng
does (pywuffs skips the checksums unless told not to). The wuffs tests are skipped where pywuffs is not installed;
the OpenCV path is the one the rest of the reader's tests run there.
"""

from __future__ import annotations

import io
import re
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from PIL import Image

from rgbhs.data import png
from rgbhs.data.ms2 import MS2Dataset
from rgbhs.synthetic.writer import write_synthetic_ms2

needs_wuffs = pytest.mark.skipif(png._wuffs_module() is None, reason="pywuffs (the fast-png extra) not installed")


def _pillow_png(array: np.ndarray, **options) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(array).save(buffer, format="PNG", **options)
    return buffer.getvalue()


def _opencv_png(array: np.ndarray, level: int) -> bytes:
    ok, encoded = cv2.imencode(".png", array, [cv2.IMWRITE_PNG_COMPRESSION, level])
    assert ok
    return encoded.tobytes()


def _interlaced_png(array: np.ndarray) -> bytes:
    """An Adam7-interlaced PNG of a 16-bit greyscale or 8-bit RGB array, written by hand (filter 0 on every row):
    neither Pillow nor OpenCV writes interlaced files."""
    height, width = array.shape[:2]
    bit_depth, colour = (16, 0) if array.dtype == np.uint16 else (8, 2)
    passes = [(0, 0, 8, 8), (4, 0, 8, 8), (0, 4, 4, 8), (2, 0, 4, 4), (0, 2, 2, 4), (1, 0, 2, 2), (0, 1, 1, 2)]
    raw = bytearray()
    for x0, y0, dx, dy in passes:
        sub = array[y0::dy, x0::dx]
        for row in sub if sub.shape[0] and sub.shape[1] else []:  # an empty pass has no rows at all
            raw += b"\x00" + row.astype(">u2" if bit_depth == 16 else np.uint8).tobytes()

    def chunk(kind: bytes, body: bytes) -> bytes:
        return len(body).to_bytes(4, "big") + kind + body + zlib.crc32(kind + body).to_bytes(4, "big")

    header = width.to_bytes(4, "big") + height.to_bytes(4, "big") + bytes([bit_depth, colour, 0, 0, 1])
    return (
        b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(bytes(raw))) + chunk(b"IEND", b"")
    )


def _chunks(data: bytes) -> list[tuple[bytes, int, int]]:
    """(type, start of the chunk's data, its length) of every chunk of a PNG."""
    found, position = [], 8
    while position < len(data):
        length = int.from_bytes(data[position : position + 4], "big")
        found.append((data[position + 4 : position + 8], position + 8, length))
        position += 12 + length
    return found


# ------------------------------------------------------------------------------------------ choosing a decoder


def test_resolve_names_the_choices_on_a_wrong_name() -> None:
    with pytest.raises(ValueError, match=re.escape("('auto', 'wuffs', 'opencv')") + ".*'libpng'"):
        png.resolve_png_decoder("libpng")
    assert png.resolve_png_decoder("opencv") == "opencv"


def test_without_pywuffs_auto_is_opencv_and_wuffs_says_how_to_install(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(png._WUFFS, "module", None)
    assert png.resolve_png_decoder("auto") == "opencv"
    with pytest.raises(ValueError, match=re.escape("pip install 'thermo-distill[fast-png]'")):
        png.resolve_png_decoder("wuffs")


@needs_wuffs
def test_auto_is_wuffs_when_installed() -> None:
    assert png.resolve_png_decoder("auto") == "wuffs"


def test_dataset_refuses_an_unknown_decoder(tmp_path: Path) -> None:
    root = write_synthetic_ms2(tmp_path, thermal_size=(16, 40), rgb_size=(24, 76), frames_per_seq=1).root
    with pytest.raises(ValueError, match="png decoder must be one of"):
        MS2Dataset(root, "train", img_size=(16, 40), png_decoder="pillow")


# ------------------------------------------------------------------------------------------ the same arrays


def _variants() -> list[tuple[str, str, bytes]]:
    """(name, kind, PNG bytes): the layouts the reader accepts, written by two encoders with their filters and
    compression levels, odd sizes, and images large enough for several IDAT chunks."""
    rng = np.random.default_rng(0)
    smooth = np.add.outer(np.arange(301), np.arange(417)).astype(np.float64)
    grey16 = (smooth * 97 + rng.integers(0, 40, smooth.shape)).astype(np.uint16)  # Paeth/Up-friendly content
    full16 = rng.integers(0, 2**16, (37, 53), dtype=np.uint16)  # every bit, both bytes of the big-endian samples
    rgb = np.stack([grey16 % 256, (grey16 // 7) % 256, rng.integers(0, 256, grey16.shape)], -1).astype(np.uint8)
    rgba = np.concatenate([rgb[:37, :53], rng.integers(0, 256, (37, 53, 1), dtype=np.uint8)], -1)
    variants = []
    for name, array in (("grey16 smooth", grey16), ("grey16 full range", full16)):
        variants.append((f"{name} pillow", "thermal", _pillow_png(array)))
        for level in (0, 1, 9):
            variants.append((f"{name} opencv level {level}", "thermal", _opencv_png(array, level)))
    variants.append(("rgb pillow", "rgb", _pillow_png(rgb)))
    variants.append(("rgb pillow optimize", "rgb", _pillow_png(rgb, optimize=True)))
    for level in (0, 3, 9):
        variants.append((f"rgb opencv level {level}", "rgb", _opencv_png(rgb[..., ::-1], level)))
    keyed = rgb[:37, :53].copy()
    keyed[::5, ::3] = (10, 20, 30)  # the colour of the tRNS key: transparent in a viewer, a colour to the reader
    variants.append(("rgb tRNS key pillow", "rgb", _pillow_png(keyed, transparency=(10, 20, 30))))
    variants.append(("grey16 tRNS key pillow", "thermal", _pillow_png(full16, transparency=int(full16[0, 0]))))
    variants.append(("rgba pillow", "rgb", _pillow_png(rgba)))
    variants.append(("rgba opencv", "rgb", _opencv_png(rgba[..., [2, 1, 0, 3]], 3)))
    return variants


@needs_wuffs
@pytest.mark.parametrize(("name", "kind", "data"), _variants(), ids=lambda v: v if isinstance(v, str) else "")
def test_wuffs_and_opencv_decode_the_same_array(tmp_path: Path, name: str, kind: str, data: bytes) -> None:
    path = tmp_path / "image.png"
    path.write_bytes(data)
    wuffs, opencv = (png.read_png(path, kind, decoder=d) for d in ("wuffs", "opencv"))
    assert wuffs.dtype == opencv.dtype and wuffs.shape == opencv.shape
    np.testing.assert_array_equal(wuffs, opencv)
    if name.startswith("rgba") or "tRNS" in name:  # alpha (or the key) is ignored: neither composited nor blanked
        assert "tRNS" not in name or b"tRNS" in data  # the encoder really wrote the key
        source = np.asarray(Image.open(io.BytesIO(data)).convert("RGBA" if kind == "rgb" else "I;16"))
        np.testing.assert_array_equal(wuffs, source[..., :3] if kind == "rgb" else source)


@pytest.mark.parametrize("decoder", ["opencv", pytest.param("wuffs", marks=needs_wuffs)])
@pytest.mark.parametrize("kind", ["thermal", "rgb"])
def test_interlaced_pngs_are_read(tmp_path: Path, decoder: str, kind: str) -> None:
    """wuffs refuses interlaced 16-bit greyscale ("unsupported pixel format"); the reader then decodes it with OpenCV
    instead of failing on a valid file."""
    rng = np.random.default_rng(2)
    array = (
        rng.integers(0, 2**16, (37, 53), dtype=np.uint16)
        if kind == "thermal"
        else rng.integers(0, 256, (37, 53, 3), dtype=np.uint8)
    )
    path = tmp_path / "interlaced.png"
    path.write_bytes(_interlaced_png(array))
    assert path.read_bytes()[28] == 1  # the IHDR interlace method: Adam7
    np.testing.assert_array_equal(png.read_png(path, kind, decoder=decoder), array)


@needs_wuffs
def test_the_variants_cover_several_idat_chunks() -> None:
    idat_counts = [sum(kind == b"IDAT" for kind, _, _ in _chunks(data)) for _, _, data in _variants()]
    assert max(idat_counts) > 1, idat_counts


@needs_wuffs
def test_dataset_items_are_the_same_with_either_decoder(tmp_path: Path) -> None:
    root = write_synthetic_ms2(tmp_path, thermal_size=(32, 80), rgb_size=(48, 152), frames_per_seq=2).root
    for options in (dict(augment=True, stereo=True), dict(augment=False), dict(preprocess="device", augment=True)):
        items = [
            MS2Dataset(root, "train", img_size=(32, 80), seed=3, png_decoder=decoder, **options)[1]
            for decoder in ("wuffs", "opencv")
        ]
        assert items[0].keys() == items[1].keys()
        for key, value in items[0].items():
            if isinstance(value, torch.Tensor):
                assert torch.equal(value, items[1][key]), (options, key)
            else:
                assert value == items[1][key]


# ------------------------------------------------------------------------------------------ damaged files


def _damaged(data: bytes, where: str) -> bytes:
    """A copy of a PNG with one bit flipped in the zlib stream's Adler-32 (the chunk CRC recomputed, so only the
    zlib check can see it), or in the first IDAT chunk's CRC (only the PNG check can see it), or truncated."""
    if where == "truncated":
        return data[: len(data) * 2 // 3]
    idats = [chunk for chunk in _chunks(data) if chunk[0] == b"IDAT"]
    damaged = bytearray(data)
    if where == "crc":
        _, start, length = idats[0]
        damaged[start + length] ^= 0x01
        return bytes(damaged)
    kind, start, length = idats[-1]  # the Adler-32 is the last 4 bytes of the zlib stream
    damaged[start + length - 1] ^= 0x01
    crc = zlib.crc32(kind + bytes(damaged[start : start + length]))
    damaged[start + length : start + length + 4] = crc.to_bytes(4, "big")
    return bytes(damaged)


@pytest.mark.parametrize("decoder", ["opencv", pytest.param("wuffs", marks=needs_wuffs)])
@pytest.mark.parametrize("where", ["adler32", "crc", "truncated"])
def test_a_damaged_png_is_an_error_naming_the_file(tmp_path: Path, decoder: str, where: str) -> None:
    rng = np.random.default_rng(1)
    image = np.add.outer(np.arange(64), np.arange(96)).astype(np.uint16) * 300 + rng.integers(0, 9, (64, 96))
    path = tmp_path / "damaged.png"
    path.write_bytes(_damaged(_opencv_png(image.astype(np.uint16), 6), where))
    with pytest.raises(ValueError, match=re.escape(f"cannot read PNG {path}")):
        png.read_png(path, "thermal", decoder=decoder)


def test_the_transparency_key_is_found_before_the_image_data() -> None:
    """What routes an RGB file with a tRNS key to OpenCV (wuffs blanks the keyed pixels): runs without pywuffs too."""
    rgb = np.zeros((4, 6, 3), dtype=np.uint8)
    assert png._has_chunk_before_data(_pillow_png(rgb, transparency=(0, 0, 0)), b"tRNS")
    assert not png._has_chunk_before_data(_pillow_png(rgb), b"tRNS")
    assert not png._has_chunk_before_data(_pillow_png(rgb)[:40], b"tRNS")  # cut short: no chunk, no error
