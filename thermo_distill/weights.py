"""Strict loading of DINOv2/DINOv3 encoder weights from every file a user may have, into a timm encoder.

Not imported by ``import thermo_distill`` (it is the one part of the package that reads files): use
``from thermo_distill.weights import load_encoder_weights``. It needs torch only; ``safetensors`` (which timm and
transformers install) is imported when a ``.safetensors`` file is read.

:func:`load_encoder_weights` reads a file (or a directory holding one) and converts it to the layout of the given
timm encoder. Formats (detected from the keys, after the prefixes below are stripped):

- ``timm``: a timm ``model.safetensors`` / ``pytorch_model.bin`` (hub folders) or any ``encoder.state_dict()``.
- ``meta-dinov3``: Meta's DINOv3 ``.pth`` (``storage_tokens``, ``blocks.N.attn.qkv.bias`` + ``bias_mask``,
  ``ls1.gamma``, ``rope_embed.periods``), into timm's ``vit_*_patch16_dinov3`` (``Eva``).
- ``meta-dinov2``: Meta's DINOv2 ``.pth`` (``register_tokens``, ``pos_embed`` with the class position), into timm's
  ``vit_*_patch14[_reg4]_dinov2``.
- ``hf-dinov3``: Hugging Face ``DINOv3ViTModel`` (``embeddings.patch_embeddings``, ``layer.N.attention.q_proj``,
  ``layer_scale1.lambda1``, ``mlp.up_proj``; split q/k/v fused into timm's ``qkv``).
- ``hf-dinov2``: Hugging Face ``Dinov2Model`` / ``Dinov2WithRegistersModel`` (``encoder.layer.N.attention.attention
  .query`` as saved on the hub, or the ``q_proj`` names of newer transformers).

Files: ``.safetensors`` (sharded ones through ``model.safetensors.index.json``), torch pickles (``.pth``, ``.pt``,
``.bin``, Lightning ``.ckpt``) read with ``weights_only=True``, and directories (``model.safetensors``, then
``pytorch_model.bin``, then a single ``*.pth``/``*.pt``/``*.ckpt`` inside; the file found is named in the report).
Containers: the state_dict may sit under ``state_dict`` (Lightning), ``model``, ``module``, ``model_ema``, ``teacher``
/ ``student`` keys, and its encoder under a key prefix (``model.encoder.``, ``encoder.``, ``pretrained.``,
``module.``, ``backbone.``...): detected, or given with ``prefix=``. A file holding more than one encoder
(``student.*`` and ``teacher.*``) is never read by taking the first found: ``prefix=`` or ``prefer_prefix=`` says
which, else :class:`WeightsError` names the prefixes. Keys of a ``torch.compile``-d model
(``_orig_mod.`` anywhere in the path, e.g. ``module._orig_mod.encoder.``) are read as the uncompiled model's.

Strict by default (why: a partial load trains a random encoder and still prints results): every tensor of the
encoder's ``state_dict`` must come from the file, and a tensor of the file that the conversion does not use must be
exactly zero (a k bias that Meta's ``bias_mask`` zeroes, q/v biases of an encoder built without them), be a
recomputed buffer equal to the encoder's own (``rope_embed.periods``), or be pretraining-only (``mask_token``, used
only with masked inputs); anything else is an error naming the tensor. ``strict=False`` loads what matches and
reports the rest (the CLI's ``--allow-partial-weights``). NaN or Inf in any tensor that would be loaded is always
an error naming the tensor (a diverged run's file gives non-finite features everywhere).
"""

from __future__ import annotations

import logging
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import Tensor, nn

from ._weight_files import WeightsError, read_checkpoint, safe_torch_load
from ._weight_formats import Builder, convert, detect, resize_pos_embed

__all__ = ["EncoderLoadReport", "WeightsError", "load_encoder_weights", "read_checkpoint", "safe_torch_load"]

logger = logging.getLogger(__name__)

PREFIXES = ("module.", "model.encoder.", "encoder.", "pretrained.", "backbone.", "model.", "student.", "teacher.")


@dataclass
class EncoderLoadReport:
    """What :func:`load_encoder_weights` did.

    Attributes:
        path: the file read (inside the directory when a directory was given).
        loaded: encoder tensors taken from the file; ``expected``: tensors of the encoder's ``state_dict``.
        missing_keys: encoder tensors not in the file (only with ``strict=False``).
        unexpected_keys: file tensors left unused that are not zero (only with ``strict=False``).
        format: ``timm``, ``meta-dinov3``, ``meta-dinov2``, ``hf-dinov3`` or ``hf-dinov2``.
        prefix: the key prefix stripped ('' for none); ``name``: the checkpoint's own name where it has one.
        skipped: file tensors not loaded on purpose (zero, pretraining-only, recomputed), with the reason.
        compiled: the keys held ``_orig_mod.`` components (a ``torch.compile``-d model's state_dict), removed.
        encoders: the prefixes of every encoder of the file when it holds more than one (``prefix`` is the one
            loaded); empty for a file of one encoder.
    """

    path: str
    loaded: int
    missing_keys: list[str]
    unexpected_keys: list[str]
    format: str = "timm"
    expected: int = 0
    prefix: str = ""
    name: str | None = None
    skipped: dict[str, str] = field(default_factory=dict)
    compiled: bool = False
    encoders: list[str] = field(default_factory=list)

    @property
    def partial(self) -> bool:
        return bool(self.missing_keys or self.unexpected_keys)

    def __str__(self) -> str:
        text = f"encoder weights {self.path}: {self.format}"
        if self.name:
            text += f" ({self.name})"
        if self.compiled:
            text += ", torch.compile keys (_orig_mod.)"
        if self.prefix:
            text += f", prefix {self.prefix!r}"
        if len(self.encoders) > 1:
            text += f" (the file holds {len(self.encoders)} encoders: {', '.join(map(repr, self.encoders))})"
        text += f", {self.loaded}/{self.expected} tensors loaded"
        if self.skipped:
            text += f", {len(self.skipped)} unused file tensors skipped ({_reasons(self.skipped)})"
        if self.partial:
            text += (
                f"; PARTIAL: {len(self.missing_keys)} missing {self.missing_keys[:5]}, "
                f"{len(self.unexpected_keys)} unused non-zero {self.unexpected_keys[:5]}"
            )
        return text


def _reasons(skipped: dict[str, str]) -> str:
    counts: dict[str, int] = {}
    for reason in skipped.values():
        counts[reason] = counts.get(reason, 0) + 1
    return ", ".join(f"{n} {r}" for r, n in counts.items())


# ``module._orig_mod.``, ``encoder._orig_mod.``), which no uncompiled module has.
_COMPILE_COMPONENT = re.compile(r"(?:(?<=\.)|^)_orig_mod\.")


def _without_compile_wrappers(state: Mapping[str, Tensor]) -> tuple[dict[str, Tensor], bool]:
    """The state with every ``_orig_mod.`` key component removed, and whether there was one."""
    out = {_COMPILE_COMPONENT.sub("", k): v for k, v in state.items()}
    return out, any(k != n for k, n in zip(state, out, strict=True))


def _check_finite(tensors: Mapping[str, Tensor], file: Path) -> None:
    """Refuse NaN/Inf in what would be loaded: a diverged or damaged file gives non-finite features everywhere."""
    bad = {k: int((~torch.isfinite(v)).sum()) for k, v in tensors.items() if v.is_floating_point()}
    bad = {k: n for k, n in bad.items() if n}
    if bad:
        first = next(iter(bad))
        raise WeightsError(
            f"{file}: {len(bad)} of {len(tensors)} tensors hold NaN or Inf values, e.g. {first} "
            f"({bad[first]} of {tensors[first].numel()} values) {list(bad)[1:5]}; the file was saved from a "
            "diverged run or is damaged: load another checkpoint"
        )


def _strip(state: Mapping[str, Tensor], prefix: str) -> dict[str, Tensor]:
    return {k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)}


def _encoders(state: dict[str, Tensor], own: Mapping[str, Tensor]) -> list[tuple[str, dict[str, Tensor], str]]:
    """Every encoder of the file: (prefix, its tensors, format) under each detected prefix ('' first, then
    :data:`PREFIXES` and their pairs, in that order), one entry per set of keys (a prefix whose keys overlap an
    earlier one's is the same encoder seen through a shorter or longer prefix)."""
    candidates = [""]
    for first in PREFIXES:
        candidates.append(first)
        candidates.extend(first + second for second in PREFIXES if second != first)
    found: list[tuple[str, dict[str, Tensor], str]] = []
    taken: set[str] = set()
    for candidate in candidates:
        sub = _strip(state, candidate) if candidate else state
        if not sub or (kind := detect(sub, own)) is None:
            continue
        keys = {candidate + k for k in sub}
        if keys & taken:
            continue
        found.append((candidate, sub, kind))
        taken |= keys
    return found


def _choose_prefix(
    state: dict[str, Tensor], own: Mapping[str, Tensor], prefix: str | None, path: Path, prefer: str | None
) -> tuple[dict[str, Tensor], str, str, tuple[str, ...]]:
    """(the encoder's tensors, its prefix, its format, the prefixes of every encoder of the file when it holds
    more than one)."""
    if prefix is not None:
        sub = _strip(state, prefix)
        if not sub:
            raise WeightsError(f"{path}: no key starts with prefix={prefix!r} (keys such as {list(state)[:3]})")
        found = detect(sub, own)
        if found is None:
            raise WeightsError(f"{path}: the keys under {prefix!r} are no known encoder layout ({list(sub)[:3]})")
        others = tuple(p for p, _, _ in _encoders(state, own))
        return sub, prefix, found, others if len(others) > 1 else ()
    encoders = _encoders(state, own)
    if not encoders:
        raise WeightsError(
            f"{path}: no known encoder layout (timm, Meta DINOv2/DINOv3, Hugging Face DINOv2/DINOv3ViT) under any "
            f"prefix {['', *PREFIXES]}: checkpoint keys such as {list(state)[:3]}, encoder keys such as "
            f"{list(own)[:3]}. Pass prefix= (the CLI detects only these prefixes)"
        )
    if len(encoders) == 1:
        return encoders[0][1], encoders[0][0], encoders[0][2], ()
    # More than one encoder (a distillation run's student.* and teacher.*): which one is meant is the caller's
    # to say; taking the first of a fixed list would load the other network without a word.
    names = tuple(p for p, _, _ in encoders)
    chosen = next((e for e in encoders if prefer is not None and e[0] == prefer), None)
    if chosen is None:
        raise WeightsError(
            f"{path}: the file holds {len(encoders)} encoders, under the prefixes {list(names)}: which one to load "
            "cannot be told from the file. Pass prefix= one of them (train_ms2.py: --weights-prefix / "
            "--teacher-weights-prefix)"
        )
    return chosen[1], chosen[0], chosen[2], names


def load_encoder_weights(
    encoder: nn.Module,
    path: str | Path,
    *,
    strict: bool = True,
    prefix: str | None = None,
    verbose: bool = False,
    prefer_prefix: str | None = None,
) -> EncoderLoadReport:
    """Load a local weights file (or directory) into a timm encoder, exactly; see the module docstring.

    Args:
        encoder: a timm ViT (``VisionTransformer``/``Eva``) or any module whose ``state_dict`` the file matches.
        path: a file (``.safetensors``, ``.pth``, ``.pt``, ``.bin``, ``.ckpt``) or a directory holding one.
        strict: every encoder tensor must come from the file and every unused file tensor must be exactly zero
            (else :class:`WeightsError`); ``False`` loads what matches and reports the rest in the result.
        prefix: the key prefix of the encoder in a training checkpoint (default: detected). A file that holds
            more than one encoder (``student.*`` and ``teacher.*`` of a distillation run) needs it, or
            ``prefer_prefix``: it is never guessed (:class:`WeightsError` naming the prefixes found).
        verbose: print the report line (the CLI does).
        prefer_prefix: without ``prefix``, the encoder to take when the file holds more than one and one of them
            sits under this prefix (e.g. ``"teacher."`` for a teacher's weights); a file of one encoder loads it
            whatever its prefix. The report's ``encoders`` lists them all, and its line says which was taken.

    Returns:
        :class:`EncoderLoadReport` (``str()`` of it is the one-line summary).

    Example:
        >>> import tempfile, os, timm
        >>> enc = timm.create_model("vit_small_patch16_dinov3", embed_dim=32, depth=2, num_heads=2, num_classes=0)
        >>> path = os.path.join(tempfile.mkdtemp(), "run.pt")
        >>> torch.save({"state_dict": {"model.encoder." + k: v for k, v in enc.state_dict().items()}}, path)
        >>> report = load_encoder_weights(enc, path)
        >>> report.format, report.prefix, report.loaded == report.expected
        ('timm', 'model.encoder.', True)
    """
    state, file, name = read_checkpoint(path)
    state, compiled = _without_compile_wrappers(state)
    if prefix is not None:
        prefix = _COMPILE_COMPONENT.sub("", prefix)
    own = encoder.state_dict()
    sub, used_prefix, kind, encoders = _choose_prefix(state, own, prefix, file, prefer_prefix)
    builder = Builder(sub, own, bool(getattr(encoder, "no_embed_class", False)))
    skipped = convert(builder, kind, encoder, file)
    if builder.pending_cls_pos is not None and "cls_token" in builder.out:
        builder.out["cls_token"] = builder.out["cls_token"] + builder.pending_cls_pos
    skipped.update(builder.skipped)

    converted = builder.out
    unknown = sorted(k.split(".", 1)[1] for k in converted if k.startswith("__unknown__."))
    converted = {k: v for k, v in converted.items() if not k.startswith("__unknown__.")}
    unused = sorted(set(sub) - builder.used) + unknown if kind != "timm" else []
    unexpected = sorted(set(converted) - set(own))
    if kind == "timm":  # tensors of another model in a timm-layout file: only zero ones may go unused
        nonzero = [k for k in unexpected if sub[k].numel() and bool((sub[k] != 0).any())]
        skipped.update({k: "zero" for k in unexpected if k not in nonzero})
        unexpected = nonzero
    else:
        unexpected = unexpected + unused
    unexpected += builder.nonzero
    for key in list(converted):
        if key in own and converted[key].shape != own[key].shape:
            if key == "pos_embed" and converted[key].ndim == 3 and converted[key].shape[-1] == own[key].shape[-1]:
                registers = any(k.endswith("register_tokens") for k in sub)
                converted[key] = resize_pos_embed(converted[key], own[key], encoder, antialias=registers)
                continue
            raise WeightsError(
                f"{file}: tensor {key} has shape {tuple(converted[key].shape)} in the file ({kind}) but "
                f"{tuple(own[key].shape)} in the encoder {type(encoder).__name__}: another model size; pick the "
                "matching --backbone / encoder kwargs"
            )
    loadable = {k: v for k, v in converted.items() if k in own}
    missing = sorted(set(own) - set(loadable))
    report = EncoderLoadReport(
        path=str(file),
        loaded=len(loadable),
        missing_keys=missing,
        unexpected_keys=sorted(set(unexpected)),
        format=kind,
        expected=len(own),
        prefix=used_prefix,
        name=name,
        skipped=skipped,
        compiled=compiled,
        encoders=list(encoders),
    )
    if strict and report.partial:
        raise WeightsError(
            f"{file}: {kind} weights do not fit the encoder {type(encoder).__name__} exactly: "
            f"{len(missing)} encoder tensors are not in the file {missing[:6]}, {len(report.unexpected_keys)} file "
            f"tensors would be dropped and are not zero {report.unexpected_keys[:6]} ({len(loadable)}/{len(own)} "
            "would load). Pick the encoder that matches the file (--backbone / encoder kwargs, e.g. a *_qkvb "
            "variant for q/v biases), or pass strict=False (--allow-partial-weights) to train from a partial load"
        )
    if not loadable:
        raise WeightsError(f"{file}: no tensor of the file fits the encoder {type(encoder).__name__}")
    _check_finite(loadable, file)
    encoder.load_state_dict(loadable, strict=False)
    if verbose:
        print(report, flush=True)
    logger.info("%s", report)
    return report
