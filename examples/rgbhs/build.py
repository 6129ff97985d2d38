"""The networks of a run: the thermal student (MSCRF), the frozen RGB teacher, the hierarchical supervision,
and the module DDP trains (:class:`TrainNet`: student, supervision and the losses of one step)."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from rgbhs.config import alignment_lambdas, amp_dtype, device_supports_bf16, resolve_amp, teacher_dtype
from rgbhs.models.config import MSCRFConfig, build_encoder
from rgbhs.models.losses import mono_stereo_loss, silog_loss
from rgbhs.models.mscrf import build_mscrf
from rgbhs.models.stereo import depth_to_disparity
from thermo_distill.supervision import HierarchicalSupervision
from thermo_distill.weights import EncoderLoadReport, load_encoder_weights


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


# The prefix each weights flag takes when a file holds more than one encoder (a distillation run's own file).
_FLAG_ENCODER = {"--weights": "student.", "--teacher-weights": "teacher."}


def _load_weights(encoder: nn.Module, path: Path, flag: str, args: argparse.Namespace) -> EncoderLoadReport:
    """The strict loader with the flag's name in its errors; one printed line per file (rank 0), and a warning
    with the counts when --allow-partial-weights let a partial load through."""
    allow = bool(getattr(args, "allow_partial_weights", False))
    prefix = getattr(args, flag[2:].replace("-", "_") + "_prefix", None)
    # A file of a distillation run holds both encoders: the flag says which one it wants (never the first found).
    prefer = _FLAG_ENCODER[flag]
    try:
        report = load_encoder_weights(encoder, path, strict=not allow, prefix=prefix, prefer_prefix=prefer)
    except (ValueError, FileNotFoundError) as error:
        raise type(error)(f"{flag}: {error}") from None
    if int(os.environ.get("RANK", "0")) == 0:
        print(f"{flag}: {report}", flush=True)
        if prefix is None and len(report.encoders) > 1:
            print(
                f"{flag}: took the encoder under {report.prefix!r}, the one {flag} takes from a file of several "
                f"({flag}-prefix PREFIX picks another)",
                flush=True,
            )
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


def teacher_kwargs(args: argparse.Namespace, student_config: MSCRFConfig) -> dict[str, Any]:
    """The teacher's ``timm.create_model`` arguments: --teacher-kwargs, else the student's when it is the same model."""
    if args.teacher_kwargs is not None:
        return dict(args.teacher_kwargs)
    if args.teacher_backbone == student_config.encoder:
        return dict(student_config.encoder_kwargs)
    return {}


def build_teacher(args: argparse.Namespace, student_config: MSCRFConfig) -> nn.Module:
    """The frozen RGB encoder: same family and input size; the student's encoder kwargs when it is the same model."""
    kwargs = teacher_kwargs(args, student_config)
    teacher = build_encoder(
        args.teacher_backbone,
        img_size=tuple(args.img_size),
        pretrained=bool(args.pretrained and args.teacher_weights is None),
        **kwargs,
    )
    if args.teacher_weights is not None:
        _load_weights(teacher, args.teacher_weights, "--teacher-weights", args)
    return teacher


def sharded_teacher_dtype(args: argparse.Namespace, device: torch.device) -> torch.dtype | None:
    """The parameter dtype a --shard-teacher teacher runs in: --teacher-dtype when given, else bfloat16 on a CUDA
    device that has it (a frozen teacher loses nothing for training, and its all-gathers halve), else its own
    (None)."""
    name = getattr(args, "teacher_dtype", None) or "float32"
    if "teacher_dtype" not in getattr(args, "explicit", ()) and device.type == "cuda" and device_supports_bf16("cuda"):
        name = "bfloat16"
    return None if name == "float32" else teacher_dtype(name)


def shard_teacher(args: argparse.Namespace, teacher: nn.Module, device: torch.device) -> nn.Module:
    """--shard-teacher: the teacher sharded over the world with FSDP2, as dinov3 shards its teacher: one unit per
    block, then the root, resharded after every forward (it runs forward only, so nothing stays gathered between
    steps), parameters all-gathered in :func:`sharded_teacher_dtype`. The blocks do not cast their inputs
    (``cast_forward_inputs=False``): FSDP2 does not round the RoPE sin/cos the root hands them to bf16 (issue 27
    reports a DINOv3 teacher's maps 0.0078 off a bf16 copy's with the cast; a tiny timm Eva gave 0.0 either way,
    2 gloo processes). Methods other than ``forward`` that code may call on the teacher are
    registered with ``register_fsdp_forward_method`` (else their parameters are shards in there).

    Raises:
        ValueError: no process group of more than one rank (one process has nothing to shard over).
    """
    import torch.distributed as dist
    from torch.distributed.fsdp import MixedPrecisionPolicy, fully_shard, register_fsdp_forward_method

    from thermo_distill import FeatureTap

    world = dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1
    if world < 2:
        raise ValueError(
            "--shard-teacher shards the teacher over the ranks of a torchrun launch, but this run is one process "
            "(no torch.distributed process group of 2 ranks or more): launch it with torchrun --nproc_per_node=N, "
            "or leave out --shard-teacher (the teacher is then replicated on the device)"
        )
    dtype = sharded_teacher_dtype(args, device)
    blocks = FeatureTap(teacher, attach=False).blocks  # the blocks the supervision's discovery finds
    for block in blocks:
        policy = MixedPrecisionPolicy(param_dtype=dtype, cast_forward_inputs=False)
        fully_shard(block, reshard_after_forward=True, mp_policy=policy)
    fully_shard(teacher, reshard_after_forward=True, mp_policy=MixedPrecisionPolicy(param_dtype=dtype))
    for name in ("forward_features", "forward_intermediates", "get_intermediate_layers"):
        if callable(getattr(teacher, name, None)):
            register_fsdp_forward_method(teacher, name)
    return teacher


def build_supervision(args: argparse.Namespace, teacher: nn.Module, student: nn.Module) -> HierarchicalSupervision:
    """The wrapper of the run's flags. ``--teacher-dtype`` other than float32 is the wrapper's ``teacher_dtype``:
    the teacher's forward in that dtype, the alignment losses in float32 as ever. A --shard-teacher teacher has its
    dtype from FSDP2's mixed precision (:func:`shard_teacher`) instead."""
    name = getattr(args, "teacher_dtype", None) or "float32"
    dtype = None if name == "float32" else teacher_dtype(name)  # None: the teacher as built (float32), as before
    if getattr(args, "shard_teacher", False):
        dtype = None
    try:
        return HierarchicalSupervision(
            teacher,
            student.encoder,
            layers=args.align_layers,
            **{f"lambda_{k}": v for k, v in alignment_lambdas(args).items()},
            temperature=args.temperature,
            verification=None if args.verification == "none" else args.verification,
            # The MS^2 reader hands the teacher ImageNet-normalized RGB (and the confidence it computed from the
            # unnormalized image): declared, so the wrapper neither normalizes it again nor scores it as raw.
            rgb_input="normalized",
            teacher_normalization="imagenet",
            teacher_dtype=dtype,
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
    """The autocast context of ``args.amp`` on ``device`` (a null context for ``"off"``). ``args.amp`` is resolved
    by ``rgbhs.cli.resolve_args``; an unresolved value (None, True/False, ``"auto"``) is resolved the same way."""
    dtype = amp_dtype(amp_mode(args, device))
    if dtype is None:
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.type, dtype=dtype)


def amp_mode(args: argparse.Namespace, device: torch.device) -> str:
    """``"bf16"``, ``"fp16"`` or ``"off"``: ``args.amp`` resolved for ``device`` (as ``rgbhs.config.resolve_amp``)."""
    return resolve_amp(getattr(args, "amp", None), device.type, bf16_supported=device_supports_bf16(device.type))


def check_backbones(args: argparse.Namespace) -> None:
    """--backbone / --teacher-backbone must be timm ViTs that accept --encoder-kwargs / --teacher-kwargs: built on
    the meta device (no memory, no weights, no download) so that a wrong name or keyword fails at start."""
    try:
        config = model_config(args)
    except (ValueError, TypeError, KeyError) as error:
        raise ValueError(f"--backbone {args.backbone} / --preset {args.preset}: {error}") from error
    checks = [("--backbone", "--encoder-kwargs", config.encoder, dict(config.encoder_kwargs))]
    if not args.no_distill:
        checks.append(("--teacher-backbone", "--teacher-kwargs", args.teacher_backbone, teacher_kwargs(args, config)))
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
