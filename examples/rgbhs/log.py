"""The run's log: ``log.jsonl`` (strict JSON) and TensorBoard, a resumed run's log truncated to its step, and
the progress bars."""

from __future__ import annotations

import json
import math
import os
import warnings
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from rgbhs.runtime import Runtime


class Logger:
    """JSONL always, TensorBoard when importable; rank 0 only."""

    def __init__(self, output_dir: Path, rt: Runtime, *, append: bool, resume_step: int | None = None) -> None:
        self.active = rt.main
        self.file = None
        self.writer = None
        if not self.active:
            return
        path = output_dir / "log.jsonl"
        if append and resume_step is not None and path.is_file():
            _truncate_log(path, resume_step)
        self.file = open(path, "a" if append else "w", encoding="utf-8")  # noqa: SIM115
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(log_dir=str(output_dir / "tensorboard"))
        except ImportError:
            self.writer = None

    def log(self, kind: str, step: int, values: Mapping[str, Any], **fields: Any) -> None:
        if not self.active:
            return
        record = {"type": kind, "step": step, **fields, **values}
        # strict JSON: NaN/Inf (which json writes as bare NaN, not valid JSON) are written as null
        record = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in record.items()}
        self.file.write(json.dumps(record, allow_nan=False) + "\n")
        self.file.flush()
        if self.writer is not None:
            for key, value in values.items():
                if isinstance(value, (int, float)) and math.isfinite(value):
                    self.writer.add_scalar(f"{kind}/{key}", value, step)

    def close(self) -> None:
        if self.file is not None:
            self.file.close()
        if self.writer is not None:
            self.writer.close()


def _truncate_log(path: Path, resume_step: int) -> None:
    """Drop the rows a resumed run will write again: everything after the checkpoint's step (a run killed mid-epoch
    logged train rows past its last.pt), and the test rows of a finished run at that step. Atomic rewrite."""
    kept = []
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue  # a line cut by the kill
        step, kind = record.get("step", 0), record.get("type", "")
        if step < resume_step or (step == resume_step and kind in ("train", "val")):
            kept.append(line)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(line + "\n" for line in kept), encoding="utf-8")
    os.replace(tmp, path)


def progress(iterable: Iterable, rt: Runtime, desc: str, total: int | None = None) -> Iterable:
    try:
        from tqdm import tqdm
    except ImportError:
        return iterable
    return tqdm(iterable, desc=desc, total=total, disable=not rt.main, leave=False, dynamic_ncols=True, mininterval=1)


# Below this share of the loss the alignment's gradient is easily lost next to the task loss's (docs/usage.md).
SMALL_ALIGNMENT_SHARE = 1e-3


def alignment_share(values: Mapping[str, float]) -> float | None:
    """The alignment's part of the step's loss, ``|align| / (|depth| + |align|)``; None without a teacher."""
    if "distill_loss" not in values:
        return None
    total = abs(values["depth_loss"]) + abs(values["distill_loss"])
    return abs(values["distill_loss"]) / total if total > 0 else 0.0


def loss_terms(values: Mapping[str, float], lambdas: Mapping[str, float]) -> str:
    """One line with every term's magnitude: the depth loss, the alignment and its share, and each alignment term
    with its lambda (the terms are averages over layers and samples, before their lambda).

    Example:
        >>> v = dict(depth_loss=2.0, distill_loss=2e-4, map_loss=2e-4, cos_loss=1e-4, kl_loss=1e-5)
        >>> loss_terms(v, dict(map=0.5, cos=1.0, kl=0.1))
        'depth 2 | alignment 0.0002 (0.01 % of the loss): map 0.0002 x 0.5, cos 0.0001 x 1, kl 1e-05 x 0.1'
    """
    text = f"depth {values['depth_loss']:.4g}"
    share = alignment_share(values)
    if share is None:
        return text
    terms = ", ".join(f"{k} {values[f'{k}_loss']:.4g} x {lambdas[k]:g}" for k in ("map", "cos", "kl") if lambdas[k] > 0)
    return f"{text} | alignment {values['distill_loss']:.4g} ({100 * share:.3g} % of the loss): {terms}"


def progress_fields(values: Mapping[str, float]) -> dict[str, str]:
    """What the progress bar shows: the loss, and with a teacher the depth and alignment terms and the share."""
    fields = {"loss": f"{values['loss']:.3f}"}
    share = alignment_share(values)
    if share is not None:
        fields.update(depth=f"{values['depth_loss']:.3g}", align=f"{values['distill_loss']:.2e}", share=f"{share:.1e}")
    return fields
