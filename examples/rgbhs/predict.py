"""Depth from a trained thermal model (``student.pt`` of ``train_ms2.py``) on your own raw thermal images.

Mono: one image, folders or globs (``--input``, several allowed). Stereo: ``--left`` and ``--right`` folders paired
by file name, with the calibration as a ``calib.npy`` of MS^2 (``--calib``) or as ``--baseline`` (metres) and
``--fx`` (pixels, for the width of the raw images)::

    python examples/predict.py --checkpoint runs/synthetic_mono/student.pt --input my_frames/ --output out/
    python examples/predict.py --checkpoint runs/synthetic_stereo/student.pt --left L/ --right R/ \\
        --baseline 0.30 --fx 388 --output out/

Inputs are raw thermal images as cameras write them: 16-bit greyscale PNG or TIFF, or a 2-D ``.npy``. An 8-bit
image is refused (the preprocessing expects raw counts) unless ``--input-bits 8`` says that 8-bit is what you
have. Each image is preprocessed exactly as in training, by the function the reader itself calls for an evaluation
frame, ``rgbhs.data.transforms.preprocess_thermal`` (bilinear resize of the raw counts to the network size,
then the MSCRF normalization), and the prediction is resized back (bilinear) to the input size.

Outputs per input ``NAME.ext`` in ``--output``, chosen by ``--save`` (all three by default):

- ``png``: ``NAME_depth.png``, 16-bit, metres x 256 (the MS^2 ground-truth convention; 0 would mean missing);
- ``npy``: ``NAME_depth.npy``, float32 metres, ``(H, W)`` of the input;
- ``vis``: ``NAME_vis.png``, thermal | depth with a colour bar in metres; with ``--gt DIR`` (ground truth named like
  the inputs, MS^2 16-bit PNG or ``.npy`` metres) also the ground truth and the AbsRel error map.

Every input, pair and ground truth is checked before the model runs, and the outputs are written to a staging folder
in ``--output`` and moved into place only when every image succeeded: an error (naming the path) leaves nothing
half-written.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import shutil
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from rgbhs.checkpoint import load_checkpoint
from rgbhs.config import amp_choice, amp_dtype, device_supports_bf16, resolve_amp
from rgbhs.data.layout import calib_baseline_fx, read_calib
from rgbhs.data.transforms import preprocess_thermal, resize_bilinear
from rgbhs.models.config import MSCRFConfig
from rgbhs.models.mscrf import build_mscrf
from rgbhs.predict_io import (
    SAVE_CHOICES,
    Item,
    aspect_warnings,
    check_inputs,
    collect_inputs,
    find_gt,
    output_names,
    pair_stereo,
    read_item,
    write_outputs,
)


def load_student(path: str | os.PathLike[str], device: torch.device | str = "cpu") -> tuple[nn.Module, dict]:
    """The thermal model of a ``train_ms2.py`` checkpoint (``student.pt``, ``best.pt`` or ``last.pt``), in eval mode.

    Returns ``(model, checkpoint)``; the network input size is ``network_size(model, checkpoint)``.
    """

    ckpt = load_checkpoint(path)
    model = build_mscrf(MSCRFConfig.from_dict(ckpt["model_config"]))
    model.load_state_dict(ckpt["model"])
    return model.to(device).eval(), ckpt


def network_size(model: nn.Module, ckpt: dict | None = None) -> tuple[int, int]:
    """``(H, W)`` the model was trained at: the checkpoint's ``--img-size``, else the model config's."""
    settings = (ckpt or {}).get("settings") or {}
    size = settings.get("img_size") or model.config.img_size
    return int(size[0]), int(size[1])


def preprocess(raw: np.ndarray, size: Sequence[int]) -> Tensor:
    """Raw ``(H, W)`` counts -> the network input ``(3, h, w)``, exactly as ``MS2Dataset`` does in training."""
    return preprocess_thermal(raw, size)


def _autocast(device: torch.device, amp: bool | str) -> contextlib.AbstractContextManager:
    # False / "off": none; True / "auto": bf16 where the device has it, else fp16 (as train_ms2.py's --amp)
    dtype = amp_dtype(resolve_amp(amp, device.type, bf16_supported=device_supports_bf16(device.type)))
    if dtype is None:
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.type, dtype=dtype)


@torch.no_grad()
def predict_batch(
    model: nn.Module,
    left: Tensor,
    right: Tensor | None = None,
    baseline: Tensor | None = None,
    fx: Tensor | None = None,
    *,
    amp: bool | str = False,
) -> Tensor:
    """Depth ``(B, 1, h, w)`` float32 metres at the network size; stereo models take ``right``, ``baseline``, ``fx``
    (``(B,)``; ``fx`` in pixels of the network input). ``amp``: ``"bf16"``, ``"fp16"``, ``"off"``/False, or
    ``"auto"``/True (bf16 where the device has it, else fp16)."""
    device = next(model.parameters()).device
    with _autocast(device, amp):
        if getattr(model, "_stereo", False):
            if right is None or baseline is None or fx is None:
                raise ValueError("a stereo model needs the right image, the baseline and fx")
            out = model(left.to(device), right.to(device), baseline.to(device), fx.to(device), with_mono=False)
            depth = out["depth"]
        else:
            depth = model(left.to(device))
    return depth.float()


def plan(args: argparse.Namespace, stereo: bool) -> list[Item]:
    """The images to predict with their output names; checks pairing, ground truth and name clashes up front."""
    if stereo:
        if args.input:
            raise ValueError("the checkpoint holds a stereo model: give --left DIR and --right DIR, not --input")
        if args.left is None or args.right is None:
            raise ValueError("the checkpoint holds a stereo model: give --left DIR and --right DIR")
        items = [Item(left.stem, left, right) for left, right in pair_stereo(Path(args.left), Path(args.right))]
    else:
        if args.left is not None or args.right is not None:
            raise ValueError("--left/--right are for a stereo model; this checkpoint holds a mono model: use --input")
        if not args.input:
            raise ValueError("give --input (an image, a folder or a glob of raw thermal images)")
        items = [Item(path.stem, path) for path in collect_inputs(args.input)]
    seen: dict[str, Path] = {}
    for item in items:
        if item.name in seen and seen[item.name] != item.left:
            raise ValueError(
                f"{seen[item.name]} and {item.left} would write the same outputs ({item.name}_*): "
                "predict them in separate runs or rename one"
            )
        seen[item.name] = item.left
    items = list({item.name: item for item in items}.values())  # the same file given twice runs once
    if args.gt is not None:
        gt_dir = Path(args.gt)
        if not gt_dir.is_dir():
            raise FileNotFoundError(f"--gt: no such folder: {gt_dir}")
        for item in items:
            item.gt = find_gt(gt_dir, item.left)
    return items


def stereo_calibration(args: argparse.Namespace) -> tuple[float, float]:
    """(baseline m, fx px at the raw image width) from ``--calib`` or ``--baseline`` + ``--fx``."""
    if args.calib is not None:
        if args.baseline is not None or args.fx is not None:
            raise ValueError("give either --calib or --baseline with --fx, not both")
        return calib_baseline_fx(read_calib(args.calib), source=str(args.calib))
    if args.baseline is None or args.fx is None:
        raise ValueError("a stereo model needs the calibration: --calib calib.npy, or --baseline METRES and --fx PX")
    for flag, value in (("--baseline", args.baseline), ("--fx", args.fx)):
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{flag} must be a positive number, got {value}")
    return float(args.baseline), float(args.fx)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="predict.py",
        description="Depth from a trained thermal model (student.pt of train_ms2.py) on raw thermal images.",
    )
    p.add_argument("--checkpoint", type=Path, required=True, help="student.pt (or best.pt / last.pt)")
    p.add_argument("--input", nargs="+", default=None, help="mono: images, folders or glob patterns")
    p.add_argument("--left", type=Path, default=None, help="stereo: folder of left images")
    p.add_argument("--right", type=Path, default=None, help="stereo: folder of right images (same file names)")
    p.add_argument("--calib", type=Path, default=None, help="stereo: MS^2 calib.npy (baseline and fx)")
    p.add_argument("--baseline", type=float, default=None, help="stereo: baseline in metres")
    p.add_argument("--fx", type=float, default=None, help="stereo: focal length in pixels at the raw image width")
    p.add_argument("--gt", type=Path, default=None, help="folder of ground truth named like the inputs (for vis)")
    p.add_argument("--output", type=Path, required=True, help="output folder (created)")
    p.add_argument(
        "--save", nargs="+", choices=SAVE_CHOICES, default=list(SAVE_CHOICES), help="outputs per image [all]"
    )
    p.add_argument("--input-bits", type=int, choices=(8, 16), default=16, help="bit depth of the inputs [16]")
    p.add_argument("--batch-size", type=int, default=8, help="images per forward [8]")
    p.add_argument("--device", default=None, help="torch device [cuda if available, else cpu]")
    p.add_argument(
        "--amp",
        type=amp_choice,
        nargs="?",
        const="auto",
        default="off",
        metavar="{bf16,fp16,off,auto}",
        help="autocast; --amp alone (auto) is bf16 where the device has bfloat16, else fp16 [off]",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def _progress(total: int, enabled: bool):
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(total=total, desc="predict", unit="img", disable=not enabled, leave=False, dynamic_ncols=True)


def run(args: argparse.Namespace) -> dict[str, Any]:
    """The command (``main`` without the exit code); returns the summary numbers."""
    if args.batch_size < 1:
        raise ValueError(f"--batch-size must be >= 1, got {args.batch_size}")
    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    amp = resolve_amp(getattr(args, "amp", False), device.type, bf16_supported=device_supports_bf16(device.type))
    if amp == "bf16" and not device_supports_bf16(device.type):
        raise ValueError(f"--amp bf16: the {device.type} device {device} has no bfloat16; use --amp fp16 or off")
    model, ckpt = load_student(args.checkpoint, device)
    stereo = bool(getattr(model, "_stereo", False))
    items = plan(args, stereo)
    if not stereo and (args.calib is not None or args.baseline is not None or args.fx is not None):
        raise ValueError("--calib, --baseline and --fx are for a stereo model; this checkpoint holds a mono model")
    baseline, fx_raw = stereo_calibration(args) if stereo else (0.0, 0.0)
    size = network_size(model, ckpt)
    output = Path(args.output)
    if output.exists() and not output.is_dir():
        raise ValueError(f"--output {output} exists and is not a folder")
    output.mkdir(parents=True, exist_ok=True)
    clashes = [output / f for it in items for f in output_names(it, args.save) if (output / f).is_dir()]
    if clashes:
        raise ValueError(f"an output path is an existing folder: {clashes[0]}")
    for warning in aspect_warnings(check_inputs(items, args.input_bits, args.save), size):
        print(warning, flush=True)

    start = time.perf_counter()
    model_seconds = 0.0
    written: list[str] = []
    bar = _progress(len(items), not args.no_progress)
    staging = Path(tempfile.mkdtemp(prefix=".predict-", dir=output))
    try:
        for first in range(0, len(items), args.batch_size):
            chunk = items[first : first + args.batch_size]
            raws = [read_item(item, args.input_bits) for item in chunk]
            left = torch.stack([preprocess(left, size) for left, _ in raws])
            right = torch.stack([preprocess(r, size) for _, r in raws]) if stereo else None
            # fx of the raw image, scaled to the network width exactly as MS2Dataset does.
            fx = torch.tensor([fx_raw * size[1] / raw.shape[1] for raw, _ in raws], dtype=torch.float32)
            base = torch.full((len(chunk),), baseline, dtype=torch.float32)
            tick = time.perf_counter()
            depth = predict_batch(model, left, right, base, fx, amp=amp)
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            model_seconds += time.perf_counter() - tick
            for item, (raw, _), pred in zip(chunk, raws, depth.cpu(), strict=True):
                full = resize_bilinear(pred.double(), raw.shape).clamp_min(0)[0].numpy()  # back to the input size
                written += write_outputs(staging, item, raw, full, args.save)
            if bar is not None:
                bar.update(len(chunk))
        for name in written:  # every image succeeded: move the outputs into place
            os.replace(staging / name, output / name)
    finally:
        if bar is not None:
            bar.close()
        shutil.rmtree(staging, ignore_errors=True)
    seconds = time.perf_counter() - start
    summary = {
        "images": len(items),
        "ms_per_image": seconds / len(items) * 1e3,
        "model_ms_per_image": model_seconds / len(items) * 1e3,
        "output": str(output),
        "files": len(written),
    }
    print(
        f"predicted {len(items)} image(s) ({'stereo' if stereo else 'mono'}, network {size[0]}x{size[1]}, "
        f"{device.type}{'' if amp == 'off' else f', amp {amp}'}): {summary['ms_per_image']:.1f} ms per image "
        f"({summary['model_ms_per_image']:.1f} ms in the model); wrote {len(written)} file(s) "
        f"({', '.join(args.save)}) to {output}",
        flush=True,
    )
    return summary


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line (also callable in-process: ``main([...])``); returns 0."""
    args = build_parser().parse_args(argv)
    args.save = list(dict.fromkeys(args.save))
    run(args)
    return 0
