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

The inputs are preprocessed thermal images (``examples/predict.py`` shows how:
``rgbhs.data.transforms.resize_bilinear`` of the raw counts, then ``normalize_thermal``). The model is
exported in eval mode under ``torch.no_grad``: the graph is
the inference graph, and the cost volume's custom autograd function (a memory-saving backward for training) is not
in it, its forward being the plain computation that ``build_cost_volume`` runs without gradients.

Parity check (part of the command): onnxruntime (CPU) and the loaded ``torch.export`` program are run on the same
inputs as eager PyTorch, at two batch sizes (1 and ``--batch``, which also checks the dynamic batch); the maximum
absolute (m) and relative depth difference are printed, and the exit status is 1 when a relative difference
exceeds ``--rtol`` (2 for a usage error). ``onnx`` and ``onnxruntime`` are in the ``export`` extra
(``pip install -e ".[export]"``).
"""

from __future__ import annotations

import contextlib
import io
import logging
import os
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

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
