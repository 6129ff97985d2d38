"""Checkpoints of ``train_ms2.py``: ``last.pt`` / ``best.pt`` (training state) and ``student.pt`` (the thermal
model alone), read with ``weights_only=True``, written atomically; a kill between two saves is repaired."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import errno
import math
import os
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from rgbhs.config import RESTORED, SETTINGS
from rgbhs.runtime import rng_state
from thermo_distill.weights import WeightsError, safe_torch_load

CHECKPOINT_FORMAT = "thermo_distill/train_ms2"


CHECKPOINT_VERSION = 1


def settings_of(args: argparse.Namespace) -> dict[str, Any]:
    return {k: plain_value(getattr(args, k)) for k in SETTINGS}


def plain_value(value: Any) -> Any:
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, tuple):
        return list(value)
    return value


def saved_args(args: argparse.Namespace) -> dict[str, Any]:
    return {k: plain_value(getattr(args, k)) for k in RESTORED}


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read a checkpoint written by this script (``student.pt``, ``best.pt`` or ``last.pt``) on the CPU.

    Raises:
        FileNotFoundError: no such file.
        ValueError: not a checkpoint of this script.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such checkpoint file: {path}")
    try:
        ckpt = safe_torch_load(path, what="checkpoint")
    except WeightsError as error:  # damaged, text, or a pickle with Python objects: not a checkpoint of ours
        raise ValueError(f"cannot read checkpoint: {error}") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(
            f"{path} is not a checkpoint of examples/train_ms2.py (expected a dict with format={CHECKPOINT_FORMAT!r}; "
            "for encoder weights use --weights)"
        )
    if ckpt.get("version", 0) > CHECKPOINT_VERSION:
        raise ValueError(f"{path}: checkpoint version {ckpt.get('version')} is newer than {CHECKPOINT_VERSION}")
    kind = ckpt.get("kind")
    if kind not in _REQUIRED_KEYS:
        raise ValueError(f"{path}: unknown checkpoint kind {kind!r}, expected one of {sorted(_REQUIRED_KEYS)}")
    missing = [k for k in _REQUIRED_KEYS[kind] if k not in ckpt]
    if missing:
        raise ValueError(f"{path}: a {kind} checkpoint of examples/train_ms2.py without {missing} (damaged or edited)")
    return ckpt


_STUDENT_KEYS = ("model_config", "model", "settings")


@dataclasses.dataclass
class RunState:
    """Where a training run stands: what the loop updates, a checkpoint holds and a resumed run starts from.

    ``epoch``: epochs completed (the next one to train is ``epoch``, 0-based); ``step``: optimizer steps taken;
    ``best_val`` / ``best_epoch``: the lowest val AbsRel so far and its epoch (1-based; -1 before any); ``val_metrics``:
    the last validation's metrics; ``train_depth_sum`` / ``train_depth_count``: the sum and count of the valid
    ground-truth depths the training has seen, over every rank (the mean-depth baseline's prediction).

    :meth:`to_checkpoint` gives the keys of a ``train`` checkpoint that checkpoints have held since version 1, in
    their order, ``train_mean_depth`` included; :meth:`from_checkpoint` reads them back.
    """

    epoch: int = 0
    step: int = 0
    best_val: float = math.inf
    best_epoch: int = -1
    val_metrics: dict[str, float] = dataclasses.field(default_factory=dict)
    train_depth_sum: float = 0.0
    train_depth_count: float = 0.0

    @property
    def train_mean_depth(self) -> float:
        return self.train_depth_sum / max(self.train_depth_count, 1.0)

    def to_checkpoint(self) -> dict[str, Any]:
        return {
            "epoch": self.epoch,
            "step": self.step,
            "best_val": self.best_val,
            "best_epoch": self.best_epoch,
            "val_metrics": dict(self.val_metrics),
            "train_depth_sum": self.train_depth_sum,
            "train_depth_count": self.train_depth_count,
            "train_mean_depth": self.train_mean_depth,
        }

    @classmethod
    def from_checkpoint(cls, ckpt: Mapping[str, Any]) -> RunState:
        """The state a ``train`` checkpoint holds (one read by :func:`load_checkpoint`, which checked the keys)."""
        return cls(
            epoch=int(ckpt["epoch"]),
            step=int(ckpt["step"]),
            best_val=float(ckpt["best_val"]),
            best_epoch=int(ckpt["best_epoch"]),
            val_metrics=dict(ckpt.get("val_metrics") or {}),
            train_depth_sum=float(ckpt["train_depth_sum"]),
            train_depth_count=float(ckpt["train_depth_count"]),
        )


# A train checkpoint resumes from every field of the run state but val_metrics (what the last validation gave, kept
# for the reader; train_mean_depth is derived from the sums).
_RUN_STATE_KEYS = tuple(f.name for f in dataclasses.fields(RunState) if f.name != "val_metrics")


_REQUIRED_KEYS = {
    "student": _STUDENT_KEYS,
    "train": (*_STUDENT_KEYS, "wrapper", "optimizer", "scheduler", "rng", "args", *_RUN_STATE_KEYS),
}


def train_checkpoint(
    state: RunState,
    model: nn.Module,
    hs: nn.Module | None,
    optimizer: torch.optim.Optimizer,
    scheduler: Any,
    scaler: torch.amp.GradScaler | None,
    args: argparse.Namespace,
) -> dict[str, Any]:
    """``last.pt`` / ``best.pt``: everything a resumed run continues from exactly (the RNG states of now)."""
    return {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "kind": "train",
        "model_config": model.config.to_dict(),
        "model": model.state_dict(),
        "wrapper": hs.state_dict() if hs is not None else None,
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(),
        "scaler": scaler.state_dict() if scaler is not None else None,
        **state.to_checkpoint(),
        "rng": rng_state(),
        "args": saved_args(args),
        "settings": settings_of(args),
    }


def atomic_save(obj: Any, path: Path) -> None:
    """Write ``path`` so that a kill or a full disk never leaves it half-written: into ``path.tmp``, flushed to the
    disk, then renamed over ``path``. On any error the ``.tmp`` is removed; a full disk raises an ``OSError`` that
    says "no space left" and names the path."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as file:
            torch.save(obj, file)
            file.flush()
            os.fsync(file.fileno())
        os.replace(tmp, path)
    except BaseException as error:
        with contextlib.suppress(OSError):
            tmp.unlink()
        full = (isinstance(error, OSError) and error.errno == errno.ENOSPC) or (
            isinstance(error, RuntimeError) and "No space left" in str(error)  # torch's zip writer
        )
        if full:
            message = f"no space left on device while writing {path} (nothing was replaced)"
            raise OSError(errno.ENOSPC, message) from error
        raise


def _checkpoint_epoch(path: Path) -> int | None:
    """The epoch a checkpoint holds, or None when it cannot be read."""
    try:
        return int(load_checkpoint(path)["epoch"])
    except (ValueError, KeyError, OSError):
        return None


def reconcile_best(resume: Path, ckpt: Mapping[str, Any], output_dir: Path) -> str | None:
    """Make ``output_dir/best.pt`` hold the epoch that the resumed checkpoint names as best; returns what was done.

    Each epoch writes last.pt, then (when it improved) best.pt, each atomically. A kill between the two renames
    leaves last.pt saying "best epoch N" while best.pt holds an earlier epoch; at that instant last.pt *is* the best
    state, so best.pt is repaired from it. A best.pt of another run folder (resuming into a new --output-dir) is
    copied when it holds the right epoch.

    Raises:
        ValueError: best.pt holds another epoch and last.pt is not that best state (cannot be repaired).
    """
    best_epoch = int(ckpt["best_epoch"])
    if best_epoch < 1:
        return None
    target = output_dir / "best.pt"
    candidates = [target] + ([resume.with_name("best.pt")] if resume.with_name("best.pt") != target else [])
    found = {c: _checkpoint_epoch(c) for c in candidates if c.is_file()}
    for candidate, epoch in found.items():
        if epoch == best_epoch:
            if candidate != target:
                shutil.copyfile(candidate, target)
                return f"copied {candidate} (epoch {epoch}) to {target}"
            return None
    if best_epoch == int(ckpt["epoch"]):
        atomic_save(dict(ckpt), target)
        held = ", ".join(f"{c} held epoch {e}" for c, e in found.items()) or "there was no best.pt"
        return f"repaired {target} from {resume} (epoch {best_epoch}, the best): {held} (a run killed while saving)"
    held = ", ".join(f"{c} holds epoch {e}" for c, e in found.items()) or "no best.pt"
    raise ValueError(
        f"{resume} records the best epoch {best_epoch} but {held}; best.pt cannot be repaired from {resume} "
        f"(epoch {ckpt['epoch']})"
    )


def student_checkpoint(model: nn.Module, args: argparse.Namespace, extra: Mapping[str, Any]) -> dict[str, Any]:
    """The thermal model alone: its config and state_dict (no teacher, projectors or optimizer), and settings."""
    return {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "kind": "student",
        "model_config": model.config.to_dict(),
        "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "settings": settings_of(args),
        **extra,
    }
