"""Parity and speed of an exported model: onnxruntime and ``torch.export`` against eager PyTorch."""

from __future__ import annotations

import math
import os
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import torch
from torch import Tensor, nn

from rgbhs.export import DEFAULT_OPSET, ExportWrapper, example_inputs, export_onnx, export_program, wrap_for_export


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
