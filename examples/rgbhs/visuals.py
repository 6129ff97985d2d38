"""The pictures a run writes (``vis/*.png``): one evaluated frame with its RGB image, prediction and error."""

from __future__ import annotations

import functools
import importlib.util
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset

from rgbhs.data.ms2 import MS2Dataset
from rgbhs.data.transforms import IMAGENET_MEAN, IMAGENET_STD
from rgbhs.figures import evaluation_figure


def save_visual(
    path: Path,
    batch: Mapping[str, Any],
    pred: Tensor,
    index: int,
    *,
    split: str = "",
    rgb_source: VisualRGB | None = None,
) -> dict[str, Any]:
    """The picture of image ``index`` of a batch: 2 x 3 panels (``figures.evaluation_figure``), the RGB image with
    its luminance confidence, the thermal input, prediction and ground truth with one colour bar in metres, the
    AbsRel error map and predicted against true depth; the title names the split, the frame and its AbsRel.

    The RGB image comes from the batch when it has one (``rgb``, ``confidence``), else from ``rgb_source``.
    Returns ``evaluation_figure``'s dict (``abs_rel``, ``panels``, ``path``).
    """

    seq, frame = _batch_value(batch, "seq", index), _batch_value(batch, "frame", index)
    rgb, confidence = None, None
    if "rgb" in batch:
        mean = torch.tensor(IMAGENET_MEAN).view(3, 1, 1)
        std = torch.tensor(IMAGENET_STD).view(3, 1, 1)
        rgb = ((batch["rgb"][index].float().cpu() * std + mean) * 255).permute(1, 2, 0).numpy()
        if "confidence" in batch:
            confidence = float(batch["confidence"][index])
    elif rgb_source is not None and seq is not None and frame is not None:
        rgb, confidence = rgb_source(seq, frame)
    return evaluation_figure(
        path,
        thermal=batch["thermal"][index, 0].float().cpu().numpy(),
        pred=pred[index, 0].float().cpu().numpy(),
        gt=batch["depth"][index, 0].float().cpu().numpy(),
        rgb=rgb,
        confidence=confidence,
        split=split or "eval",
        frame=f"{seq}/{frame}" if seq is not None else str(frame),
    )


@functools.cache
def can_draw() -> bool:
    """Whether matplotlib is installed; without it, one warning and no pictures (training runs on)."""
    if importlib.util.find_spec("matplotlib") is not None:
        return True
    print('WARNING: matplotlib is not installed: no vis/*.png pictures (pip install -e ".[examples]")', flush=True)
    return False


def _batch_value(batch: Mapping[str, Any], key: str, index: int) -> Any:
    value = batch.get(key)
    return value[index] if isinstance(value, (list, tuple)) else value


class VisualRGB:
    """The RGB image (0..255, ``(H, W, 3)``) and luminance confidence of a frame, for the pictures only.

    Evaluation reads no RGB; the few pictured frames are read again, with RGB, through an ``MS2Dataset`` twin of
    the evaluated one, so the image and the confidence are exactly what training computes. Without RGB files (or
    for another dataset) the picture says "no RGB image".
    """

    def __init__(self, dataset: Dataset) -> None:
        self.dataset = dataset
        self.twin: MS2Dataset | None = None
        self.index: dict[tuple[str, str], int] = {}
        self.available = isinstance(dataset, MS2Dataset)

    def __call__(self, seq: str, frame: str) -> tuple[np.ndarray | None, float | None]:
        if not self.available:
            return None, None
        if self.twin is None:
            ds = self.dataset
            try:
                self.twin = MS2Dataset(
                    ds.root,
                    ds.split,
                    img_size=ds.img_size,
                    depth_folder=ds.depth_folder,
                    with_rgb=True,
                    sample_step=ds.sample_step,
                    max_thermal=ds.max_thermal,
                )
            except FileNotFoundError:  # a dataset without RGB images: pictures without the RGB panel
                self.available = False
                return None, None
            self.index = {sample: i for i, sample in enumerate(self.twin.samples)}
        if (seq, frame) not in self.index:
            return None, None
        item = self.twin[self.index[(seq, frame)]]
        mean = torch.tensor(IMAGENET_MEAN).view(3, 1, 1)
        std = torch.tensor(IMAGENET_STD).view(3, 1, 1)
        rgb = ((item["rgb"] * std + mean) * 255).clamp(0, 255).permute(1, 2, 0).numpy()
        return rgb, float(item["confidence"])
