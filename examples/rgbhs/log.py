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
