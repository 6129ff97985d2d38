"""The training loop of ``train_ms2.py``: one run from its arguments, with validation, checkpoints, resume, and
the test evaluation of the best epoch."""

from __future__ import annotations

import argparse
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.utils.data import DistributedSampler

from rgbhs.build import TrainNet, amp_mode, build_student, build_supervision, build_teacher, shard_teacher, unwrap
from rgbhs.checkpoint import (
    RunState,
    atomic_save,
    load_checkpoint,
    reconcile_best,
    student_checkpoint,
    train_checkpoint,
)
from rgbhs.cli import build_parser
from rgbhs.config import alignment_lambdas, check_output_dir, write_resolved_config
from rgbhs.data.labels import LabelledSubset, labelled_indices
from rgbhs.data.loader import device_batch, make_dataset, make_loader
from rgbhs.evaluate import check_finite_metrics, check_has_ground_truth, evaluate, evaluate_tests
from rgbhs.log import SMALL_ALIGNMENT_SHARE, Logger, alignment_share, loss_terms, progress, progress_fields
from rgbhs.models.config import MSCRFConfig
from rgbhs.models.mscrf import build_mscrf
from rgbhs.runtime import Runtime, set_rng_state
from rgbhs.step import train_step
from rgbhs.tables import report_results


def random_init_warning(args: argparse.Namespace) -> str | None:
    """The warning for the encoders that start from random weights, naming exactly those (None when neither)."""
    student_random = args.weights is None and not args.pretrained
    teacher_random = not args.no_distill and args.teacher_weights is None and not args.pretrained
    if student_random and teacher_random:
        return (
            "WARNING: the thermal encoder and the RGB teacher start from random weights (no --weights, "
            "--teacher-weights or --pretrained). The paper's results need DINOv3 weights: a random teacher gives "
            "random targets. Running anyway."
        )
    if teacher_random:
        return (
            "WARNING: the RGB teacher starts from random weights (no --teacher-weights or --pretrained): its "
            "features are random targets for the alignment. The paper's teacher is DINOv3. Running anyway."
        )
    if student_random:
        where = "" if args.no_distill else " (the teacher is loaded; the paper starts the student from the same DINOv3)"
        return (
            f"WARNING: the thermal encoder starts from random weights (no --weights or --pretrained){where}. "
            "Running anyway."
        )
    return None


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


def train(args: argparse.Namespace, rt: Runtime, ckpt: Mapping[str, Any] | None, root: Path) -> int:
    output_dir = Path(args.output_dir)
    stereo = args.mode == "stereo"
    distill = not args.no_distill
    if ckpt is None:
        warning = random_init_warning(args)
        if warning:
            rt.print(warning)
    if ckpt is None:  # a new run: never over another one without --overwrite (a resumed run continues its own)
        note = check_output_dir(args, build_parser(), output_dir)
        if note:
            rt.print(note)
    rt.barrier()  # every rank has looked at the folder before rank 0 writes into it
    if rt.main:
        write_resolved_config(args, build_parser(), output_dir / "config.yaml")

    train_set = make_dataset(args, root, "train", train=True, with_rgb=distill)
    labelled = labelled_indices(args, train_set.samples)
    if labelled is not None:  # pair-rich, label-scarce: every pair aligned, the depth of the labelled frames only
        train_set = LabelledSubset(train_set, labelled)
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
    check_has_ground_truth(val_set, "val")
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
        if getattr(args, "shard_teacher", False):
            teacher = shard_teacher(args, teacher, rt.device)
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
    # fp16 overflows without loss scaling; bf16 has float32's exponent range and needs no scaler.
    scaler = torch.amp.GradScaler(rt.device.type) if amp_mode(args, rt.device) == "fp16" else None

    state = RunState()
    if ckpt is not None:
        optimizer.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        if scaler is not None and ckpt.get("scaler"):
            scaler.load_state_dict(ckpt["scaler"])
        state = RunState.from_checkpoint(ckpt)
        set_rng_state(ckpt["rng"])
        if rt.main:
            done = reconcile_best(Path(args.resume), ckpt, output_dir)
            if done:
                rt.print(f"WARNING: {done}")
        rt.barrier()
        rt.print(f"resumed {args.resume}: epoch {state.epoch}, step {state.step}, best val AbsRel {state.best_val:.4f}")
        for line in _apply_resume_flags(args, ckpt.get("args") or {}, optimizer, scheduler):
            rt.print(line)

    h, w = args.img_size
    rt.print(
        f"{'RGB-HS' if distill else 'MSCRF (no distillation)'} {args.mode}: student {model.config.encoder} "
        f"({sum(p.numel() for p in model.parameters()) / 1e6:.2f} M params), "
        + (f"teacher {args.teacher_backbone}, layers {list(hs.layers)} -> {list(hs.teacher_layers)}, " if hs else "")
        + f"{h}x{w}, {len(train_set)} train"
        + (f" ({len(labelled)} of them with depth, the alignment on all)" if labelled is not None else "")
        + f" / {len(val_set)} val images, {steps_per_epoch} steps x {args.epochs} "
        f"epochs, batch {args.batch_size} x {rt.world} process(es), {rt.device}, {args.workers} loader worker(s) a "
        f"process (preprocessing on the {'device' if args.preprocess == 'device' else 'workers'}, PNGs decoded by "
        f"{train_set.png_decoder}); output {output_dir}"
    )
    logger = Logger(output_dir, rt, append=ckpt is not None, resume_step=state.step if ckpt is not None else None)

    told_terms = False
    lambdas = alignment_lambdas(args)
    try:
        for epoch in range(state.epoch, args.epochs):
            net.train()
            sampler.set_epoch(epoch)
            train_set.set_epoch(epoch)
            lr = optimizer.param_groups[0]["lr"]
            bar = progress(train_loader, rt, f"epoch {epoch + 1}/{args.epochs}", total=steps_per_epoch)
            seen_depth = torch.zeros(2, dtype=torch.float64, device=rt.device)  # sum, count of valid gt pixels
            for index, batch in enumerate(bar):
                if index >= steps_per_epoch:
                    break
                batch = device_batch(batch, args, rt.device)
                losses = train_step(net, batch, optimizer, args, rt.device, scaler=scaler)
                state.step += 1
                with torch.no_grad():
                    valid = batch["depth"] > 1e-3
                    seen_depth += torch.stack([batch["depth"][valid].double().sum(), valid.sum().double()])
                if state.step % args.log_every == 0 or index == steps_per_epoch - 1:
                    values = rt.mean({k: float(v.detach()) for k, v in losses.items()})
                    if not math.isfinite(values["loss"]):
                        raise FloatingPointError(f"the training loss is {values['loss']} at step {state.step}")
                    share = alignment_share(values)
                    if share is not None:
                        values["align_share"] = share
                    logger.log("train", state.step, {**values, "lr": lr}, epoch=epoch)
                    if hasattr(bar, "set_postfix"):
                        bar.set_postfix(progress_fields(values))
                    if not told_terms:  # once a run: how large each term is, so that the lambdas can be set
                        told_terms = True
                        rt.print(f"step {state.step}: {loss_terms(values, lambdas)}")
                        if share is not None and share < SMALL_ALIGNMENT_SHARE:
                            rt.print(
                                f"WARNING: the alignment is {100 * share:.2g} % of the loss: next to the depth loss "
                                "its gradient may do little; raise --lambda-map/--lambda-cos/--lambda-kl (see "
                                "docs/usage.md, the lambdas against another task loss)"
                            )
            scheduler.step()
            _check_finite_weights(net, state.step, epoch)
            epoch_sum, epoch_count = rt.sum(seen_depth.tolist())  # the mean-depth baseline sees every rank's data
            state.train_depth_sum += epoch_sum
            state.train_depth_count += epoch_count
            rt.sync_buffers(model)  # BatchNorm statistics of rank 0 (the saved ones) for validation on every rank

            val = evaluate(
                model,
                val_loader,
                args,
                rt,
                desc="val",
                vis_prefix=output_dir / "vis" / f"val_e{epoch + 1:03d}",
            )["metrics"]
            check_finite_metrics(val, f"the val metrics after epoch {epoch + 1} (step {state.step})")
            logger.log("val", state.step, val, epoch=epoch)
            improved = val["abs_rel"] < state.best_val
            if improved:
                state.best_val, state.best_epoch = val["abs_rel"], epoch + 1
            state.epoch, state.val_metrics = epoch + 1, dict(val)
            rt.print(
                f"epoch {epoch + 1}/{args.epochs}: val AbsRel {val['abs_rel']:.4f} RMSE {val['rmse']:.3f}"
                + (f" EPE {val['epe']:.3f}" if stereo else "")
                + (" (best)" if improved else f" (best {state.best_val:.4f} at epoch {state.best_epoch})")
            )
            if rt.main:
                saved = train_checkpoint(state, model, hs, optimizer, scheduler, scaler, args)
                atomic_save(saved, output_dir / "last.pt")
                if improved:
                    atomic_save(saved, output_dir / "best.pt")
            rt.barrier()
    except BaseException:
        logger.close()
        raise

    # The test evaluation and student.pt are of the best epoch's weights.
    best_path = output_dir / "best.pt"
    if best_path.is_file():
        best = load_checkpoint(best_path)
        if int(best["epoch"]) != state.best_epoch:  # the run wrote both: another process changed best.pt
            raise ValueError(f"{best_path} holds epoch {best['epoch']} but this run's best epoch is {state.best_epoch}")
        model.load_state_dict(best["model"])
    else:
        rt.print("WARNING: no best.pt (validation never improved): testing the last weights")
    if hs is not None:
        hs.remove()
    mean_depth = state.train_mean_depth
    results, baselines = evaluate_tests(model, args, rt, root, mean_depth, output_dir / "vis")
    for split, values in results.items():
        check_finite_metrics(values, f"the {split} metrics of the best epoch {state.best_epoch} (step {state.step})")
    if rt.main:
        atomic_save(
            student_checkpoint(model, args, {"epoch": state.best_epoch, "train_mean_depth": mean_depth}),
            output_dir / "student.pt",
        )
    for split, values in results.items():
        logger.log(f"test_{split}" if not split.startswith("test") else split, state.step, values)
    logger.close()
    report_results(args, rt, results, baselines, mean_depth, output_dir)
    return 0
