"""The command line of ``examples/export.py``: export a ``student.pt`` to ONNX and ``torch.export`` and check parity
(see :mod:`rgbhs.export`)."""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from rgbhs.export import (
    DEFAULT_OPSET,
    DEFAULT_RTOL,
    FORMATS,
    example_inputs,
    export_onnx,
    export_program,
    wrap_for_export,
)
from rgbhs.onnx_check import parity
from rgbhs.predict import load_student, network_size

OUTPUT_SUFFIXES = (".onnx", ".pt2")


def output_stem(output: str | Path | None, checkpoint: str | Path) -> Path:
    """The stem of the files written: ``--output`` with a ``.onnx``/``.pt2`` suffix dropped (``--output x.onnx``
    writes ``x.onnx``, not ``x.onnx.onnx``), else the checkpoint's path without its suffix.

    Example:
        >>> output_stem("out/model.onnx", "run/student.pt"), output_stem(None, "run/student.pt")
        (PosixPath('out/model'), PosixPath('run/student'))
    """
    if output is None:
        return Path(checkpoint).with_suffix("")
    output = Path(output)
    return output.with_suffix("") if output.suffix in OUTPUT_SUFFIXES else output


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="export.py",
        description="Export student.pt (train_ms2.py) to ONNX and torch.export, and check parity with eager PyTorch.",
    )
    p.add_argument("--checkpoint", type=Path, required=True, help="student.pt (or best.pt / last.pt)")
    p.add_argument(
        "--output",
        type=Path,
        default=None,
        help="output stem: STEM.onnx, STEM.pt2 (a .onnx or .pt2 suffix is dropped) [beside the checkpoint]",
    )
    p.add_argument("--format", nargs="+", choices=FORMATS, default=list(FORMATS), help="what to write [both]")
    p.add_argument("--opset", type=int, default=DEFAULT_OPSET, help=f"ONNX opset [{DEFAULT_OPSET}]")
    p.add_argument("--batch", type=int, default=2, help="batch of the example and parity inputs [2]")
    p.add_argument(
        "--rtol",
        type=float,
        default=DEFAULT_RTOL,
        help=f"largest allowed relative depth difference from eager PyTorch [{DEFAULT_RTOL:g}]",
    )
    return p


def run(args: argparse.Namespace) -> tuple[int, dict[str, Any]]:
    """The command; returns (exit status, results)."""

    if args.batch < 2:
        raise ValueError(f"--batch must be >= 2 (batch 1 is checked as well), got {args.batch}")
    if not (args.rtol > 0 and math.isfinite(args.rtol)):
        raise ValueError(f"--rtol must be a positive number, got {args.rtol}")
    formats = list(dict.fromkeys(args.format))
    if "onnx" in formats:
        try:
            import onnx  # noqa: F401
            import onnxruntime  # noqa: F401
        except ImportError as error:
            raise ValueError(
                f'--format onnx needs onnx and onnxruntime ({error}): pip install -e ".[export]"'
            ) from error
    model, ckpt = load_student(args.checkpoint, "cpu")
    size = network_size(model, ckpt)
    wrapper = wrap_for_export(model)
    inputs = example_inputs(wrapper, size, args.batch)
    stem = output_stem(args.output, args.checkpoint)
    kind = "stereo" if wrapper.stereo else "mono"
    print(f"exporting {args.checkpoint} ({kind}, {model.config.encoder}, {size[0]}x{size[1]}, dynamic batch)")

    start = time.perf_counter()
    program = export_program(wrapper, inputs)
    paths: dict[str, Path] = {}
    if "export" in formats:
        paths["export"] = stem.with_name(stem.name + ".pt2")
        paths["export"].parent.mkdir(parents=True, exist_ok=True)
        torch.export.save(program, str(paths["export"]))
    if "onnx" in formats:
        metadata = {
            "producer": "thermo_distill examples/export.py",
            "mode": kind,
            "img_size": f"{size[0]} {size[1]}",
            "inputs": ", ".join(wrapper.input_names),
            "depth_unit": "metres",
            "preprocessing": "raw counts -> bilinear resize to img_size -> ms2.normalize_thermal (3 channels)",
        }
        paths["onnx"] = export_onnx(
            program, wrapper, inputs, stem.with_name(stem.name + ".onnx"), opset=args.opset, metadata=metadata
        )
    print(f"exported in {time.perf_counter() - start:.1f} s: " + ", ".join(str(p) for p in paths.values()))

    results = parity(wrapper, inputs, onnx_path=paths.get("onnx"), program_path=paths.get("export"))
    status = 0
    labels = {"onnx": "onnxruntime (CPU)", "export": "torch.export program"}
    for fmt, values in results.items():
        ok = values["depth_rel"] <= args.rtol
        status = status or (0 if ok else 1)
        extra = (
            f"; disparity max abs {values['disparity_abs']:.3g} px, max rel {values['disparity_rel']:.3g}"
            if "disparity_abs" in values
            else ""
        )
        print(
            f"parity {labels[fmt]} vs eager PyTorch (batch 1 and {args.batch}): depth max abs "
            f"{values['depth_abs']:.3g} m, max rel {values['depth_rel']:.3g}{extra} -> "
            + ("OK" if ok else "FAILED")
            + f" (tolerance: rel {args.rtol:g})"
        )
    return status, {"paths": {k: str(v) for k, v in paths.items()}, "parity": results}


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns 0, or 1 when an exported model differs from eager PyTorch beyond --rtol."""
    status, _ = run(build_parser().parse_args(argv))
    return status
