"""Export a trained thermal model (``student.pt`` of ``train_ms2.py``) to ONNX and to a ``torch.export`` program,
and check that the exported models compute what eager PyTorch computes.

::

    python examples/export.py --checkpoint runs/synthetic_mono/student.pt              # both formats
    python examples/export.py --checkpoint runs/synthetic_stereo/student.pt --format onnx

Writes beside the checkpoint (or to ``--output STEM``): ``STEM.onnx`` (``torch.onnx.export`` with the dynamo
exporter, opset ``--opset``) and ``STEM.pt2`` (``torch.export.save``). Both have a dynamic batch dimension; the
image size is the network size the model was trained at.

- Mono: input ``thermal`` ``(B, 3, H, W)`` float32, output ``depth`` ``(B, 1, H, W)`` metres.
- Stereo: inputs ``left``, ``right`` ``(B, 3, H, W)``, ``baseline`` ``(B,)`` metres and ``fx`` ``(B,)`` pixels of
  the network input (the calibration is an input, so one model serves any rig); outputs ``depth`` and
  ``disparity`` ``(B, 1, H, W)``.

The inputs are preprocessed thermal images (``examples/predict.py`` shows how: ``ms2.resize_bilinear`` of the raw
counts, then ``ms2.normalize_thermal``). The model is exported in eval mode under ``torch.no_grad``: the graph is
the inference graph, and the cost volume's custom autograd function (a memory-saving backward for training) is not
in it, its forward being the plain computation that ``build_cost_volume`` runs without gradients.

Parity check (part of the command): onnxruntime (CPU) and the loaded ``torch.export`` program are run on the same
inputs as eager PyTorch, at two batch sizes (1 and ``--batch``, which also checks the dynamic batch); the maximum
absolute (m) and relative depth difference are printed, and the exit status is 1 when a relative difference
exceeds ``--rtol`` (2 for a usage error). ``onnx`` and ``onnxruntime`` are in the ``export`` extra
(``pip install -e ".[export]"``).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import logging
import math
import os
import sys
import tempfile
import time
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

_EXAMPLES = str(Path(__file__).resolve().parent)
if _EXAMPLES not in sys.path:
    sys.path.insert(0, _EXAMPLES)

__all__ = [
    "FORMATS",
    "ExportWrapper",
    "StereoExportWrapper",
    "build_parser",
    "example_inputs",
    "export_onnx",
    "export_program",
    "main",
    "onnx_cpu_timing",
    "parity",
    "wrap_for_export",
]

FORMATS = ("onnx", "export")
DEFAULT_OPSET = 18
DEFAULT_RTOL = 1e-4


class ExportWrapper(nn.Module):
    """The thermal model with plain tensor inputs and outputs (what ONNX and ``torch.export`` need); build it with
    :func:`wrap_for_export`. Mono: ``forward(thermal) -> depth``."""

    stereo = False
    input_names: tuple[str, ...] = ("thermal",)
    output_names: tuple[str, ...] = ("depth",)

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, thermal: Tensor) -> Tensor:
        return self.model(thermal)


class StereoExportWrapper(ExportWrapper):
    """Stereo: ``forward(left, right, baseline, fx) -> (depth, disparity)``; baseline and fx ``(B,)``."""

    stereo = True
    input_names = ("left", "right", "baseline", "fx")
    output_names = ("depth", "disparity")

    def forward(self, left: Tensor, right: Tensor, baseline: Tensor, fx: Tensor) -> tuple[Tensor, Tensor]:  # type: ignore[override]
        out = self.model(left, right, baseline, fx, with_mono=False)
        return out["depth"], out["disparity"]


def wrap_for_export(model: nn.Module) -> ExportWrapper:
    """:class:`StereoExportWrapper` for an ``MSCRFStereo``, else :class:`ExportWrapper`; in eval mode."""
    cls = StereoExportWrapper if getattr(model, "_stereo", False) else ExportWrapper
    return cls(model).eval()


def example_inputs(wrapper: ExportWrapper, img_size: Sequence[int], batch: int, *, seed: int = 0) -> tuple[Tensor, ...]:
    """Inputs of the exported model: normalized-thermal-like noise; in stereo the right view is the left one
    shifted by 4 px, with a baseline of 0.3 m and ``fx = 0.6 W`` (an MS^2-like rig)."""
    generator = torch.Generator().manual_seed(seed)
    h, w = int(img_size[0]), int(img_size[1])
    left = torch.randn(batch, 3, h, w, generator=generator)
    if not wrapper.stereo:
        return (left,)
    right = torch.roll(left, shifts=-4, dims=-1)
    return left, right, torch.full((batch,), 0.3), torch.full((batch,), 0.6 * w)


def _dynamic_shapes(wrapper: ExportWrapper) -> tuple[dict[int, Any], ...]:
    batch = torch.export.Dim("batch", min=1, max=4096)
    return tuple({0: batch} for _ in wrapper.input_names)


def export_program(wrapper: ExportWrapper, inputs: tuple[Tensor, ...]) -> torch.export.ExportedProgram:
    """``torch.export.export`` of the eval-mode model with a dynamic batch, under ``torch.no_grad``."""
    wrapper.eval()
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        return torch.export.export(wrapper, inputs, dynamic_shapes=_dynamic_shapes(wrapper), strict=False)


def export_onnx(
    program: torch.export.ExportedProgram,
    wrapper: ExportWrapper,
    inputs: tuple[Tensor, ...],
    path: str | os.PathLike[str],
    *,
    opset: int = DEFAULT_OPSET,
    metadata: dict[str, str] | None = None,
    quiet: bool = True,
) -> Path:
    """The exported program to an ONNX file (``torch.onnx.export``, the dynamo exporter), with ``metadata`` in
    its ``metadata_props``, checked by ``onnx.checker``; returns the path."""
    import onnx

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sink = io.StringIO()
    redirect = contextlib.redirect_stdout(sink) if quiet else contextlib.nullcontext()
    # The exporter's progress lines (stdout) and the optimizer's notes on ops it leaves unfolded (logging warnings).
    optimizer_log = logging.getLogger("onnxscript")
    level = optimizer_log.level
    if quiet:
        optimizer_log.setLevel(logging.ERROR)
    try:
        with torch.no_grad(), redirect, warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            torch.onnx.export(
                program,
                inputs,
                str(path),
                input_names=list(wrapper.input_names),
                output_names=list(wrapper.output_names),
                opset_version=opset,
                dynamo=True,
                external_data=_needs_external_data(program),
            )
    finally:
        optimizer_log.setLevel(level)
    proto = onnx.load(str(path), load_external_data=False)
    for key, value in (metadata or {}).items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.save(proto, str(path))
    onnx.checker.check_model(str(path))
    return path


def _needs_external_data(program: torch.export.ExportedProgram) -> bool:
    """Weights in a separate ``.onnx.data`` file only when one protobuf (2 GiB at most) cannot hold them."""
    size = sum(t.numel() * t.element_size() for t in program.state_dict.values())
    return size > 1.8 * 2**30


def _differences(got: Tensor, want: Tensor) -> tuple[float, float]:
    """(max |got - want|, max |got - want| / |want|) in float64."""
    got, want = got.double(), want.double()
    if got.shape != want.shape:
        raise ValueError(f"exported output has shape {tuple(got.shape)}, eager {tuple(want.shape)}")
    if not torch.isfinite(got).all():
        return math.inf, math.inf
    diff = (got - want).abs()
    return float(diff.max()), float((diff / want.abs().clamp_min(1e-12)).max())


def _onnx_session(path: str | os.PathLike[str], threads: int | None = None):
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.log_severity_level = 3  # errors only: not its notes on nodes it cannot constant-fold
    if threads is not None:
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"])


def parity(
    wrapper: ExportWrapper,
    inputs: tuple[Tensor, ...],
    *,
    onnx_path: str | os.PathLike[str] | None = None,
    program_path: str | os.PathLike[str] | None = None,
) -> dict[str, dict[str, float]]:
    """Max absolute (m) and relative differences of the exported models' outputs from eager PyTorch.

    Returns ``{"onnx": {"depth_abs", "depth_rel", ("disparity_abs", "disparity_rel")}, "export": {...}}`` for the
    formats given; each maximum is over the batch of ``inputs`` and over its first image alone (batch 1).
    """
    wrapper.eval()
    batches = [tuple(x[:1] for x in inputs), inputs]
    with torch.no_grad():
        eager = [_as_tuple(wrapper(*b)) for b in batches]
    runners = {}
    if onnx_path is not None:
        session = _onnx_session(onnx_path)

        def run_onnx(*b: Tensor) -> tuple[Tensor, ...]:
            feeds = {name: x.numpy() for name, x in zip(wrapper.input_names, b, strict=True)}
            return tuple(torch.from_numpy(y) for y in session.run(list(wrapper.output_names), feeds))

        runners["onnx"] = run_onnx
    if program_path is not None:
        loaded = torch.export.load(str(program_path)).module()

        def run_program(*b: Tensor) -> tuple[Tensor, ...]:
            with torch.no_grad():
                return _as_tuple(loaded(*b))

        runners["export"] = run_program
    results: dict[str, dict[str, float]] = {}
    for fmt, runner in runners.items():
        worst: dict[str, float] = {}
        for b, want in zip(batches, eager, strict=True):
            for name, got_y, want_y in zip(wrapper.output_names, runner(*b), want, strict=True):
                abs_diff, rel_diff = _differences(got_y, want_y)
                worst[f"{name}_abs"] = max(worst.get(f"{name}_abs", 0.0), abs_diff)
                worst[f"{name}_rel"] = max(worst.get(f"{name}_rel", 0.0), rel_diff)
        results[fmt] = worst
    return results


def _as_tuple(y: Tensor | tuple[Tensor, ...]) -> tuple[Tensor, ...]:
    return y if isinstance(y, tuple) else (y,)


def onnx_cpu_timing(
    model: nn.Module, img_size: Sequence[int], *, warmup: int = 3, reps: int = 10, opset: int = DEFAULT_OPSET
) -> dict[str, float]:
    """ms per image (batch 1) on the CPU of the model exported to ONNX (onnxruntime) and of eager PyTorch, measured
    in the same call with the same number of threads (``torch.get_num_threads()``), interleaved.

    Returns ``{"onnx_cpu_ms_per_image", "eager_cpu_ms_per_image", "threads"}``. Raises ``ImportError`` without
    onnx / onnxruntime.
    """
    import onnxruntime  # noqa: F401 - fail early and clearly when it is missing

    cpu_model = model.to("cpu").eval()
    wrapper = wrap_for_export(cpu_model)
    # Traced at batch 2 (an example batch of 1 would specialize the dynamic batch to 1), timed at batch 1.
    traced = example_inputs(wrapper, img_size, 2)
    inputs = tuple(x[:1] for x in traced)
    threads = torch.get_num_threads()
    with tempfile.TemporaryDirectory(prefix="thermo_distill_onnx_") as folder:
        path = Path(folder) / "model.onnx"
        export_onnx(export_program(wrapper, traced), wrapper, traced, path, opset=opset)
        session = _onnx_session(path, threads)
        feeds = {name: x.numpy() for name, x in zip(wrapper.input_names, inputs, strict=True)}

        def run_onnx() -> None:
            session.run(list(wrapper.output_names), feeds)

        def run_eager() -> None:
            with torch.no_grad():
                wrapper(*inputs)

        for _ in range(warmup):
            run_onnx()
            run_eager()
        times: dict[str, list[float]] = {"onnx": [], "eager": []}
        for _ in range(reps):  # interleaved, so a load change on the machine hits both alike
            for name, fn in (("onnx", run_onnx), ("eager", run_eager)):
                start = time.perf_counter()
                fn()
                times[name].append(time.perf_counter() - start)
    median = {name: sorted(values)[len(values) // 2] * 1e3 for name, values in times.items()}
    return {
        "onnx_cpu_ms_per_image": median["onnx"],
        "eager_cpu_ms_per_image": median["eager"],
        "threads": float(threads),
    }


# ======================================================================================================================
# command line
# ======================================================================================================================
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="export.py",
        description="Export student.pt (train_ms2.py) to ONNX and torch.export, and check parity with eager PyTorch.",
    )
    p.add_argument("--checkpoint", type=Path, required=True, help="student.pt (or best.pt / last.pt)")
    p.add_argument("--output", type=Path, default=None, help="output stem: STEM.onnx, STEM.pt2 [beside the checkpoint]")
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
    from predict import load_student, network_size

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
    stem = Path(args.output) if args.output is not None else Path(args.checkpoint).with_suffix("")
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


if __name__ == "__main__":
    try:
        sys.exit(main())
    except (ValueError, FileNotFoundError) as error:
        print(f"export.py: error: {error}", file=sys.stderr)
        sys.exit(2)
