"""Paper Table 6: parameters, FLOPs and ms per image of the thermal model, and its ONNX CPU timing."""

from __future__ import annotations

import argparse
import copy
import json
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from torch import nn

from rgbhs.build import model_config
from rgbhs.models.config import MSCRFConfig
from rgbhs.models.mscrf import build_mscrf
from rgbhs.onnx_check import onnx_cpu_timing
from rgbhs.runtime import Runtime


@torch.no_grad()
def profile_thermal_model(
    model: nn.Module, img_size: Sequence[int], device: torch.device, *, warmup: int = 3, reps: int = 10
) -> dict[str, float]:
    """Parameters (M), FLOPs of one image (torch.utils.flop_counter) and ms per image (batch 1) of the thermal model.

    ``FlopCounterMode`` counts a multiply-add as 2 FLOPs; fvcore (used by the MSCRF timing script) counts it as 1,
    so ``macs_g`` (= flops / 2) is the number to compare with fvcore-based tables.
    """
    from torch.utils.flop_counter import FlopCounterMode

    model = model.to(device).eval()
    x = torch.randn(1, 3, *img_size, device=device)
    stereo = getattr(model, "_stereo", False)

    def run() -> Any:
        return model(x, x, 0.3, 100.0, with_mono=False) if stereo else model(x)

    counter = FlopCounterMode(display=False)
    with counter:
        run()
    flops = float(counter.get_total_flops())
    for _ in range(warmup):
        run()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    start = time.perf_counter()
    for _ in range(reps):
        run()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    ms = (time.perf_counter() - start) / reps * 1000
    params = sum(p.numel() for p in model.parameters())
    encoder = sum(p.numel() for p in model.encoder.parameters())
    return {
        "params_m": params / 1e6,
        "encoder_params_m": encoder / 1e6,
        "flops_g": flops / 1e9,
        "macs_g": flops / 2e9,
        "ms_per_image": ms,
    }


def load_model(ckpt: Mapping[str, Any], device: torch.device) -> nn.Module:
    config = MSCRFConfig.from_dict(ckpt["model_config"])
    model = build_mscrf(config)
    model.load_state_dict(ckpt["model"])
    return model.to(device)


def profile_run(args: argparse.Namespace, rt: Runtime, ckpt: Mapping[str, Any] | None) -> int:
    model = load_model(ckpt, rt.device) if ckpt is not None else build_mscrf(model_config(args))
    if rt.main:
        result = profile_thermal_model(model, args.img_size, rt.device)
        h, w = args.img_size
        lines = [
            f"thermal {args.mode} model ({model.config.encoder}, {h}x{w}, batch 1, {rt.device.type}):",
            f"  model size   {result['params_m']:.2f} M parameters (encoder {result['encoder_params_m']:.2f} M)",
            f"  FLOPs        {result['flops_g']:.2f} G ({result['flops_g'] / 1e3:.4f} T; "
            f"{result['macs_g']:.2f} G multiply-adds, fvcore's count)",
            f"  inference    {result['ms_per_image']:.2f} ms per image",
        ]
        lines.append(_profile_onnx(model, args, result))
        rt.print("\n".join(lines))
        (Path(args.output_dir) / "profile.json").write_text(json.dumps(result, indent=1))
    return 0


def _profile_onnx(model: nn.Module, args: argparse.Namespace, result: dict[str, Any]) -> str:
    """The ONNX line of --profile (and its keys in ``result``): onnxruntime against eager PyTorch, both on the CPU."""
    if args.no_onnx:
        return "  ONNX         skipped (--no-onnx)"
    try:
        import onnx  # noqa: F401
        import onnxruntime  # noqa: F401
    except ImportError as error:
        return f'  ONNX         skipped: {error.name} is not installed (pip install -e ".[export]")'

    timing = onnx_cpu_timing(copy.deepcopy(model).cpu(), args.img_size)
    result.update(timing)
    onnx_ms, eager_ms = timing["onnx_cpu_ms_per_image"], timing["eager_cpu_ms_per_image"]
    return (
        f"  ONNX (CPU)   {onnx_ms:.2f} ms per image with onnxruntime vs {eager_ms:.2f} ms eager PyTorch on the CPU "
        f"({eager_ms / onnx_ms:.2f}x; {int(timing['threads'])} thread(s), batch 1, median of interleaved runs)"
    )
