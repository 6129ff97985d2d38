"""``--synthetic``: the synthetic MS^2 tree and the synthetic RGB teacher of a run, written once and cached."""

from __future__ import annotations

import argparse
import json
import os
import shutil
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from rgbhs.build import model_config
from rgbhs.runtime import Runtime
from rgbhs.synthetic import render, scene, writer
from rgbhs.synthetic.teacher import TeacherConfig, cached_teacher
from rgbhs.synthetic.writer import write_synthetic_ms2

# The synthetic tree --synthetic writes (frames per sequence; the reader keeps every 3rd val, every 10th test frame).
SYNTHETIC_FRAMES = {"train": 40, "val": 12, "test_day": 40, "test_night": 40, "test_rainy": 40}


SYNTHETIC_MARKER = "synthetic_ms2.json"


# Where --synthetic caches its pretrained RGB teacher (rgbhs.synthetic.teacher), one folder per configuration.
SYNTHETIC_TEACHER_CACHE = Path("runs") / "synthetic_teacher"


# Where --synthetic keeps its tree when no --data-root is given, one folder per tree (spec and writer's source).
SYNTHETIC_DATA_CACHE = Path("runs") / "synthetic_ms2"


def prepare_synthetic(args: argparse.Namespace, rt: Runtime, frames: Mapping[str, int] | None = None) -> Path:
    """Write the synthetic tree (rank 0) under --data-root, or reuse an identical one there; without --data-root, the
    tree lives in ``--data-cache/<key>`` (key: a hash of the tree's spec and of the writer's source, so a changed
    writer gives a new tree), written once (into a partial folder renamed into place when complete, so a killed run
    leaves no half tree to reuse) and reused by later runs.

    ``frames``: frames per sequence by split (default ``SYNTHETIC_FRAMES``). Returns the tree's root.
    """
    import hashlib

    h, w = args.img_size
    spec = {
        "seed": int(args.seed),
        "thermal_size": [h, w],
        "rgb_size": [h, int(round(w * 1.2))],  # RGB is resized to the thermal size by the reader anyway
        "frames_per_seq": dict(SYNTHETIC_FRAMES if frames is None else frames),
    }

    def write(target: Path, root: Path) -> str:
        """Write the tree and its marker into ``target``; the log line's account (the tree ends up at ``root``)."""
        start = time.perf_counter()
        write_synthetic_ms2(target, seed=spec["seed"], thermal_size=tuple(spec["thermal_size"]),
                            rgb_size=tuple(spec["rgb_size"]), frames_per_seq=spec["frames_per_seq"])  # fmt: skip
        (target / SYNTHETIC_MARKER).write_text(json.dumps(spec, indent=1))
        written = sum(n * (8 if s == "train" else 3) for s, n in spec["frames_per_seq"].items())
        return f"wrote {written} frames to {root} in {time.perf_counter() - start:.1f} s"

    if args.data_root is None:
        source = b"".join(Path(module.__file__).read_bytes() for module in (scene, render, writer))
        key = hashlib.sha256(json.dumps(spec, sort_keys=True).encode() + source).hexdigest()[:12]
        cache = Path(getattr(args, "data_cache", None) or SYNTHETIC_DATA_CACHE)
        root = cache / key
        if rt.main and not (root / SYNTHETIC_MARKER).is_file():
            partial = cache / f".{key}.partial-{os.getpid()}"
            shutil.rmtree(partial, ignore_errors=True)
            shutil.rmtree(root, ignore_errors=True)  # a folder without the marker: not a finished tree of ours
            wrote = write(partial, root)
            try:
                os.replace(partial, root)
            except OSError:  # another run finished the same tree first: use that one
                if not (root / SYNTHETIC_MARKER).is_file():
                    raise
                shutil.rmtree(partial, ignore_errors=True)
            print(f"synthetic MS^2 tree: {wrote} (kept for later runs)", flush=True)
        elif rt.main:
            print(f"synthetic MS^2 tree: reusing {root}", flush=True)
        rt.barrier()
        return root
    root = Path(args.data_root)
    if rt.main:
        marker = root / SYNTHETIC_MARKER
        existing = json.loads(marker.read_text()) if marker.is_file() else None
        if existing == spec:
            print(f"synthetic MS^2 tree: reusing {root}", flush=True)
        else:
            if existing is None and (root / "train_list.txt").exists():
                raise ValueError(
                    f"--synthetic: {root} already holds a dataset that this script did not write; refusing to "
                    "overwrite it (give an empty or new --data-root)"
                )
            print(f"synthetic MS^2 tree: {write(root, root)}", flush=True)
    rt.barrier()
    return root


def synthetic_teacher(args: argparse.Namespace, rt: Runtime) -> Path | None:
    """--synthetic: give both encoders the pretrained synthetic RGB teacher, as the paper starts both from DINOv3.

    With neither --weights, --teacher-weights nor --pretrained, the teacher of :mod:`rgbhs.synthetic.teacher` for
    this encoder and input size is taken from ``--teacher-cache`` (pretrained there on first use, or again with
    --rebuild-teacher) and becomes --weights and --teacher-weights. A given --teacher-weights alone also becomes
    --weights. A teacher of another architecture than the student (--teacher-backbone / --teacher-kwargs) cannot
    initialize it: nothing is pretrained then, and the random-weights warning says what is random.
    Sets ``args.weights`` / ``args.teacher_weights``; returns the teacher file or None.
    """

    if args.pretrained:
        return None
    if args.teacher_weights is not None:
        if args.weights is None:
            args.weights = Path(args.teacher_weights)
            rt.print(f"--synthetic: the student encoder starts from --teacher-weights {args.teacher_weights} too")
        return Path(args.teacher_weights)
    if args.weights is not None:
        return None
    teacher = synthetic_teacher_config(args)
    if teacher is None:
        rt.print("--synthetic: the teacher's architecture differs from the student's: no synthetic teacher pretrained")
        return None
    cache = Path(args.teacher_cache) if args.teacher_cache is not None else SYNTHETIC_TEACHER_CACHE
    path = None
    if rt.main:
        path, _ = cached_teacher(teacher, cache, rebuild=bool(args.rebuild_teacher), log=rt.print)
    path = Path(rt.broadcast(str(path) if path is not None else None))
    args.weights = args.teacher_weights = path
    return path


def synthetic_teacher_config(args: argparse.Namespace) -> Any:
    """The ``pretrain_teacher.TeacherConfig`` of the synthetic teacher for this run's student encoder and input size
    (its defaults otherwise), or None when the teacher's architecture is not the student's."""

    config = model_config(args)
    if args.teacher_backbone != config.encoder or args.teacher_kwargs not in (None, dict(config.encoder_kwargs)):
        return None
    return TeacherConfig(
        backbone=config.encoder, encoder_kwargs=dict(config.encoder_kwargs), img_size=tuple(args.img_size)
    )
