"""The command line of ``train_ms2.py``: the parser (argparse groups) and the resolution of the flags that were
not given (a resumed run's or a checkpoint's settings, then ``--synthetic``, then the MS^2 defaults), checked."""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from rgbhs.checks import check_resume_flags, validate_args, validate_precision
from rgbhs.config import (
    PLAIN_DEFAULTS,
    REAL_DEFAULTS,
    RESTORED,
    SYNTHETIC_CONFIG,
    TEACHER_DTYPE_CHOICES,
    VERIFICATION_CHOICES,
    amp_choice,
    apply_config,
    device_supports_bf16,
    read_config_file,
    resolve_amp,
    restored_amp,
)
from rgbhs.data.loader import WORKERS_CAP
from rgbhs.data.ms2 import PREPROCESS_CHOICES
from rgbhs.models.config import MATCHING_FEATURES, MSCRFConfig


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


def _fraction(text: str) -> float:
    """argparse type of --labelled-fraction: a number in (0, 1] or a ratio ``a/b`` such as ``1/16``."""
    try:
        top, _, bottom = text.partition("/")
        value = float(top) / float(bottom) if bottom else float(top)
    except (ValueError, ZeroDivisionError):
        raise argparse.ArgumentTypeError(f"expected a fraction such as 0.25 or 1/16, got {text!r}") from None
    if not 0.0 < value <= 1.0:
        raise argparse.ArgumentTypeError(f"expected a fraction in (0, 1] such as 0.25 or 1/16, got {text!r}")
    return value


# A help text that ends in [DEFAULT] (or [DEFAULT:<format spec>]) shows the value that resolve_args fills the flag
# with from the tables (rgbhs.config.PLAIN_DEFAULTS, REAL_DEFAULTS; the model's own for the model's options): typed
# once, in the table, so that --help cannot say another value than a run uses.
_DEFAULT_MARK = re.compile(r"\[DEFAULT(?::([^\]]*))?\]$")
_MODEL_DEFAULTS = {f.name: f.default for f in dataclasses.fields(MSCRFConfig)}


def _shown(value: Any, spec: str = "") -> str:
    """A default as --help shows it: a tuple as its items (``256 640``), a per-mode table as ``30 mono, 40 stereo``,
    a float under 1e-3 in short scientific form (``1e-4``), anything else as ``format(value, spec)``."""
    if isinstance(value, Mapping):
        return ", ".join(f"{_shown(v, spec)} {mode}" for mode, v in value.items())
    if isinstance(value, tuple):
        return " ".join(_shown(v, spec) for v in value)
    if isinstance(value, float) and not spec and 0 < abs(value) < 1e-3:
        mantissa, exponent = f"{value:e}".split("e")
        return f"{mantissa.rstrip('0').rstrip('.')}e{int(exponent)}"
    return format(value, spec)


def _show_defaults(parser: argparse.ArgumentParser) -> None:
    """Write each flag's table default where its help text ends in the [DEFAULT] mark."""
    for action in parser._actions:
        mark = _DEFAULT_MARK.search(action.help or "")
        if mark is None:
            continue
        for table in (PLAIN_DEFAULTS, REAL_DEFAULTS, _MODEL_DEFAULTS):
            if action.dest in table:
                break
        else:
            raise KeyError(f"--help of {action.option_strings[0]} shows a default that no table holds")
        action.help = action.help[: mark.start()] + f"[{_shown(table[action.dest], mark.group(1) or '')}]"


def _add_opposites(parser: argparse.ArgumentParser) -> None:
    """Give every switch its opposite (``--no-distill`` / ``--distill``, ``--synthetic`` / ``--no-synthetic``): the
    same dest set to False, so that a switch a --config file turns on can be turned off on the command line (a flag
    overrides the file; a switch that only sets True could not). Both default to None: neither given, the file's
    value or the run's default applies."""
    for action in list(parser._actions):
        if not isinstance(action, argparse._StoreTrueAction):
            continue
        flag = action.option_strings[0]
        opposite = "--" + flag[5:] if flag.startswith("--no-") else "--no-" + flag[2:]
        action.container.add_argument(
            opposite, dest=action.dest, action="store_false", default=None, help=f"the opposite of {flag}"
        )


def build_parser() -> argparse.ArgumentParser:
    """The command line; every flag whose default depends on --synthetic/--mode/--resume parses to None."""
    p = argparse.ArgumentParser(
        prog="train_ms2.py",
        description="Train / evaluate RGB-HS (thermal depth with hierarchical supervision from an RGB teacher) "
        "and its MSCRF baselines on MS^2, mono or stereo. Defaults in [brackets]; see docs/ms2.md.",
    )
    p.add_argument(
        "--config",
        type=Path,
        default=None,
        help="a YAML file of flags (examples/configs/ has one per row of the paper's tables; 'base:' inherits "
        "another file); flags on the command line override it. Every run writes its resolved flags to "
        "<output-dir>/config.yaml, which --config reads again",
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
    g.add_argument(
        "--labelled-fraction",
        type=_fraction,
        default=None,
        help="pair-rich, label-scarce training: only this fraction of the training frames keeps its depth (evenly "
        "spaced in the reader's order: 1/16 keeps frames 0, 16, 32, ... of the split); the alignment still sees "
        "every RGB-thermal pair, validation and tests are unchanged. A number or a ratio such as 1/16 [DEFAULT:g]",
    )
    g.add_argument(
        "--labelled-frames",
        type=Path,
        default=None,
        help="pair-rich, label-scarce training: a text file of the training frames that keep their depth, one "
        "'SEQUENCE FRAME' a line (e.g. '_2021-08-02-10-27-41 000016'; '#' starts a comment); the other training "
        "frames are seen by the alignment only",
    )
    g.add_argument("--img-size", type=int, nargs=2, default=None, metavar=("H", "W"), help="input size [DEFAULT]")
    g.add_argument(
        "--workers",
        type=int,
        default=None,
        help=f"DataLoader workers per process [the CPUs of the process's affinity / processes per node - 1, at most "
        f"{WORKERS_CAP}; --synthetic {SYNTHETIC_CONFIG['workers']}]",
    )
    g.add_argument(
        "--preprocess",
        choices=PREPROCESS_CHOICES,
        default=None,
        help="where the thermal percentile clip, the normalizations and the RGB confidence run: in the loader "
        "workers, or batched on the training device (the workers then only decode and resample) [DEFAULT]",
    )
    g = p.add_argument_group("model")
    g.add_argument("--mode", choices=("mono", "stereo"), default=None, help="mono or stereo network [DEFAULT]")
    g.add_argument("--backbone", default=None, help="timm encoder of the thermal student [DEFAULT]")
    g.add_argument("--teacher-backbone", default=None, help="timm encoder of the RGB teacher [= --backbone]")
    g.add_argument(
        "--preset",
        choices=("vit_s", "vit_b", "vit_l", "tiny"),
        default=None,
        help="MSCRF decoder/encoder preset (rgbhs.models.config.PRESETS) [from --backbone]",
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
    for flag in ("--weights-prefix", "--teacher-weights-prefix"):
        g.add_argument(
            flag,
            default=None,
            metavar="PREFIX",
            help=f"the key prefix of the encoder in the {flag[2:-7]} file (e.g. 'net.backbone.'), when it is "
            "none of those detected (module., model.encoder., encoder., backbone., student., teacher. and their "
            "pairs; torch.compile's _orig_mod. anywhere is always removed) [detected]",
        )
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
        "--max-disp",
        type=int,
        default=None,
        help=f"stereo: largest disparity of the network [{REAL_DEFAULTS['max_disp']}; --synthetic "
        f"{SYNTHETIC_CONFIG['max_disp']}]",
    )
    g.add_argument(
        "--matching-features",
        choices=MATCHING_FEATURES,
        default=None,
        help="stereo: features of the cost volumes, a small conv stem on the thermal image or the reassembled ViT "
        "features (MSCRF's literal design) [DEFAULT]",
    )
    g = p.add_argument_group("training")
    g.add_argument("--epochs", type=int, default=None, help="epochs [DEFAULT]")
    g.add_argument("--batch-size", type=int, default=None, help="images per process and step [DEFAULT]")
    g.add_argument("--lr", type=float, default=None, help="AdamW learning rate [DEFAULT]")
    g.add_argument(
        "--weight-decay",
        type=float,
        default=None,
        help=f"AdamW weight decay [{PLAIN_DEFAULTS['weight_decay']}, torch's default]",
    )
    g.add_argument("--max-steps", type=int, default=None, help="at most this many batches an epoch [DEFAULT]")
    g.add_argument(
        "--amp",
        type=amp_choice,
        nargs="?",
        const="auto",
        default=None,
        metavar="{bf16,fp16,off,auto}",
        help="mixed precision: bf16 autocast, fp16 autocast with a GradScaler, or off; --amp alone (auto) is bf16 "
        "where the device has bfloat16 (the CPU, CUDA from Ampere on), else fp16 "
        f"[{resolve_amp(None, 'cuda', bf16_supported=True)} on CUDA with bfloat16, "
        f"else {resolve_amp(None, 'cpu', bf16_supported=True)}]",
    )
    g.add_argument(
        "--teacher-dtype",
        choices=TEACHER_DTYPE_CHOICES,
        default=None,
        help="dtype of the frozen RGB teacher's weights and forward; the alignment losses stay float32 [DEFAULT]",
    )
    g.add_argument(
        "--shard-teacher",
        action="store_true",
        default=None,
        help="under torchrun: shard the frozen teacher over the ranks with FSDP2 (per block + root, resharded after "
        "each forward), its parameters all-gathered in --teacher-dtype, bfloat16 on CUDA unless given (docs/usage.md "
        "'A teacher sharded with FSDP2')",
    )
    g.add_argument("--seed", type=int, default=None, help="seed of everything (init, sampling, augmentation) [DEFAULT]")
    g.add_argument("--log-every", type=int, default=None, help="log the training losses every N steps [DEFAULT]")
    g = p.add_argument_group("hierarchical supervision (paper Eq. 2-12)")
    g.add_argument("--no-distill", action="store_true", default=None, help="no teacher: the MSCRF + ViT baseline")
    g.add_argument("--no-map", action="store_true", default=None, help="lambda_map = 0 (Table 4: latent only)")
    g.add_argument("--no-latent", action="store_true", default=None, help="lambda_cos = lambda_kl = 0 (map only)")
    g.add_argument("--lambda-map", type=float, default=None, help="weight of the correlation loss [DEFAULT]")
    g.add_argument("--lambda-cos", type=float, default=None, help="weight of the cosine loss [DEFAULT]")
    g.add_argument("--lambda-kl", type=float, default=None, help="weight of the KL loss [DEFAULT]")
    g.add_argument("--temperature", type=float, default=None, help="softmax temperature of the KL loss [DEFAULT]")
    g.add_argument(
        "--verification",
        choices=VERIFICATION_CHOICES,
        default=None,
        help="how the RGB confidence is applied (none = Table 5 without verification) [DEFAULT]",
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
    g.add_argument(
        "--overwrite",
        action="store_true",
        default=None,
        help="train into an --output-dir that holds another run (its student.pt, metrics.json, best.pt, last.pt) "
        "and replace it; without it such a folder is refused, unless its config.yaml is this run's (a rerun). "
        "Command line only, never read from a --config file",
    )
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
    g.add_argument("--num-vis", type=int, default=None, help="PNGs saved per evaluated split [DEFAULT]")
    _add_opposites(p)
    _show_defaults(p)
    return p


def parse_command_line(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """The parsed flags, with those of ``--config`` set where the command line gave none."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.config is not None:
        typed = {k for k, v in vars(args).items() if v is not None}
        apply_config(args, parser, read_config_file(args.config))
        # what the file set, not the user: --resume refuses flags typed with it, not those of a run's config.yaml
        args.from_config = sorted(k for k, v in vars(args).items() if v is not None and k not in typed)
    return args


def resolve_args(args: argparse.Namespace, saved: Mapping[str, Any] | None = None) -> argparse.Namespace:
    """Fill the flags that were not given: from ``saved`` (a resumed run's or a checkpoint's settings), then the
    --synthetic configuration, then the MS^2 defaults; then check everything. ``args.explicit`` lists the given ones.

    Raises:
        ValueError: a flag value or a combination of flags that cannot work.
    """
    out = argparse.Namespace(**vars(args))
    out.explicit = sorted(k for k, v in vars(args).items() if v is not None and k != "from_config")
    if saved and getattr(args, "resume", None) is not None:
        check_resume_flags(out, saved)
    if saved:
        for key in RESTORED:
            if key == "synthetic" and out.data_root is not None:
                continue  # an explicit dataset wins over the synthetic one the checkpoint was trained on
            if getattr(out, key, None) is None and key in saved and saved[key] is not None:
                value = saved[key]
                if key == "amp":
                    value = restored_amp(value, _device_type())
                setattr(out, key, Path(value) if key == "teacher_weights" else value)
    for key, value in PLAIN_DEFAULTS.items():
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
    device = _device_type()
    bf16 = device_supports_bf16(device)
    out.amp = resolve_amp(out.amp, device, bf16_supported=bf16)
    validate_precision(out, device, bf16)
    validate_args(out)
    return out


def _device_type() -> str:
    """The device type this process will train on, as rgbhs.runtime.init_runtime picks it."""
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def _preset_for(backbone: str) -> str:
    """The MSCRF preset of a timm backbone name when none is given: vit_l, vit_s, else vit_b."""
    name = backbone.lower()
    if "large" in name or "vitl" in name:
        return "vit_l"
    if "small" in name or "vits" in name:
        return "vit_s"
    return "vit_b"
