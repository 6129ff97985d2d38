"""Checks of ``train_ms2.py``'s resolved flags: values and combinations that cannot work, flags that a resumed
run would silently ignore, precisions this device cannot honour. Called by ``rgbhs.cli.resolve_args``; each raises
a ``ValueError`` (or ``FileNotFoundError``) naming the flag, what it got and what to give instead."""

from __future__ import annotations

import argparse
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from rgbhs.checkpoint import plain_value
from rgbhs.config import ARCHITECTURE, alignment_lambdas
from thermo_distill.functional import MIN_TEMPERATURE


def check_resume_flags(args: argparse.Namespace, saved: Mapping[str, Any]) -> None:
    """Refuse, with --resume, flags that would silently not apply (the architecture, --weights). ``--weights`` set
    by a --config file (a run's own config.yaml records it) is not refused: the user did not ask for it, and a
    resumed student's weights come from the checkpoint whatever it says."""
    if args.weights is not None and "weights" not in getattr(args, "from_config", ()):
        raise ValueError(
            f"--weights {args.weights} with --resume: the student's weights come from {args.resume}; "
            "to start a new run from an encoder checkpoint, leave out --resume"
        )
    for key in ARCHITECTURE:
        given = getattr(args, key, None)
        if given is None or key not in saved:
            continue
        normalized = plain_value(tuple(given) if isinstance(given, list) else given)
        if normalized != saved[key]:
            raise ValueError(
                f"--{key.replace('_', '-')} {normalized} with --resume: {args.resume} was trained with "
                f"{saved[key]}; the architecture of a resumed run cannot change (start a new run instead)"
            )


def validate_precision(a: argparse.Namespace, device: str, bf16_supported: bool) -> None:
    """--amp / --teacher-dtype that this device or this run cannot honour."""
    if not bf16_supported:
        if a.amp == "bf16":
            raise ValueError(
                f"--amp bf16: this {device} device has no bfloat16 support (torch.cuda.is_bf16_supported() is "
                "False); use --amp fp16 (autocast with a GradScaler) or --amp off"
            )
        if a.teacher_dtype == "bfloat16":
            raise ValueError(
                f"--teacher-dtype bfloat16: this {device} device has no bfloat16 support; use --teacher-dtype "
                "float16 or float32"
            )
    if a.no_distill and a.teacher_dtype != "float32" and "teacher_dtype" in a.explicit:
        raise ValueError(f"--teacher-dtype {a.teacher_dtype} with --no-distill: there is no teacher to run")
    if a.no_distill and getattr(a, "shard_teacher", False):
        raise ValueError("--shard-teacher with --no-distill: there is no teacher to shard")


def validate_args(a: argparse.Namespace) -> None:
    """Every flag of a resolved run: ranges, combinations that exclude each other, files that must exist."""

    def need(ok: bool, message: str) -> None:
        if not ok:
            raise ValueError(message)

    h, w = a.img_size
    need(h > 0 and w > 0 and h % 16 == 0 and w % 16 == 0, f"--img-size must be positive multiples of 16, got {h} {w}")
    for name in ("epochs", "batch_size", "max_steps", "log_every"):
        need(getattr(a, name) >= 1, f"--{name.replace('_', '-')} must be >= 1, got {getattr(a, name)}")
    need(a.workers >= 0, f"--workers must be >= 0, got {a.workers}")
    need(a.num_vis >= 0, f"--num-vis must be >= 0, got {a.num_vis}")
    need(a.lr > 0 and math.isfinite(a.lr), f"--lr must be a positive number, got {a.lr}")
    need(
        a.weight_decay >= 0 and math.isfinite(a.weight_decay),
        f"--weight-decay must be a finite number >= 0, got {a.weight_decay}",
    )
    for name in ("lambda_map", "lambda_cos", "lambda_kl"):
        value = getattr(a, name)
        need(value >= 0 and math.isfinite(value), f"--{name.replace('_', '-')} must be >= 0, got {value}")
    need(
        a.temperature >= MIN_TEMPERATURE and math.isfinite(a.temperature),
        f"--temperature must be a finite number >= {MIN_TEMPERATURE} (smaller ones overflow the KL logits "
        f"features / T: NaN at the first step), got {a.temperature}",
    )
    need(a.max_disp >= 32 and a.max_disp % 32 == 0, f"--max-disp must be a positive multiple of 32, got {a.max_disp}")
    for name in ("encoder_kwargs", "teacher_kwargs"):
        value = getattr(a, name)
        need(
            value is None or isinstance(value, dict), f"--{name.replace('_', '-')} must be a JSON object, got {value!r}"
        )
    if not a.no_distill:
        need(
            not (a.no_map and a.no_latent),
            "--no-map together with --no-latent leaves no alignment term: use --no-distill for the baseline",
        )
        weights = tuple(alignment_lambdas(a).values())
        need(
            any(w > 0 for w in weights),
            f"--lambda-map {weights[0]}, --lambda-cos {weights[1]} and --lambda-kl {weights[2]} leave no alignment "
            "term (the teacher would run for nothing): use --no-distill for the baseline",
        )
    need(
        0.0 < a.labelled_fraction <= 1.0,
        f"--labelled-fraction must be in (0, 1] (1/16, 0.25...), got {a.labelled_fraction}",
    )
    need(
        a.labelled_frames is None or a.labelled_fraction == 1.0,
        f"--labelled-frames and --labelled-fraction {a.labelled_fraction:g} exclude each other: give one",
    )
    if a.labelled_frames is not None and not Path(a.labelled_frames).is_file():
        raise FileNotFoundError(f"--labelled-frames: no such file: {a.labelled_frames}")
    if a.eval_only:
        need(a.checkpoint is not None, "--eval-only needs --checkpoint PATH (student.pt, best.pt or last.pt)")
        need(a.resume is None, "--eval-only and --resume exclude each other")
    elif a.checkpoint is not None and not a.profile:
        raise ValueError("--checkpoint is read by --eval-only or --profile; to continue training use --resume")
    for flag, path in (("--weights", a.weights), ("--teacher-weights", a.teacher_weights)):
        # --eval-only evaluates the checkpoint's own student and reads neither file; the teacher's path it restores
        # is relative to where the run was trained, so checking it would fail an evaluation from another folder.
        if path is not None and not a.eval_only and not Path(path).exists():  # a file, or a folder holding one
            raise FileNotFoundError(f"{flag}: no such file or folder: {path}")
    for flag, path in (("--resume", a.resume), ("--checkpoint", a.checkpoint)):
        if path is not None and not Path(path).is_file():
            raise FileNotFoundError(f"{flag}: no such checkpoint file: {path}")
    if not a.synthetic and not a.profile:
        need(a.data_root is not None, "give --data-root PATH (an MS^2 root) or --synthetic")
        if not Path(a.data_root).is_dir():
            raise FileNotFoundError(f"--data-root: no such folder: {a.data_root}")
