"""Train and evaluate RGB-HS (and its MSCRF baselines) on MS^2: one command for mono and stereo, train and eval.

The thermal student is the MSCRF-style network of ``examples/mscrf.py`` (a timm DINOv3 ViT encoder, NeWCRF
decoder); the frozen RGB teacher is a timm ViT of the same family, and ``HierarchicalSupervision`` aligns every
student block with the teacher on the paired RGB image (paper Sec. 3). ``--no-distill`` trains the MSCRF + DINOv3
baseline (paper Table 3). Protocol, defaults and every choice: ``docs/ms2.md``.

Quick start (no dataset needed; 2 CPU cores, minutes): both encoders start from a synthetic RGB teacher
(``examples/pretrain_teacher.py``, pretrained on first use and cached in ``runs/synthetic_teacher``), and a second
run of the same network without the teacher is printed beside RGB-HS::

    python examples/train_ms2.py --synthetic                  # RGB-HS (Mono) on a synthetic MS^2 tree
    python examples/train_ms2.py --synthetic --mode stereo    # RGB-HS (Stereo)

On MS^2 (paper Table 1, with DINOv3 ViT-B/16 weights in local files)::

    python examples/train_ms2.py --data-root /data/MS2 --weights dinov3_vitb16.pth \\
        --teacher-weights dinov3_vitb16.pth --output-dir runs/rgbhs_mono
    python examples/train_ms2.py --data-root /data/MS2 --eval-only --checkpoint runs/rgbhs_mono/student.pt

Several GPUs: ``torchrun --nproc_per_node 4 examples/train_ms2.py ...`` (``--batch-size`` is per process).

Writes to ``--output-dir``: ``last.pt`` and ``best.pt`` (model, wrapper, optimizer, scheduler, scaler, epoch, step,
RNG states; best = lowest val AbsRel), ``student.pt`` (the best thermal model alone), ``metrics.json`` (test_day,
test_night, test_rainy, avg), ``log.jsonl``, ``tensorboard/`` (when tensorboard is installed), ``vis/*.png``.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import dataclasses
import errno
import functools
import importlib.util
import json
import math
import os
import random
import shutil
import sys
import time
import warnings
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

if __name__ == "__main__":
    # GNU OpenMP threads spin for a long time before they sleep: on 2 cores with one other busy process a training
    # step of the synthetic run took 4-80x longer (measured). A short spin keeps the quiet-machine speed within
    # ~5-10 % and the contended one within ~2x. Set before torch loads libgomp; an explicit setting wins.
    os.environ.setdefault("GOMP_SPINCOUNT", "1000")

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.distributed as dist  # noqa: E402
from torch import Tensor, nn  # noqa: E402
from torch.utils.data import DataLoader, Dataset, DistributedSampler, Sampler  # noqa: E402

_EXAMPLES = str(Path(__file__).resolve().parent)
if _EXAMPLES not in sys.path:  # the sibling example modules, when run as a script or imported from the tests
    sys.path.insert(0, _EXAMPLES)

import ms2  # noqa: E402
from ms2 import IMAGENET_MEAN, IMAGENET_STD, MS2Dataset  # noqa: E402
from mscrf import (  # noqa: E402
    MATCHING_FEATURES,
    EncoderLoadReport,
    MSCRFConfig,
    build_encoder,
    build_mscrf,
    depth_to_disparity,
    load_encoder_weights,
    mono_stereo_loss,
    silog_loss,
)

from thermo_distill.functional import MIN_TEMPERATURE  # noqa: E402
from thermo_distill.metrics import MetricAccumulator  # noqa: E402
from thermo_distill.supervision import HierarchicalSupervision  # noqa: E402

__all__ = [
    "CHECKPOINT_FORMAT",
    "SYNTHETIC_CONFIG",
    "SYNTHETIC_TEACHER_CACHE",
    "TEST_SPLITS",
    "build_parser",
    "format_comparison",
    "format_table",
    "load_checkpoint",
    "main",
    "profile_thermal_model",
    "resolve_args",
]

CHECKPOINT_FORMAT = "thermo_distill/train_ms2"
CHECKPOINT_VERSION = 1
TEST_SPLITS = (("test_day", "Day"), ("test_night", "Night"), ("test_rainy", "Rain"))
VERIFICATION_CHOICES = ("weight", "scale_student", "scale_teacher", "none")
METRIC_MAX_DISP = 192.0  # the MSCRF stereo test: disparity metrics over 0 < gt < 192

WORKERS_CAP = 16  # beyond this, more loader processes mostly add memory (each holds a copy of the dataset)
PREFETCH_FACTOR = 4  # batches each worker keeps ready: covers the spread of per-batch decode times


def default_workers() -> int:
    """DataLoader workers per process: the CPUs this process may run on (affinity, not the machine's count), shared
    by the processes of this node (torchrun's LOCAL_WORLD_SIZE), minus one for the training loop, capped."""
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    per_process = cpus // max(1, int(os.environ.get("LOCAL_WORLD_SIZE", "1")))
    return max(0, min(WORKERS_CAP, per_process - 1))


# Defaults of the flags that --synthetic, --resume or a checkpoint can change (None in the parser = not given).
# MSCRF: 30 epochs x batch 6 (mono), 40 epochs x batch 4 (stereo), at most 5000 batches an epoch, 256 x 640.
REAL_DEFAULTS: dict[str, Any] = {
    "backbone": "vit_base_patch16_dinov3",
    "preset": None,  # from the backbone name: vit_s / vit_b / vit_l
    "encoder_kwargs": None,
    "img_size": (256, 640),
    "epochs": {"mono": 30, "stereo": 40},
    "batch_size": {"mono": 6, "stereo": 4},
    "lr": 1e-4,
    "max_steps": 5000,
    "workers": default_workers(),
    "log_every": 10,
    "max_disp": 192,
}
# What --synthetic picks: a network of the same structure sized for 2 CPU cores (about 5 minutes with the data).
SYNTHETIC_CONFIG: dict[str, Any] = {
    "backbone": "vit_small_patch16_dinov3",
    "preset": "tiny",  # mscrf.PRESETS["tiny"]: a 4-block 64-wide ViT, decoder dims 64/64/32/32
    "encoder_kwargs": None,  # the preset's {"embed_dim": 64, "depth": 4, "num_heads": 2}
    "img_size": (64, 160),
    "epochs": {"mono": 20, "stereo": 20},  # two cosine cycles of T_0 = 10 epochs
    "batch_size": {"mono": 8, "stereo": 8},
    "lr": 5e-4,  # a from-scratch 0.6 M-parameter network learns too slowly at 1e-4 in a few hundred steps
    "max_steps": 40,  # = the whole synthetic train split (320 images) at batch 8
    "workers": 0,  # the images are tiny: worker processes would cost more than they save on 2 cores
    "log_every": 5,
    # At 160 px wide the true disparities are <= 15 px: 32 is the smallest allowed value that covers them. Unused
    # bins cost accuracy, because soft-argmin spreads mass into them: 64 gave avg test AbsRel 0.136, 32 gave 0.115.
    "max_disp": 32,
}
# The synthetic tree --synthetic writes (frames per sequence; the reader keeps every 3rd val, every 10th test frame).
SYNTHETIC_FRAMES = {"train": 40, "val": 12, "test_day": 40, "test_night": 40, "test_rainy": 40}
SYNTHETIC_MARKER = "synthetic_ms2.json"
# Where --synthetic caches its pretrained RGB teacher (examples/pretrain_teacher.py), one folder per configuration.
SYNTHETIC_TEACHER_CACHE = Path("runs") / "synthetic_teacher"
# Where --synthetic keeps its tree when no --data-root is given, one folder per tree (spec and writer's source).
SYNTHETIC_DATA_CACHE = Path("runs") / "synthetic_ms2"

# What a resumed run cannot change: the architecture (the checkpoint's weights, wrapper and optimizer state are
# of that network). Flags that are applied on resume: lr, weight decay, epochs (said in the log), and the loss
# weights, batch size, steps, data options, which are read from args as in a fresh run.
_ARCHITECTURE = (
    "mode",
    "backbone",
    "teacher_backbone",
    "preset",
    "encoder_kwargs",
    "teacher_kwargs",
    "img_size",
    "max_disp",
    "matching_features",
    "align_layers",
    "no_distill",
)
# Flags a resumed run or an evaluated checkpoint restores when they are not given again: the architecture, and
# these.
_RESTORED = (
    *_ARCHITECTURE,
    "epochs",
    "batch_size",
    "lr",
    "weight_decay",
    "max_steps",
    "workers",
    "log_every",
    "lambda_map",
    "lambda_cos",
    "lambda_kl",
    "temperature",
    "verification",
    "no_map",
    "no_latent",
    "median_scaling",
    "depth_folder",
    "amp",
    "seed",
    "synthetic",
    "teacher_weights",
    "pretrained",
    "num_vis",
)
_SETTINGS = ("mode", "img_size", "depth_folder", "median_scaling", "seed", "synthetic")  # what student.pt keeps


# ======================================================================================================================
# command line
# ======================================================================================================================
def _json_object(text: str) -> dict[str, Any]:
    """argparse type of --encoder-kwargs / --teacher-kwargs: a JSON object with string keys."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError as error:
        raise argparse.ArgumentTypeError(
            f"not valid JSON ({error.msg} at position {error.pos}): {text!r}; expected an object such as "
            '\'{"embed_dim": 96, "depth": 6, "num_heads": 3}\''
        ) from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"expected a JSON object {{...}}, got {type(value).__name__}: {text!r}")
    return value


def build_parser() -> argparse.ArgumentParser:
    """The command line; every flag whose default depends on --synthetic/--mode/--resume parses to None."""
    p = argparse.ArgumentParser(
        prog="train_ms2.py",
        description="Train / evaluate RGB-HS (thermal depth with hierarchical supervision from an RGB teacher) "
        "and its MSCRF baselines on MS^2, mono or stereo. Defaults in [brackets]; see docs/ms2.md.",
    )
    g = p.add_argument_group("data")
    g.add_argument("--data-root", type=Path, default=None, help="MS^2 root (split files, sync_data/, proj_depth/)")
    g.add_argument(
        "--synthetic",
        action="store_true",
        default=None,
        help="write a synthetic MS^2 tree (under --data-root, else once into --data-cache) and pick a CPU-sized "
        "configuration that explicit flags override",
    )
    g.add_argument(
        "--data-cache",
        type=Path,
        default=None,
        help="--synthetic without --data-root: folder of the synthetic trees, one subfolder per tree (its seed, "
        "sizes, frames and the writer's source), written on first use and reused [runs/synthetic_ms2]",
    )
    g.add_argument(
        "--teacher-cache",
        type=Path,
        default=None,
        help="--synthetic: folder of the pretrained synthetic RGB teacher, one subfolder per configuration "
        "[runs/synthetic_teacher]",
    )
    g.add_argument(
        "--rebuild-teacher",
        action="store_true",
        default=None,
        help="--synthetic: pretrain the synthetic RGB teacher again even when the cache holds it",
    )
    g.add_argument(
        "--no-comparison",
        action="store_true",
        default=None,
        help="--synthetic: skip the second run, the same network from the same initialization without the teacher",
    )
    g.add_argument("--depth-folder", default=None, help="ground-truth folder under proj_depth/<seq>/thr/")
    g.add_argument("--img-size", type=int, nargs=2, default=None, metavar=("H", "W"), help="input size [256 640]")
    g.add_argument(
        "--workers",
        type=int,
        default=None,
        help=f"DataLoader workers per process [the CPUs of the process's affinity / processes per node - 1, at most "
        f"{WORKERS_CAP}; --synthetic 0]",
    )
    g.add_argument(
        "--preprocess",
        choices=ms2.PREPROCESS_CHOICES,
        default=None,
        help="where the thermal percentile clip, the normalizations and the RGB confidence run: in the loader "
        "workers, or batched on the training device (the workers then only decode and resample) [worker]",
    )
    g = p.add_argument_group("model")
    g.add_argument("--mode", choices=("mono", "stereo"), default=None, help="mono or stereo network [mono]")
    g.add_argument("--backbone", default=None, help="timm encoder of the thermal student [vit_base_patch16_dinov3]")
    g.add_argument("--teacher-backbone", default=None, help="timm encoder of the RGB teacher [= --backbone]")
    g.add_argument(
        "--preset",
        choices=("vit_s", "vit_b", "vit_l", "tiny"),
        default=None,
        help="MSCRF decoder/encoder preset of examples/mscrf.py [from --backbone]",
    )
    g.add_argument(
        "--encoder-kwargs",
        type=_json_object,
        default=None,
        help="JSON dict of extra timm.create_model arguments of the student encoder (and of the teacher when it is "
        'the same model), e.g. \'{"embed_dim": 96, "depth": 6, "num_heads": 3}\'',
    )
    g.add_argument(
        "--teacher-kwargs",
        type=_json_object,
        default=None,
        help="JSON dict of extra timm.create_model arguments of the teacher [the student's when the same model]",
    )
    g.add_argument("--weights", type=Path, default=None, help="local checkpoint of the student encoder")
    g.add_argument("--teacher-weights", type=Path, default=None, help="local checkpoint of the teacher encoder")
    g.add_argument(
        "--allow-partial-weights",
        action="store_true",
        default=None,
        help="load a --weights/--teacher-weights file that does not fit the encoder exactly (tensors missing, or "
        "non-zero ones dropped) instead of stopping; the counts are printed as a warning",
    )
    g.add_argument(
        "--pretrained",
        action="store_true",
        default=None,
        help="let timm download pretrained weights for an encoder without a weights file (needs a network)",
    )
    g.add_argument(
        "--max-disp", type=int, default=None, help="stereo: largest disparity of the network [192; --synthetic 32]"
    )
    g.add_argument(
        "--matching-features",
        choices=MATCHING_FEATURES,
        default=None,
        help="stereo: features of the cost volumes, a small conv stem on the thermal image or the reassembled ViT "
        "features (MSCRF's literal design) [stem]",
    )
    g = p.add_argument_group("training")
    g.add_argument("--epochs", type=int, default=None, help="epochs [30 mono, 40 stereo]")
    g.add_argument("--batch-size", type=int, default=None, help="images per process and step [6 mono, 4 stereo]")
    g.add_argument("--lr", type=float, default=None, help="AdamW learning rate [1e-4]")
    g.add_argument("--weight-decay", type=float, default=None, help="AdamW weight decay [0.01, torch's default]")
    g.add_argument("--max-steps", type=int, default=None, help="at most this many batches an epoch [5000]")
    g.add_argument("--amp", action="store_true", default=None, help="autocast: bf16 on CPU, fp16 + GradScaler on CUDA")
    g.add_argument("--seed", type=int, default=None, help="seed of everything (init, sampling, augmentation) [0]")
    g.add_argument("--log-every", type=int, default=None, help="log the training losses every N steps [10]")
    g = p.add_argument_group("hierarchical supervision (paper Eq. 2-12)")
    g.add_argument("--no-distill", action="store_true", default=None, help="no teacher: the MSCRF + ViT baseline")
    g.add_argument("--no-map", action="store_true", default=None, help="lambda_map = 0 (Table 4: latent only)")
    g.add_argument("--no-latent", action="store_true", default=None, help="lambda_cos = lambda_kl = 0 (map only)")
    g.add_argument("--lambda-map", type=float, default=None, help="weight of the correlation loss [0.5]")
    g.add_argument("--lambda-cos", type=float, default=None, help="weight of the cosine loss [1.0]")
    g.add_argument("--lambda-kl", type=float, default=None, help="weight of the KL loss [0.1]")
    g.add_argument("--temperature", type=float, default=None, help="softmax temperature of the KL loss [1.0]")
    g.add_argument(
        "--verification",
        choices=VERIFICATION_CHOICES,
        default=None,
        help="how the RGB confidence is applied (none = Table 5 without verification) [weight]",
    )
    g.add_argument(
        "--align-layers",
        type=int,
        nargs="+",
        default=None,
        help="student block indices to align (negative allowed) [every block]",
    )
    g = p.add_argument_group("evaluation and output")
    g.add_argument("--output-dir", type=Path, default=None, help="[runs/ms2_<mode> or runs/synthetic_<mode>]")
    g.add_argument("--median-scaling", action="store_true", default=None, help="per-image median scaling")
    g.add_argument("--resume", type=Path, default=None, help="continue a run exactly from its last.pt (or best.pt)")
    g.add_argument("--eval-only", action="store_true", default=None, help="evaluate --checkpoint on the test sets")
    g.add_argument("--checkpoint", type=Path, default=None, help="student.pt, best.pt or last.pt to evaluate")
    g.add_argument(
        "--profile",
        action="store_true",
        default=None,
        help="print parameters (M), FLOPs and ms per image of the thermal model (paper Table 6) and exit; also the "
        "ms per image of the model exported to ONNX (onnxruntime, CPU) next to eager PyTorch on the CPU",
    )
    g.add_argument(
        "--no-onnx", action="store_true", default=None, help="--profile: skip the ONNX export and its CPU timing"
    )
    g.add_argument("--num-vis", type=int, default=None, help="PNGs saved per evaluated split [4]")
    return p


_PLAIN_DEFAULTS: dict[str, Any] = {
    "mode": "mono",
    "depth_folder": "depth_filtered",
    "weight_decay": 0.01,
    "lambda_map": 0.5,
    "lambda_cos": 1.0,
    "lambda_kl": 0.1,
    "temperature": 1.0,
    "verification": "weight",
    "seed": 0,
    "num_vis": 4,
    "preprocess": "worker",
    "synthetic": False,
    "pretrained": False,
    "amp": False,
    "no_distill": False,
    "no_map": False,
    "no_latent": False,
    "median_scaling": False,
    "rebuild_teacher": False,
    "no_comparison": False,
    "eval_only": False,
    "profile": False,
    "no_onnx": False,
}


def resolve_args(args: argparse.Namespace, saved: Mapping[str, Any] | None = None) -> argparse.Namespace:
    """Fill the flags that were not given: from ``saved`` (a resumed run's or a checkpoint's settings), then the
    --synthetic configuration, then the MS^2 defaults; then check everything. ``args.explicit`` lists the given ones.

    Raises:
        ValueError: a flag value or a combination of flags that cannot work.
    """
    out = argparse.Namespace(**vars(args))
    out.explicit = sorted(k for k, v in vars(args).items() if v is not None)
    if saved and getattr(args, "resume", None) is not None:
        _check_resume_flags(out, saved)
    if saved:
        for key in _RESTORED:
            if key == "synthetic" and out.data_root is not None:
                continue  # an explicit dataset wins over the synthetic one the checkpoint was trained on
            if getattr(out, key, None) is None and key in saved and saved[key] is not None:
                value = saved[key]
                setattr(out, key, Path(value) if key == "teacher_weights" else value)
    for key, value in _PLAIN_DEFAULTS.items():
        if getattr(out, key) is None:
            setattr(out, key, value)
    table = SYNTHETIC_CONFIG if out.synthetic else REAL_DEFAULTS
    # An explicit --backbone replaces the synthetic tiny encoder (and its preset) unless a preset is given too.
    backbone_given = "backbone" in out.explicit and (not saved or saved.get("backbone") != out.backbone)
    for key, value in table.items():
        if getattr(out, key) is None:
            if key in ("preset", "encoder_kwargs") and backbone_given and out.synthetic:
                continue
            setattr(out, key, value[out.mode] if isinstance(value, dict) and key != "encoder_kwargs" else value)
    if out.teacher_backbone is None:
        out.teacher_backbone = out.backbone
    if out.preset is None:
        out.preset = _preset_for(out.backbone)
    out.img_size = tuple(int(s) for s in out.img_size)
    if out.align_layers is not None:
        out.align_layers = [int(i) for i in out.align_layers]
    _validate(out)
    return out


def _check_resume_flags(args: argparse.Namespace, saved: Mapping[str, Any]) -> None:
    """Refuse, with --resume, flags that would silently not apply (the architecture, --weights)."""
    if args.weights is not None:
        raise ValueError(
            f"--weights {args.weights} with --resume: the student's weights come from {args.resume}; "
            "to start a new run from an encoder checkpoint, leave out --resume"
        )
    for key in _ARCHITECTURE:
        given = getattr(args, key, None)
        if given is None or key not in saved:
            continue
        normalized = _plain(tuple(given) if isinstance(given, list) else given)
        if normalized != saved[key]:
            raise ValueError(
                f"--{key.replace('_', '-')} {normalized} with --resume: {args.resume} was trained with "
                f"{saved[key]}; the architecture of a resumed run cannot change (start a new run instead)"
            )


def _preset_for(backbone: str) -> str:
    name = backbone.lower()
    if "large" in name or "vitl" in name:
        return "vit_l"
    if "small" in name or "vits" in name:
        return "vit_s"
    return "vit_b"


def _validate(a: argparse.Namespace) -> None:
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
        weights = (
            0.0 if a.no_map else a.lambda_map,
            0.0 if a.no_latent else a.lambda_cos,
            0.0 if a.no_latent else a.lambda_kl,
        )
        need(
            any(w > 0 for w in weights),
            f"--lambda-map {weights[0]}, --lambda-cos {weights[1]} and --lambda-kl {weights[2]} leave no alignment "
            "term (the teacher would run for nothing): use --no-distill for the baseline",
        )
    if a.eval_only:
        need(a.checkpoint is not None, "--eval-only needs --checkpoint PATH (student.pt, best.pt or last.pt)")
        need(a.resume is None, "--eval-only and --resume exclude each other")
    elif a.checkpoint is not None and not a.profile:
        raise ValueError("--checkpoint is read by --eval-only or --profile; to continue training use --resume")
    for flag, path in (("--weights", a.weights), ("--teacher-weights", a.teacher_weights)):
        if path is not None and not Path(path).exists():  # a file, or a folder holding one (encoder_weights.py)
            raise FileNotFoundError(f"{flag}: no such file or folder: {path}")
    for flag, path in (("--resume", a.resume), ("--checkpoint", a.checkpoint)):
        if path is not None and not Path(path).is_file():
            raise FileNotFoundError(f"{flag}: no such checkpoint file: {path}")
    if not a.synthetic and not a.profile:
        need(a.data_root is not None, "give --data-root PATH (an MS^2 root) or --synthetic")
        if not Path(a.data_root).is_dir():
            raise FileNotFoundError(f"--data-root: no such folder: {a.data_root}")


# ======================================================================================================================
# processes
# ======================================================================================================================
@dataclasses.dataclass
class Runtime:
    """Where this process runs: rank, world size, device; ``main`` is rank 0 (it logs and saves)."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0
    device: torch.device = dataclasses.field(default_factory=lambda: torch.device("cpu"))
    owns_group: bool = False

    @property
    def main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world > 1

    def barrier(self) -> None:
        if self.distributed:
            dist.barrier()

    def print(self, *values: Any) -> None:
        if self.main:
            print(*values, flush=True)

    def mean(self, values: Mapping[str, float]) -> dict[str, float]:
        """Average scalars over the ranks (a collective; the same order of keys on every rank)."""
        if not self.distributed:
            return dict(values)
        keys = sorted(values)
        packed = torch.tensor([float(values[k]) for k in keys], dtype=torch.float64, device=self._reduce_device())
        dist.all_reduce(packed)
        return dict(zip(keys, (packed / self.world).tolist(), strict=True))

    def sum(self, values: Sequence[float]) -> list[float]:
        if not self.distributed:
            return [float(v) for v in values]
        packed = torch.tensor([float(v) for v in values], dtype=torch.float64, device=self._reduce_device())
        dist.all_reduce(packed)
        return packed.tolist()

    def sync_buffers(self, module: nn.Module) -> None:
        """Give every rank rank 0's buffers (BatchNorm running statistics drift apart under DDP)."""
        if self.distributed:
            for buffer in module.buffers():
                dist.broadcast(buffer, src=0)

    def broadcast(self, value: Any) -> Any:
        if not self.distributed:
            return value
        box = [value]
        dist.broadcast_object_list(box, src=0)
        return box[0]

    def _reduce_device(self) -> torch.device:
        return self.device if dist.get_backend() == "nccl" else torch.device("cpu")


def init_runtime() -> Runtime:
    """One process, or DDP when launched by torchrun (``WORLD_SIZE`` > 1): NCCL on GPUs, gloo on CPUs."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Runtime(device=torch.device("cuda" if torch.cuda.is_available() else "cpu"))
    rank = int(os.environ["RANK"])
    local_rank = int(os.environ.get("LOCAL_RANK", rank))
    if torch.cuda.is_available():
        torch.cuda.set_device(local_rank)
        device, backend = torch.device("cuda", local_rank), "nccl"
    else:
        device, backend = torch.device("cpu"), "gloo"
    owns = not dist.is_initialized()
    if owns:
        dist.init_process_group(backend=backend)
    return Runtime(rank=rank, world=world, local_rank=local_rank, device=device, owns_group=owns)


class ShardSampler(Sampler[int]):
    """Evaluation shard of a rank: indices ``rank, rank + world, ...``; no padding, so no image counts twice."""

    def __init__(self, length: int, rank: int, world: int) -> None:
        self.indices = list(range(rank, length, world))

    def __iter__(self) -> Iterator[int]:
        return iter(self.indices)

    def __len__(self) -> int:
        return len(self.indices)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def rng_state() -> dict[str, Any]:
    """Python, numpy and torch RNG states in types ``torch.load(weights_only=True)`` accepts."""
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    state: dict[str, Any] = {
        "python": random.getstate(),
        "numpy": (kind, torch.from_numpy(np.asarray(keys, dtype=np.int64)), int(pos), int(has_gauss), float(gauss)),
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: Mapping[str, Any]) -> None:
    random.setstate(_to_tuple(state["python"]))
    kind, keys, pos, has_gauss, gauss = state["numpy"]
    np.random.set_state((kind, keys.numpy().astype(np.uint32), pos, has_gauss, gauss))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _to_tuple(value: Any) -> Any:
    return tuple(_to_tuple(v) for v in value) if isinstance(value, (list, tuple)) else value


# ======================================================================================================================
# data
# ======================================================================================================================
def prepare_synthetic(args: argparse.Namespace, rt: Runtime, frames: Mapping[str, int] | None = None) -> Path:
    """Write the synthetic tree (rank 0) under --data-root, or reuse an identical one there; without --data-root, the
    tree lives in ``--data-cache/<key>`` (key: a hash of the tree's spec and of the writer's source, so a changed
    writer gives a new tree), written once (into a partial folder renamed into place when complete, so a killed run
    leaves no half tree to reuse) and reused by later runs.

    ``frames``: frames per sequence by split (default ``SYNTHETIC_FRAMES``). Returns the tree's root.
    """
    import hashlib

    import synthetic_ms2
    from synthetic_ms2 import write_synthetic_ms2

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
        source = Path(synthetic_ms2.__file__).read_bytes()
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

    With neither --weights, --teacher-weights nor --pretrained, the teacher of ``examples/pretrain_teacher.py`` for
    this encoder and input size is taken from ``--teacher-cache`` (pretrained there on first use, or again with
    --rebuild-teacher) and becomes --weights and --teacher-weights. A given --teacher-weights alone also becomes
    --weights. A teacher of another architecture than the student (--teacher-backbone / --teacher-kwargs) cannot
    initialize it: nothing is pretrained then, and the random-weights warning says what is random.
    Sets ``args.weights`` / ``args.teacher_weights``; returns the teacher file or None.
    """
    import pretrain_teacher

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
        path, _ = pretrain_teacher.cached_teacher(teacher, cache, rebuild=bool(args.rebuild_teacher), log=rt.print)
    path = Path(rt.broadcast(str(path) if path is not None else None))
    args.weights = args.teacher_weights = path
    return path


def synthetic_teacher_config(args: argparse.Namespace) -> Any:
    """The ``pretrain_teacher.TeacherConfig`` of the synthetic teacher for this run's student encoder and input size
    (its defaults otherwise), or None when the teacher's architecture is not the student's."""
    import pretrain_teacher

    config = model_config(args)
    if args.teacher_backbone != config.encoder or args.teacher_kwargs not in (None, dict(config.encoder_kwargs)):
        return None
    return pretrain_teacher.TeacherConfig(
        backbone=config.encoder, encoder_kwargs=dict(config.encoder_kwargs), img_size=tuple(args.img_size)
    )


def make_dataset(args: argparse.Namespace, root: Path, split: str, *, train: bool, with_rgb: bool) -> MS2Dataset:
    return MS2Dataset(
        root,
        split,
        img_size=args.img_size,
        depth_folder=args.depth_folder,
        stereo=args.mode == "stereo",
        with_rgb=with_rgb,
        augment=train,
        seed=args.seed,
        preprocess=getattr(args, "preprocess", "worker"),  # a Namespace built without the flag: the default
    )


def make_loader(
    dataset: Dataset, args: argparse.Namespace, rt: Runtime, *, train: bool, sampler: Sampler | None = None
) -> DataLoader:
    workers = args.workers
    return DataLoader(
        dataset,
        batch_size=args.batch_size,
        sampler=sampler if sampler is not None else ShardSampler(len(dataset), rt.rank, rt.world),
        num_workers=workers,
        pin_memory=rt.device.type == "cuda",
        drop_last=train,  # BatchNorm in the PPM cannot train on a batch of 1
        # Workers live across epochs (MS2Dataset.set_epoch reaches them through shared memory): no restart cost.
        persistent_workers=workers > 0,
        prefetch_factor=PREFETCH_FACTOR if workers > 0 else None,
        worker_init_fn=ms2.worker_init if workers > 0 else None,
    )


def to_device(batch: Mapping[str, Any], device: torch.device) -> dict[str, Any]:
    return {k: v.to(device, non_blocking=True) if isinstance(v, Tensor) else v for k, v in batch.items()}


def device_batch(batch: Mapping[str, Any], args: argparse.Namespace, device: torch.device) -> dict[str, Any]:
    """A loader batch on the training device, finished there (``ms2.preprocess_batch``) under --preprocess device."""
    batch = to_device(batch, device)
    if getattr(args, "preprocess", "worker") == "device":
        batch = ms2.preprocess_batch(batch)
    return batch


# ======================================================================================================================
# models
# ======================================================================================================================
def model_config(args: argparse.Namespace) -> MSCRFConfig:
    overrides: dict[str, Any] = {"encoder": args.backbone, "img_size": tuple(args.img_size)}
    if args.encoder_kwargs is not None:
        overrides["encoder_kwargs"] = dict(args.encoder_kwargs)
        if args.preset == "tiny":
            overrides["layers"] = None  # another depth: the decoder reads the default four blocks
    if args.mode == "stereo":
        overrides.update(stereo=True, max_disp=int(args.max_disp))
        if args.matching_features is not None:
            overrides["matching_features"] = args.matching_features
    return MSCRFConfig.preset(args.preset, **overrides)


def _load_weights(encoder: nn.Module, path: Path, flag: str, args: argparse.Namespace) -> EncoderLoadReport:
    """The strict loader with the flag's name in its errors; one printed line per file (rank 0), and a warning
    with the counts when --allow-partial-weights let a partial load through."""
    allow = bool(getattr(args, "allow_partial_weights", False))
    try:
        report = load_encoder_weights(encoder, path, strict=not allow)
    except (ValueError, FileNotFoundError) as error:
        raise type(error)(f"{flag}: {error}") from None
    if int(os.environ.get("RANK", "0")) == 0:
        print(f"{flag}: {report}", flush=True)
        if report.partial:
            print(
                f"WARNING: {flag} loaded only {report.loaded}/{report.expected} encoder tensors "
                f"({len(report.missing_keys)} missing, {len(report.unexpected_keys)} non-zero file tensors dropped): "
                "--allow-partial-weights; the rest starts from random weights",
                flush=True,
            )
    return report


def build_student(args: argparse.Namespace) -> nn.Module:
    model = build_mscrf(model_config(args), pretrained=bool(args.pretrained and args.weights is None))
    if args.weights is not None:
        model.encoder_load_report = _load_weights(model.encoder, args.weights, "--weights", args)
    return model


def build_teacher(args: argparse.Namespace, student_config: MSCRFConfig) -> nn.Module:
    """The frozen RGB encoder: same family and input size; the student's encoder kwargs when it is the same model."""
    if args.teacher_kwargs is not None:
        kwargs = dict(args.teacher_kwargs)
    elif args.teacher_backbone == student_config.encoder:
        kwargs = dict(student_config.encoder_kwargs)
    else:
        kwargs = {}
    teacher = build_encoder(
        args.teacher_backbone,
        img_size=tuple(args.img_size),
        pretrained=bool(args.pretrained and args.teacher_weights is None),
        **kwargs,
    )
    if args.teacher_weights is not None:
        _load_weights(teacher, args.teacher_weights, "--teacher-weights", args)
    return teacher


def build_supervision(args: argparse.Namespace, teacher: nn.Module, student: nn.Module) -> HierarchicalSupervision:
    try:
        return HierarchicalSupervision(
            teacher,
            student.encoder,
            layers=args.align_layers,
            lambda_map=0.0 if args.no_map else args.lambda_map,
            lambda_cos=0.0 if args.no_latent else args.lambda_cos,
            lambda_kl=0.0 if args.no_latent else args.lambda_kl,
            temperature=args.temperature,
            verification=None if args.verification == "none" else args.verification,
        )
    except ValueError as error:
        raise ValueError(f"cannot build the hierarchical supervision (--align-layers, lambdas...): {error}") from error


class TrainNet(nn.Module):
    """Student and (optionally) the supervision in one module, so that DDP sees the projectors' use in forward.

    The teacher is held by the supervision outside the module registry: it is never part of DDP, of
    ``state_dict()`` or of the optimizer.
    """

    def __init__(self, model: nn.Module, hs: HierarchicalSupervision | None, stereo: bool) -> None:
        super().__init__()
        self.model = model
        self.hs = hs
        self.stereo = stereo

    def forward(self, batch: Mapping[str, Any]) -> dict[str, Tensor]:
        depth = batch["depth"]
        if self.stereo:
            out = self.model(batch["thermal"], batch["thermal_right"], batch["baseline"], batch["fx"], with_mono=True)
            gt_disp = depth_to_disparity(depth, batch["baseline"], batch["fx"])
            parts = mono_stereo_loss(out, gt_disp, max_disp=float(self.model.config.max_disp))
            losses = {"depth_loss": parts["loss"], "stereo_loss": parts["stereo"], "mono_loss": parts["mono"]}
        else:
            losses = {"depth_loss": silog_loss(self.model(batch["thermal"]), depth)}
        total = losses["depth_loss"]
        if self.hs is not None:
            if self.stereo:  # one encoder call on cat([left, right]) was captured: both views are aligned
                rgb = torch.cat([batch["rgb"], batch["rgb_right"]])
                confidence = torch.cat([batch["confidence"], batch["confidence_right"]])
            else:
                rgb, confidence = batch["rgb"], batch["confidence"]
            sup = self.hs(rgb, confidence=confidence)
            losses.update(distill_loss=sup.loss, map_loss=sup.map_loss, cos_loss=sup.cos_loss, kl_loss=sup.kl_loss)
            total = total + sup.loss
        losses["loss"] = total
        return losses


def unwrap(model: nn.Module) -> nn.Module:
    return model.module if isinstance(model, nn.parallel.DistributedDataParallel) else model


def autocast(args: argparse.Namespace, device: torch.device) -> contextlib.AbstractContextManager:
    if not args.amp:
        return contextlib.nullcontext()
    dtype = torch.float16 if device.type == "cuda" else torch.bfloat16
    return torch.autocast(device_type=device.type, dtype=dtype)


# ======================================================================================================================
# checkpoints
# ======================================================================================================================
def _settings(args: argparse.Namespace) -> dict[str, Any]:
    return {k: _plain(getattr(args, k)) for k in _SETTINGS}


def _plain(value: Any) -> Any:
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, tuple):
        return list(value)
    return value


def saved_args(args: argparse.Namespace) -> dict[str, Any]:
    return {k: _plain(getattr(args, k)) for k in _RESTORED}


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
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # noqa: BLE001 - pickle, zip and torch errors alike mean "not ours"
        raise ValueError(f"cannot read checkpoint {path}: {error}") from error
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
_REQUIRED_KEYS = {
    "student": _STUDENT_KEYS,
    "train": (
        *_STUDENT_KEYS,
        *("wrapper", "optimizer", "scheduler", "epoch", "step", "best_val", "best_epoch", "rng", "args"),
        *("train_depth_sum", "train_depth_count"),
    ),
}


def _atomic_save(obj: Any, path: Path) -> None:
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
        _atomic_save(dict(ckpt), target)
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
        "settings": _settings(args),
        **extra,
    }


# ======================================================================================================================
# evaluation
# ======================================================================================================================
@torch.no_grad()
def evaluate(
    model: nn.Module,
    loader: DataLoader,
    args: argparse.Namespace,
    rt: Runtime,
    *,
    baseline_depth: float | None = None,
    desc: str = "eval",
    vis_prefix: Path | None = None,
) -> dict[str, Any]:
    """Metrics of ``model`` on a loader (all ranks' shards), and of the constant ``baseline_depth`` predictor.

    Returns ``{"metrics": {...}, "baseline": {...} or None, "images": n}``; stereo metrics hold the seven depth
    keys (depth from the stereo disparity) and the disparity keys.
    """
    model.eval()
    stereo = args.mode == "stereo"
    depth_acc = MetricAccumulator("depth", median_scaling=bool(args.median_scaling))
    disp_acc = MetricAccumulator("disparity", max_disp=METRIC_MAX_DISP) if stereo else None
    base_acc = MetricAccumulator("depth", median_scaling=bool(args.median_scaling))
    saved = 0
    if vis_prefix is not None and rt.main and args.num_vis > 0 and not _can_draw():
        vis_prefix = None  # pictures need matplotlib (the examples extra); _can_draw said so once
    rgb_source = VisualRGB(loader.dataset) if vis_prefix is not None and rt.main and args.num_vis > 0 else None
    for batch in _progress(loader, rt, desc):
        batch = device_batch(batch, args, rt.device)
        gt = batch["depth"]
        with autocast(args, rt.device):
            if stereo:
                out = model(batch["thermal"], batch["thermal_right"], batch["baseline"], batch["fx"], with_mono=False)
                pred = out["depth"].float()
            else:
                pred = model(batch["thermal"]).float()
        depth_acc.update(pred, gt)
        if disp_acc is not None:
            disp_acc.update(out["disparity"].float(), depth_to_disparity(gt, batch["baseline"], batch["fx"]))
        if baseline_depth is not None:
            base_acc.update(torch.full_like(gt, float(baseline_depth)), gt)
        if vis_prefix is not None and rt.main and saved < args.num_vis:
            for i in range(min(args.num_vis - saved, pred.shape[0])):
                save_visual(
                    vis_prefix.with_name(f"{vis_prefix.name}_{saved:02d}.png"),
                    batch,
                    pred,
                    i,
                    split=desc,
                    rgb_source=rgb_source,
                )
                saved += 1
    metrics = depth_acc.sync().compute()
    if disp_acc is not None:
        metrics.update(disp_acc.sync().compute())
    baseline = base_acc.sync().compute() if baseline_depth is not None else None
    return {"metrics": metrics, "baseline": baseline, "images": depth_acc.num_images}


def evaluate_tests(
    model: nn.Module, args: argparse.Namespace, rt: Runtime, root: Path, baseline_depth: float | None, vis_dir: Path
) -> tuple[dict[str, dict[str, float]], dict[str, dict[str, float]] | None]:
    """metrics.json content (test_day, test_night, test_rainy, avg = unweighted mean of the three) and baseline."""
    results, baselines = {}, {}
    for split, _ in TEST_SPLITS:
        loader = make_loader(make_dataset(args, root, split, train=False, with_rgb=False), args, rt, train=False)
        res = evaluate(model, loader, args, rt, baseline_depth=baseline_depth, desc=split, vis_prefix=vis_dir / split)
        results[split], baselines[split] = res["metrics"], res["baseline"]
    results["avg"] = _average_rows([results[s] for s, _ in TEST_SPLITS])
    if baseline_depth is None:
        return results, None
    baselines["avg"] = _average_rows([baselines[s] for s, _ in TEST_SPLITS])
    return results, baselines


def _average_rows(rows: Sequence[Mapping[str, float]]) -> dict[str, float]:
    return {k: float(sum(r[k] for r in rows) / len(rows)) for k in rows[0]}


_COLUMNS = (
    ("abs_rel", "AbsRel"),
    ("sq_rel", "SqRel"),
    ("rmse", "RMSE"),
    ("rmse_log", "RMSElog"),
    ("delta1", "d<1.25"),
    ("delta2", "d<1.25^2"),
    ("delta3", "d<1.25^3"),
)
_DISP_COLUMNS = (("epe", "EPE"), ("d1", "D1"), ("bad1", ">1px"), ("bad2", ">2px"), ("bad3", ">3px"))


def format_table(results: Mapping[str, Mapping[str, float]], title: str) -> str:
    """The paper's Table 1 layout: Day / Night / Rain / Avg rows; the disparity columns when present.

    Example:
        >>> row = dict(abs_rel=0.1, sq_rel=0.5, rmse=3.5, rmse_log=0.13, delta1=0.9, delta2=0.98, delta3=0.99)
        >>> print(format_table({"test_day": row, "test_night": row, "test_rainy": row, "avg": row}, "RGB-HS (Mono)"))
        RGB-HS (Mono)
        TestSet   AbsRel   SqRel    RMSE RMSElog  d<1.25 d<1.25^2 d<1.25^3
        Day        0.100   0.500   3.500   0.130   0.900    0.980    0.990
        Night      0.100   0.500   3.500   0.130   0.900    0.980    0.990
        Rain       0.100   0.500   3.500   0.130   0.900    0.980    0.990
        ------------------------------------------------------------------
        Avg        0.100   0.500   3.500   0.130   0.900    0.980    0.990
    """
    columns = list(_COLUMNS)
    if all(k in results["avg"] for k, _ in _DISP_COLUMNS):
        columns += list(_DISP_COLUMNS)
    widths = [max(7, len(label)) for _, label in columns]
    header = f"{'TestSet':<8}" + "".join(f" {label:>{w}}" for (_, label), w in zip(columns, widths, strict=True))
    lines = [title, header]
    rows = [*TEST_SPLITS, ("avg", "Avg")]
    for split, name in rows:
        if split == "avg":
            lines.append("-" * len(header))
        values = results[split]
        lines.append(f"{name:<8}" + "".join(f" {values[k]:>{w}.3f}" for (k, _), w in zip(columns, widths, strict=True)))
    return "\n".join(lines)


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
    from figures import evaluation_figure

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
def _can_draw() -> bool:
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


# ======================================================================================================================
# profile (paper Table 6)
# ======================================================================================================================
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


# ======================================================================================================================
# logging
# ======================================================================================================================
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


def _progress(iterable: Iterable, rt: Runtime, desc: str, total: int | None = None) -> Iterable:
    try:
        from tqdm import tqdm
    except ImportError:
        return iterable
    return tqdm(iterable, desc=desc, total=total, disable=not rt.main, leave=False, dynamic_ncols=True, mininterval=1)


# ======================================================================================================================
# main
# ======================================================================================================================
def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line (also callable in-process: ``main(["--synthetic", ...])``); returns 0."""
    parsed = build_parser().parse_args(argv)
    rt = init_runtime()
    try:
        return _main(parsed, rt)
    finally:
        if rt.owns_group and dist.is_initialized():
            dist.destroy_process_group()


def _main(parsed: argparse.Namespace, rt: Runtime) -> int:
    # Checkpoint settings are the defaults of a resumed or evaluated run (explicit flags still win).
    source = parsed.resume or (parsed.checkpoint if parsed.eval_only or parsed.profile else None)
    ckpt = load_checkpoint(source) if source is not None else None
    saved = None
    if ckpt is not None:
        saved = dict(ckpt.get("args") or {}, **(ckpt.get("settings") or {}))
        if parsed.mode is not None and saved.get("mode") not in (None, parsed.mode):
            raise ValueError(f"--mode {parsed.mode} but {source} holds a {saved['mode']} model")
    if parsed.resume is not None and ckpt.get("kind") != "train":
        raise ValueError(f"--resume needs last.pt or best.pt (a training checkpoint), got a {ckpt.get('kind')} one")
    args = resolve_args(parsed, saved)
    if ckpt is None and not args.profile:
        _check_backbones(args)
    if args.output_dir is None:  # a resumed run continues in its folder; an evaluation writes beside the checkpoint
        if args.resume is not None:
            args.output_dir = Path(args.resume).parent
        elif args.eval_only:
            args.output_dir = Path(args.checkpoint).parent
        else:
            args.output_dir = Path("runs") / f"{'synthetic' if args.synthetic else 'ms2'}_{args.mode}"
    output_dir = Path(args.output_dir)
    if rt.main:
        _prepare_output_dir(output_dir)
    rt.barrier()
    seed_everything(args.seed)

    if args.profile:
        return _profile(args, rt, ckpt)

    if args.synthetic:
        if not args.eval_only:
            config = model_config(args)
            chosen = ", ".join(
                f"{k.replace('_', '-')} {_plain(getattr(args, k))}" + (" (given)" if k in args.explicit else "")
                for k in ("backbone", "preset", "img_size", "batch_size", "epochs", "max_steps", "lr", "workers")
                + (("max_disp",) if args.mode == "stereo" else ())
            )
            rt.print(
                f"--synthetic: a CPU-sized configuration (explicit flags override it): {chosen}; encoder "
                f"{config.encoder} {config.encoder_kwargs}, decoder dims {list(config.crf_dims)}"
            )
        root = prepare_synthetic(args, rt)
        if not args.eval_only and ckpt is None:
            synthetic_teacher(args, rt)
    else:
        root = Path(args.data_root)
    try:
        if args.eval_only:
            return _eval_only(args, rt, ckpt, root)
        code = _train(args, rt, ckpt, root)
        if args.synthetic and not args.no_distill and not args.no_comparison and ckpt is None:
            _compare_without_teacher(args, rt, root)
        return code
    finally:
        rt.barrier()


def _check_backbones(args: argparse.Namespace) -> None:
    """--backbone / --teacher-backbone must be timm ViTs that accept --encoder-kwargs / --teacher-kwargs: built on
    the meta device (no memory, no weights, no download) so that a wrong name or keyword fails at start."""
    try:
        config = model_config(args)
    except (ValueError, TypeError, KeyError) as error:
        raise ValueError(f"--backbone {args.backbone} / --preset {args.preset}: {error}") from error
    checks = [("--backbone", "--encoder-kwargs", config.encoder, dict(config.encoder_kwargs))]
    if not args.no_distill:
        if args.teacher_kwargs is not None:
            kwargs = dict(args.teacher_kwargs)
        elif args.teacher_backbone == config.encoder:
            kwargs = dict(config.encoder_kwargs)
        else:
            kwargs = {}
        checks.append(("--teacher-backbone", "--teacher-kwargs", args.teacher_backbone, kwargs))
    import timm

    for flag, kwargs_flag, name, kwargs in checks:
        if not timm.is_model(name):
            close = timm.list_models(f"{name.split('_')[0]}_*")[:5] if "_" in name else []
            raise ValueError(f"{flag} {name}: not a timm model" + (f" (e.g. {', '.join(close)})" if close else ""))
        try:
            with torch.device("meta"):
                build_encoder(name, img_size=tuple(args.img_size), pretrained=False, **kwargs)
        except TypeError as error:
            if "img_size" in str(error):  # e.g. a ResNet: no img_size argument
                error = f"not a timm ViT ({error}); expected a VisionTransformer/Eva-style model such as vit_*"
            elif "not a timm ViT" not in str(error):
                error = f"{error} (check {kwargs_flag} {json.dumps(kwargs)})"
            raise ValueError(f"{flag} {name}: {error}") from None
        except (ValueError, RuntimeError, AssertionError) as error:
            raise ValueError(f"{flag} {name} with {kwargs_flag} {json.dumps(kwargs)}: {error}") from error


def _prepare_output_dir(output_dir: Path) -> None:
    """Create --output-dir, refusing a file or a folder this process cannot write (before any work is done)."""
    if output_dir.exists() and not output_dir.is_dir():
        raise ValueError(f"--output-dir {output_dir} is a file, not a folder")
    try:
        output_dir.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise ValueError(f"--output-dir {output_dir}: cannot create it ({error.strerror})") from error
    if not os.access(output_dir, os.W_OK | os.X_OK):
        raise ValueError(f"--output-dir {output_dir} is not writable")


def _load_model(ckpt: Mapping[str, Any], device: torch.device) -> nn.Module:
    config = MSCRFConfig.from_dict(ckpt["model_config"])
    model = build_mscrf(config)
    model.load_state_dict(ckpt["model"])
    return model.to(device)


def _profile(args: argparse.Namespace, rt: Runtime, ckpt: Mapping[str, Any] | None) -> int:
    model = _load_model(ckpt, rt.device) if ckpt is not None else build_mscrf(model_config(args))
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
    from export import onnx_cpu_timing

    timing = onnx_cpu_timing(copy.deepcopy(model).cpu(), args.img_size)
    result.update(timing)
    onnx_ms, eager_ms = timing["onnx_cpu_ms_per_image"], timing["eager_cpu_ms_per_image"]
    return (
        f"  ONNX (CPU)   {onnx_ms:.2f} ms per image with onnxruntime vs {eager_ms:.2f} ms eager PyTorch on the CPU "
        f"({eager_ms / onnx_ms:.2f}x; {int(timing['threads'])} thread(s), batch 1, median of interleaved runs)"
    )


def _eval_only(args: argparse.Namespace, rt: Runtime, ckpt: Mapping[str, Any], root: Path) -> int:
    model = _load_model(ckpt, rt.device)
    rt.print(f"evaluating {args.checkpoint} ({ckpt.get('kind')}, epoch {ckpt.get('epoch')}) on {root}")
    output_dir = Path(args.output_dir)
    # named after the evaluated checkpoint: never over the training's metrics.json (student.pt's result)
    args.metrics_file = f"metrics_{Path(args.checkpoint).stem}.json"
    results, baselines = evaluate_tests(model, args, rt, root, ckpt.get("train_mean_depth"), output_dir / "vis")
    for split, values in results.items():
        _check_finite_metrics(values, f"the {split} metrics of {args.checkpoint}")
    _report(args, rt, results, baselines, ckpt.get("train_mean_depth"), output_dir)
    return 0


def _report(
    args: argparse.Namespace,
    rt: Runtime,
    results: Mapping[str, Any],
    baselines: Mapping[str, Any] | None,
    mean_depth: float | None,
    output_dir: Path,
) -> None:
    if not rt.main:
        return
    metrics_path = output_dir / getattr(args, "metrics_file", "metrics.json")
    metrics_path.write_text(json.dumps(results, indent=1, allow_nan=False))
    method = "MSCRF" if args.no_distill else "RGB-HS"
    scaling = "median scaling" if args.median_scaling else "metric depth, no median scaling"
    title = f"{method} ({args.mode.capitalize()}) on {'synthetic ' if args.synthetic else ''}MS^2 test sets ({scaling})"
    print("\n" + format_table(results, title), flush=True)
    if baselines is not None:
        print(
            "\n"
            + format_table(
                baselines, f"Mean-depth baseline: predict the training mean depth {mean_depth:.2f} m everywhere"
            ),
            flush=True,
        )
        ours, base = results["avg"]["abs_rel"], baselines["avg"]["abs_rel"]
        verdict = f"{base / ours:.1f}x lower" if ours < base else "NOT below it"
        print(f"\navg test AbsRel {ours:.3f} vs {base:.3f} for the mean-depth predictor ({verdict})", flush=True)
    print(f"wrote {metrics_path}", flush=True)


def _compare_without_teacher(args: argparse.Namespace, rt: Runtime, root: Path) -> None:
    """--synthetic: train the same network from the same initialization (same seed, weights, batches) without the
    teacher (paper Table 3's MSCRF + DINOv3 row) into ``<output-dir>/no_teacher`` and print both side by side."""
    base = argparse.Namespace(**vars(args))
    base.no_distill = True
    base.output_dir = Path(args.output_dir) / "no_teacher"
    rt.print(f"\n--synthetic comparison: the same network and initialization without the teacher -> {base.output_dir}")
    if rt.main:
        base.output_dir.mkdir(parents=True, exist_ok=True)
    rt.barrier()
    seed_everything(base.seed)
    _train(base, rt, None, root)
    if rt.main:
        ours = json.loads((Path(args.output_dir) / "metrics.json").read_text())
        theirs = json.loads((base.output_dir / "metrics.json").read_text())
        mode = args.mode.capitalize()
        print(
            "\n" + format_comparison(ours, theirs, f"RGB-HS ({mode})", f"no teacher ({mode})"),
            flush=True,
        )


def format_comparison(
    ours: Mapping[str, Mapping[str, float]], base: Mapping[str, Mapping[str, float]], name: str, base_name: str
) -> str:
    """Two runs side by side per test set (AbsRel, RMSE, d<1.25) and their difference (ours - base).

    Example:
        >>> a = {s: dict(abs_rel=0.10, rmse=3.0, delta1=0.90) for s in ("test_day", "test_night", "test_rainy", "avg")}
        >>> b = {s: dict(abs_rel=0.12, rmse=3.5, delta1=0.88) for s in a}
        >>> print(format_comparison(a, b, "RGB-HS", "MSCRF").splitlines()[3])
        Day        0.100   3.000  0.900 |   0.120   3.500  0.880 |  -0.020  -0.500 +0.020
    """
    cols = (("abs_rel", "AbsRel", 7), ("rmse", "RMSE", 7), ("delta1", "d<1.25", 6))
    block = " ".join(f"{label:>{w}}" for _, label, w in cols)
    lines = [
        f"{name} vs {base_name} (difference = first - second; lower AbsRel/RMSE and higher d<1.25 are better)",
        f"{'':<8} {name[:22]:<22} | {base_name[:22]:<22} | difference",
        f"{'TestSet':<8} {block} | {block} | {block}",
    ]
    for split, label in [*TEST_SPLITS, ("avg", "Avg")]:
        a, b = ours[split], base[split]
        left = " ".join(f"{a[k]:>{w}.3f}" for k, _, w in cols)
        right = " ".join(f"{b[k]:>{w}.3f}" for k, _, w in cols)
        diff = " ".join(f"{a[k] - b[k]:>+{w}.3f}" for k, _, w in cols)
        lines.append(f"{label:<8} {left} | {right} | {diff}")
    return "\n".join(lines)


def _random_init_warning(args: argparse.Namespace, rt: Runtime) -> None:
    random_parts = []
    if args.weights is None and not args.pretrained:
        random_parts.append("the thermal encoder")
    if not args.no_distill and args.teacher_weights is None and not args.pretrained:
        random_parts.append("the RGB teacher")
    if random_parts:
        verb = "start" if len(random_parts) > 1 else "starts"
        rt.print(
            f"WARNING: {' and '.join(random_parts)} {verb} from random weights (no --weights, --teacher-weights "
            "or --pretrained). The paper's results need DINOv3 weights: a random teacher gives random targets. "
            "Running anyway."
        )


def _check_has_ground_truth(dataset: Dataset, split: str) -> None:
    """Fail at start when no sample of ``split`` has a valid ground-truth pixel (validation would fail after the
    first epoch). Reads samples until the first valid one: one sample on a real split."""
    for index in range(len(dataset)):
        depth = dataset[index]["depth"]
        if bool((torch.as_tensor(depth) > 1e-3).any()):
            return
    root = getattr(dataset, "root", "")
    raise ValueError(
        f"the {split} split ({len(dataset)} samples{f' under {root}' if root else ''}) has no valid ground-truth "
        "pixel (depth > 1e-3 m): check --depth-folder and the split file"
    )


def _check_finite_weights(net: nn.Module, step: int, epoch: int) -> None:
    """Non-finite weights end the run (before they are saved): an error naming the step and the tensors."""
    bad, total = [], 0
    for name, tensor in unwrap(net).state_dict().items():
        if tensor.is_floating_point():
            total += 1
            if not bool(torch.isfinite(tensor).all()):
                bad.append(name)
    if bad:
        raise FloatingPointError(
            f"{len(bad)} of {total} weight tensors are non-finite after step {step} (epoch {epoch + 1}), e.g. "
            f"{bad[:3]}; nothing was saved for this epoch (lower --lr, check --weight-decay and the data)"
        )


def _check_finite_metrics(values: Mapping[str, float], what: str) -> None:
    bad = {k: v for k, v in values.items() if not math.isfinite(v)}
    if bad:
        raise FloatingPointError(f"{what} are not finite: {bad} (the model predicts NaN/Inf)")


def _apply_resume_flags(
    args: argparse.Namespace, saved: Mapping[str, Any], optimizer: torch.optim.Optimizer, scheduler: Any
) -> list[str]:
    """Apply --lr, --weight-decay (and report --epochs) given with --resume: the loaded optimizer and scheduler
    states would otherwise silently keep the checkpoint's values. Returns the log lines."""
    lines = []
    if "lr" in args.explicit and saved.get("lr") not in (None, args.lr):
        # the cosine schedule keeps its position and restarts from the new base lr
        scheduler.base_lrs = [args.lr for _ in optimizer.param_groups]
        t_cur, t_i, eta_min = scheduler.T_cur, scheduler.T_i, scheduler.eta_min
        lr_now = eta_min + (args.lr - eta_min) * (1 + math.cos(math.pi * t_cur / t_i)) / 2
        for group in optimizer.param_groups:
            group["lr"], group["initial_lr"] = lr_now, args.lr
        scheduler._last_lr = [lr_now for _ in optimizer.param_groups]
        lines.append(f"resume: --lr {args.lr:g} applied (was {saved['lr']:g}): this epoch's lr {lr_now:.3g}")
    if "weight_decay" in args.explicit and saved.get("weight_decay") not in (None, args.weight_decay):
        for group in optimizer.param_groups:
            group["weight_decay"] = args.weight_decay
        lines.append(f"resume: --weight-decay {args.weight_decay:g} applied (was {saved['weight_decay']:g})")
    if "epochs" in args.explicit and saved.get("epochs") not in (None, args.epochs):
        lines.append(f"resume: --epochs {args.epochs} applied (was {saved['epochs']})")
    return lines


def _train(args: argparse.Namespace, rt: Runtime, ckpt: Mapping[str, Any] | None, root: Path) -> int:
    output_dir = Path(args.output_dir)
    stereo = args.mode == "stereo"
    distill = not args.no_distill
    if ckpt is None:
        _random_init_warning(args, rt)

    train_set = make_dataset(args, root, "train", train=True, with_rgb=distill)
    val_set = make_dataset(args, root, "val", train=False, with_rgb=False)
    per_rank = len(train_set) // rt.world
    if per_rank < args.batch_size:
        raise ValueError(
            f"the train split has {len(train_set)} samples, {per_rank} per process: fewer than --batch-size "
            f"{args.batch_size} (training drops incomplete batches)"
        )
    sampler = DistributedSampler(
        train_set, num_replicas=rt.world, rank=rt.rank, shuffle=True, seed=args.seed, drop_last=True
    )
    _check_has_ground_truth(val_set, "val")
    train_loader = make_loader(train_set, args, rt, train=True, sampler=sampler)
    val_loader = make_loader(val_set, args, rt, train=False)
    steps_per_epoch = min(len(train_loader), args.max_steps)

    if ckpt is not None:
        model = build_mscrf(MSCRFConfig.from_dict(ckpt["model_config"]))
        model.load_state_dict(ckpt["model"])
    else:
        model = build_student(args)
    model = model.to(rt.device)
    hs = None
    if distill:
        teacher = build_teacher(args, model.config).to(rt.device)
        hs = build_supervision(args, teacher, model).to(rt.device)
        if ckpt is not None and ckpt.get("wrapper") is not None:
            hs.load_state_dict(ckpt["wrapper"])
    net: nn.Module = TrainNet(model, hs, stereo)
    if rt.distributed:
        net = nn.parallel.DistributedDataParallel(net, device_ids=[rt.local_rank] if rt.device.type == "cuda" else None)
    params = [p for p in unwrap(net).parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=args.lr, weight_decay=args.weight_decay)
    # MSCRF: cosine annealing with warm restarts every 10 epochs down to 1e-6, stepped once an epoch.
    scheduler = torch.optim.lr_scheduler.CosineAnnealingWarmRestarts(optimizer, T_0=10, T_mult=1, eta_min=1e-6)
    scaler = torch.amp.GradScaler("cuda") if args.amp and rt.device.type == "cuda" else None

    start_epoch, step, best_val, best_epoch = 0, 0, math.inf, -1
    depth_sum, depth_count = 0.0, 0.0
    if ckpt is not None:
        optimizer.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        if scaler is not None and ckpt.get("scaler"):
            scaler.load_state_dict(ckpt["scaler"])
        start_epoch, step = int(ckpt["epoch"]), int(ckpt["step"])
        best_val, best_epoch = float(ckpt["best_val"]), int(ckpt["best_epoch"])
        depth_sum, depth_count = float(ckpt["train_depth_sum"]), float(ckpt["train_depth_count"])
        set_rng_state(ckpt["rng"])
        if rt.main:
            done = reconcile_best(Path(args.resume), ckpt, output_dir)
            if done:
                rt.print(f"WARNING: {done}")
        rt.barrier()
        rt.print(f"resumed {args.resume}: epoch {start_epoch}, step {step}, best val AbsRel {best_val:.4f}")
        for line in _apply_resume_flags(args, ckpt.get("args") or {}, optimizer, scheduler):
            rt.print(line)

    h, w = args.img_size
    rt.print(
        f"{'RGB-HS' if distill else 'MSCRF (no distillation)'} {args.mode}: student {model.config.encoder} "
        f"({sum(p.numel() for p in model.parameters()) / 1e6:.2f} M params), "
        + (f"teacher {args.teacher_backbone}, layers {list(hs.layers)} -> {list(hs.teacher_layers)}, " if hs else "")
        + f"{h}x{w}, {len(train_set)} train / {len(val_set)} val images, {steps_per_epoch} steps x {args.epochs} "
        f"epochs, batch {args.batch_size} x {rt.world} process(es), {rt.device}, {args.workers} loader worker(s) a "
        f"process (preprocessing on the {'device' if args.preprocess == 'device' else 'workers'}, PNGs decoded by "
        f"{train_set.png_decoder}); output {output_dir}"
    )
    logger = Logger(output_dir, rt, append=ckpt is not None, resume_step=step if ckpt is not None else None)

    def checkpoint(epoch: int, val_metrics: Mapping[str, float]) -> dict[str, Any]:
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
            "epoch": epoch,
            "step": step,
            "best_val": best_val,
            "best_epoch": best_epoch,
            "val_metrics": dict(val_metrics),
            "train_depth_sum": depth_sum,
            "train_depth_count": depth_count,
            "train_mean_depth": depth_sum / max(depth_count, 1.0),
            "rng": rng_state(),
            "args": saved_args(args),
            "settings": _settings(args),
        }

    try:
        for epoch in range(start_epoch, args.epochs):
            net.train()
            sampler.set_epoch(epoch)
            train_set.set_epoch(epoch)
            lr = optimizer.param_groups[0]["lr"]
            bar = _progress(train_loader, rt, f"epoch {epoch + 1}/{args.epochs}", total=steps_per_epoch)
            seen_depth = torch.zeros(2, dtype=torch.float64, device=rt.device)  # sum, count of valid gt pixels
            for index, batch in enumerate(bar):
                if index >= steps_per_epoch:
                    break
                batch = device_batch(batch, args, rt.device)
                with autocast(args, rt.device):
                    losses = net(batch)
                optimizer.zero_grad(set_to_none=True)
                if scaler is not None:
                    scaler.scale(losses["loss"]).backward()
                    scaler.step(optimizer)
                    scaler.update()
                else:
                    losses["loss"].backward()
                    optimizer.step()
                step += 1
                with torch.no_grad():
                    valid = batch["depth"] > 1e-3
                    seen_depth += torch.stack([batch["depth"][valid].double().sum(), valid.sum().double()])
                if step % args.log_every == 0 or index == steps_per_epoch - 1:
                    values = rt.mean({k: float(v.detach()) for k, v in losses.items()})
                    if not math.isfinite(values["loss"]):
                        raise FloatingPointError(f"the training loss is {values['loss']} at step {step}")
                    logger.log("train", step, {**values, "lr": lr}, epoch=epoch)
                    if hasattr(bar, "set_postfix"):
                        bar.set_postfix(loss=f"{values['loss']:.3f}")
            scheduler.step()
            _check_finite_weights(net, step, epoch)
            epoch_sum, epoch_count = rt.sum(seen_depth.tolist())  # the mean-depth baseline sees every rank's data
            depth_sum, depth_count = depth_sum + epoch_sum, depth_count + epoch_count
            rt.sync_buffers(model)  # BatchNorm statistics of rank 0 (the saved ones) for validation on every rank

            val = evaluate(
                model,
                val_loader,
                args,
                rt,
                desc="val",
                vis_prefix=output_dir / "vis" / f"val_e{epoch + 1:03d}",
            )["metrics"]
            _check_finite_metrics(val, f"the val metrics after epoch {epoch + 1} (step {step})")
            logger.log("val", step, val, epoch=epoch)
            improved = val["abs_rel"] < best_val
            if improved:
                best_val, best_epoch = val["abs_rel"], epoch + 1
            rt.print(
                f"epoch {epoch + 1}/{args.epochs}: val AbsRel {val['abs_rel']:.4f} RMSE {val['rmse']:.3f}"
                + (f" EPE {val['epe']:.3f}" if stereo else "")
                + (" (best)" if improved else f" (best {best_val:.4f} at epoch {best_epoch})")
            )
            if rt.main:
                state = checkpoint(epoch + 1, val)
                _atomic_save(state, output_dir / "last.pt")
                if improved:
                    _atomic_save(state, output_dir / "best.pt")
            rt.barrier()
    except BaseException:
        logger.close()
        raise

    # The test evaluation and student.pt are of the best epoch's weights.
    best_path = output_dir / "best.pt"
    if best_path.is_file():
        best = load_checkpoint(best_path)
        if int(best["epoch"]) != best_epoch:  # the run wrote both: another process changed best.pt
            raise ValueError(f"{best_path} holds epoch {best['epoch']} but this run's best epoch is {best_epoch}")
        model.load_state_dict(best["model"])
        best_epoch = int(best["epoch"])
    else:
        rt.print("WARNING: no best.pt (validation never improved): testing the last weights")
    if hs is not None:
        hs.remove()
    mean_depth = depth_sum / max(depth_count, 1.0)
    results, baselines = evaluate_tests(model, args, rt, root, mean_depth, output_dir / "vis")
    for split, values in results.items():
        _check_finite_metrics(values, f"the {split} metrics of the best epoch {best_epoch} (step {step})")
    if rt.main:
        _atomic_save(
            student_checkpoint(model, args, {"epoch": best_epoch, "train_mean_depth": mean_depth}),
            output_dir / "student.pt",
        )
    for split, values in results.items():
        logger.log(f"test_{split}" if not split.startswith("test") else split, step, values)
    logger.close()
    _report(args, rt, results, baselines, mean_depth, output_dir)
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except (ValueError, OSError, FloatingPointError) as error:
        print(f"train_ms2.py: error: {error}", file=sys.stderr)
        sys.exit(2)
