"""Train and evaluate RGB-HS (and its MSCRF baselines) on MS^2: one command for mono and stereo, train and eval.

The thermal student is the MSCRF-style network of :mod:`rgbhs.models.mscrf` (a timm DINOv3 ViT encoder, NeWCRF
decoder); the frozen RGB teacher is a timm ViT of the same family, and ``HierarchicalSupervision`` aligns every
student block with the teacher on the paired RGB image (paper Sec. 3). ``--no-distill`` trains the MSCRF + DINOv3
baseline (paper Table 3). Protocol, defaults and every choice: ``docs/ms2.md``.

Quick start (no dataset needed; 2 CPU cores, minutes): both encoders start from a synthetic RGB teacher
(:mod:`rgbhs.synthetic.teacher`, pretrained on first use and cached in ``runs/synthetic_teacher``), and a second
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
import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch.distributed as dist

from rgbhs.build import check_backbones, model_config
from rgbhs.checkpoint import load_checkpoint, plain_value
from rgbhs.cli import build_parser, parse_command_line, resolve_args
from rgbhs.config import check_output_dir
from rgbhs.evaluate import check_finite_metrics, evaluate_tests
from rgbhs.profiling import load_model, profile_run
from rgbhs.runtime import Runtime, init_runtime, seed_everything
from rgbhs.spread import MEASURED_SPREAD, configuration_differences, spread_sentence
from rgbhs.synthetic.prepare import prepare_synthetic, synthetic_teacher
from rgbhs.tables import format_comparison, report_results
from rgbhs.train import train


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line (also callable in-process: ``main(["--synthetic", ...])``); returns 0."""
    parsed = parse_command_line(argv)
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
        check_backbones(args)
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
        return profile_run(args, rt, ckpt)

    if args.synthetic:
        if not args.eval_only:
            config = model_config(args)
            chosen = ", ".join(
                f"{k.replace('_', '-')} {plain_value(getattr(args, k))}" + (" (given)" if k in args.explicit else "")
                for k in ("backbone", "preset", "img_size", "batch_size", "epochs", "max_steps", "lr", "workers")
                + (("max_disp",) if args.mode == "stereo" else ())
            )
            rt.print(
                f"--synthetic: a CPU-sized configuration (explicit flags override it): {chosen}; encoder "
                f"{config.encoder} {config.encoder_kwargs}, decoder dims {list(config.crf_dims)}"
            )
        if not args.eval_only and ckpt is None:  # refuse another run's folder before writing or pretraining anything
            check_output_dir(args, build_parser(), Path(args.output_dir), early=True)
        root = prepare_synthetic(args, rt)
        if not args.eval_only and ckpt is None:
            synthetic_teacher(args, rt)
    else:
        root = Path(args.data_root)
    try:
        if args.eval_only:
            return _eval_only(args, rt, ckpt, root)
        code = train(args, rt, ckpt, root)
        if args.synthetic and not args.no_distill and not args.no_comparison and ckpt is None:
            _compare_without_teacher(args, rt, root)
        return code
    finally:
        rt.barrier()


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


def _eval_only(args: argparse.Namespace, rt: Runtime, ckpt: Mapping[str, Any], root: Path) -> int:
    model = load_model(ckpt, rt.device)
    rt.print(f"evaluating {args.checkpoint} ({ckpt.get('kind')}, epoch {ckpt.get('epoch')}) on {root}")
    output_dir = Path(args.output_dir)
    # named after the evaluated checkpoint: never over the training's metrics.json (student.pt's result)
    args.metrics_file = f"metrics_{Path(args.checkpoint).stem}.json"
    results, baselines = evaluate_tests(model, args, rt, root, ckpt.get("train_mean_depth"), output_dir / "vis")
    for split, values in results.items():
        check_finite_metrics(values, f"the {split} metrics of {args.checkpoint}")
    report_results(args, rt, results, baselines, ckpt.get("train_mean_depth"), output_dir)
    return 0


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
    train(base, rt, None, root)
    if rt.main:
        ours = json.loads((Path(args.output_dir) / "metrics.json").read_text())
        theirs = json.loads((base.output_dir / "metrics.json").read_text())
        mode = args.mode.capitalize()
        print(
            "\n" + format_comparison(ours, theirs, f"RGB-HS ({mode})", f"no teacher ({mode})"),
            flush=True,
        )
        print("\n" + _spread_lines(args, ours["avg"]["abs_rel"] - theirs["avg"]["abs_rel"]), flush=True)


def _spread_lines(args: argparse.Namespace, difference: float) -> str:
    """This run's difference beside the seed spread measured for its configuration (rgbhs.spread), if any."""
    fraction = float(args.labelled_fraction)
    reference = resolve_args(build_parser().parse_args(["--synthetic"]))
    setting = "" if fraction == 1.0 else f", {fraction:g} of the training frames labelled"
    measured = MEASURED_SPREAD.get(round(fraction, 6))
    differences = configuration_differences(args, reference)
    return spread_sentence(difference, measured, differences=differences, setting=setting)
