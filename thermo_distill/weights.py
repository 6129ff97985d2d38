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
``module.``, ``backbone.``...): detected, or given with ``prefix=``. Keys of a ``torch.compile``-d model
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

import json
import logging
import pickle
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

__all__ = ["EncoderLoadReport", "WeightsError", "load_encoder_weights", "read_checkpoint", "safe_torch_load"]

logger = logging.getLogger(__name__)

PREFIXES = ("module.", "model.encoder.", "encoder.", "pretrained.", "backbone.", "model.", "student.", "teacher.")
_CONTAINERS = ("state_dict", "model", "module", "model_ema", "teacher", "student", "model_state_dict")
_DIR_FILES = ("model.safetensors", "model.safetensors.index.json", "pytorch_model.bin", "pytorch_model.bin.index.json")
_PRETRAIN_ONLY = ("mask_token",)  # used only when masks are passed (iBOT pretraining); never in a plain forward


class WeightsError(ValueError):
    """A weights file that cannot be loaded exactly: the message names the file, the tensors and what to do."""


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


# ======================================================================================================================
# reading files
# ======================================================================================================================
def _find_in_directory(folder: Path) -> Path:
    for name in _DIR_FILES:
        if (folder / name).is_file():
            return folder / name
    found = sorted(p for ext in ("*.safetensors", "*.pth", "*.pt", "*.ckpt", "*.bin") for p in folder.glob(ext))
    if len(found) == 1:
        return found[0]
    if not found:
        raise FileNotFoundError(
            f"{folder} is a directory without a weights file: expected {' or '.join(_DIR_FILES[::2])} (a Hugging "
            "Face save_pretrained / timm hub folder) or one .safetensors/.pth/.pt/.ckpt/.bin file"
        )
    raise WeightsError(f"{folder} holds {len(found)} weights files {[p.name for p in found]}; pass the one to load")


def _looks_like_text(path: Path) -> bool:
    head = path.read_bytes()[:512] if path.stat().st_size < 1 << 20 else path.open("rb").read(512)
    if not head or head[:2] == b"PK" or head[:1] == b"\x80":
        return False
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError:
        return False
    return all(c.isprintable() or c in "\n\r\t" for c in text)


def _load_safetensors(path: Path) -> dict[str, Tensor]:
    try:
        from safetensors.torch import load_file
    except ImportError as err:  # pragma: no cover - safetensors comes with timm
        raise ImportError(f"reading {path} needs safetensors: pip install safetensors") from err
    try:
        return load_file(str(path), device="cpu")
    except Exception as err:  # noqa: BLE001 - safetensors raises its own error types on a damaged/other file
        raise WeightsError(f"{path} is not a readable safetensors file ({type(err).__name__}: {err})") from None


def _is_refusal(error: Exception) -> bool:
    """Whether ``torch.load(weights_only=True)`` refused a readable file for holding Python objects (an
    "Unsupported global"), as opposed to failing on a damaged one ("Unsupported operand", "invalid load key")."""
    return "GLOBAL" in str(error) or "Unsupported global" in str(error)


def safe_torch_load(path: str | Path, what: str = "weights file") -> Any:
    """``torch.load(path, map_location="cpu", weights_only=True)`` with errors that say what is wrong: a text file,
    a damaged file (truncated, edited, another format), or a readable file that holds Python objects besides
    tensors (the one case where ``weights_only=False`` is a way out, for a trusted file).

    Raises:
        WeightsError: the file cannot be read safely; the message names the file and the reason.

    Example:
        >>> import tempfile, os
        >>> path = os.path.join(tempfile.mkdtemp(), "broken.pt")
        >>> with open(path, "wb") as f:
        ...     _ = f.write(bytes([0x80, 0x02]) + b" not a checkpoint")
        >>> safe_torch_load(path)
        Traceback (most recent call last):
        ...
        thermo_distill.weights.WeightsError: ...broken.pt is damaged or not a weights file ...
    """
    path = Path(path)
    if _looks_like_text(path):
        start = path.read_bytes()[:40].decode("utf-8", "replace")
        raise WeightsError(
            f"{path} is not a {what}: it is text (starts {start!r}); pass the .safetensors/.pth/.pt/.bin/.ckpt "
            "file (or the folder holding it)"
        )
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        lines = str(err).strip().splitlines() or [""]
        if not _is_refusal(err):
            detail = next((line.strip() for line in lines if "Unsupported" in line or "load key" in line), lines[-1])
            raise WeightsError(
                f"{path} is damaged or not a {what} (its pickle data cannot be read: {detail.strip()}); the file "
                "was cut short, edited or is another format: copy or save it again"
            ) from None
        detail = next((line for line in lines if "GLOBAL" in line or "Unsupported global" in line), lines[0])
        raise WeightsError(
            f"{path} cannot be read safely (torch.load weights_only=True refused it: {detail.strip()}). It holds "
            "Python objects besides tensors (e.g. a Lightning checkpoint with an argparse Namespace in its "
            "hyper-parameters). If you trust the file, extract its tensors once and pass that file instead: "
            f"python -c \"import torch; c = torch.load('{path}', weights_only=False); "
            "torch.save(c.get('state_dict', c), 'weights.pt')\""
        ) from None
    except Exception as err:  # noqa: BLE001 - torch raises RuntimeError/EOFError/UnicodeDecodeError... on damage
        raise WeightsError(
            f"{path} is damaged or not a {what} ({type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''})"
        ) from None


def _load_index(path: Path) -> dict[str, Tensor]:
    index = json.loads(path.read_text())
    shards = sorted(set(index.get("weight_map", {}).values()))
    if not shards:
        raise WeightsError(f"{path}: a sharded-checkpoint index without a weight_map")
    state: dict[str, Tensor] = {}
    for shard in shards:
        file = path.parent / shard
        state.update(_load_safetensors(file) if shard.endswith(".safetensors") else safe_torch_load(file))
    return state


def _checkpoint_name(path: Path, raw: Any) -> str | None:
    """The checkpoint's own name: a config.json beside it (HF ``_name_or_path``/architectures, timm
    ``architecture`` + tag) or a name stored in the checkpoint."""
    config = path.parent / "config.json"
    if config.is_file():
        try:
            data = json.loads(config.read_text())
        except (OSError, ValueError):
            data = {}
        if isinstance(data, dict):
            if data.get("_name_or_path"):
                return str(data["_name_or_path"])
            if data.get("architecture"):
                tag = (data.get("pretrained_cfg") or {}).get("tag")
                return f"{data['architecture']}.{tag}" if tag else str(data["architecture"])
            if data.get("architectures"):
                return f"{data['architectures'][0]} ({data.get('model_type', '?')})"
    if isinstance(raw, Mapping):
        for key in ("name", "arch", "model_name", "architecture"):
            if isinstance(raw.get(key), str):
                return raw[key]
    return None


def read_checkpoint(path: str | Path) -> tuple[dict[str, Tensor], Path, str | None]:
    """The tensors of a weights file (or of the file inside a directory), the file read and its name.

    Raises:
        FileNotFoundError: no such file, or a directory without a weights file.
        WeightsError: a text file, an unreadable pickle (with how to proceed), no name -> tensor mapping inside.
    """
    path = Path(path)
    if path.is_dir():
        path = _find_in_directory(path)
    elif not path.is_file():
        raise FileNotFoundError(f"encoder weights file not found: {path}")
    if path.name.endswith(".index.json"):
        raw: Any = _load_index(path)
    elif path.suffix == ".safetensors":
        raw = _load_safetensors(path)
    else:
        raw = safe_torch_load(path)
    name = _checkpoint_name(path, raw)
    state = raw
    for _ in range(3):  # containers nest (a Lightning ckpt of a model holding {"model": ...})
        if not isinstance(state, Mapping):
            break
        inner = next((state[k] for k in _CONTAINERS if isinstance(state.get(k), Mapping)), None)
        if inner is None or _all_tensors(state):
            break
        state = inner
    if not isinstance(state, Mapping) or not state:
        raise WeightsError(f"{path}: expected a state_dict (name -> tensor), got {type(state).__name__}")
    tensors = {k: v for k, v in state.items() if isinstance(v, Tensor)}
    if not tensors:
        raise WeightsError(f"{path}: no tensor inside (keys such as {list(state)[:5]})")
    return tensors, path, name


def _all_tensors(state: Mapping) -> bool:
    return all(isinstance(v, Tensor) for v in state.values())


# ======================================================================================================================
# conversions: each returns (timm state, {file key: reason} of file tensors used or skipped on purpose)
# ======================================================================================================================
_HF_LAYER = re.compile(r"^(?:model\.|dinov3\.|dinov2\.)?(?:encoder\.)?layer\.(\d+)\.(.+)$")


def _detect(state: Mapping[str, Tensor], own: Mapping[str, Tensor]) -> str | None:
    keys = set(state)
    if any(re.sub(r"^(model|dinov3|dinov2)\.", "", k) == "embeddings.patch_embeddings.weight" for k in keys):
        return "hf-dinov3"
    if any(k.endswith("embeddings.patch_embeddings.projection.weight") for k in keys):
        return "hf-dinov2"
    if "storage_tokens" in keys and "blocks.0.attn.qkv.weight" in keys:
        return "meta-dinov3"
    if {"blocks.0.attn.qkv.weight", "pos_embed"} <= keys and ("register_tokens" in keys or "mask_token" in keys):
        return "meta-dinov2"
    if keys & set(own) and len(keys & set(own)) >= max(1, len(own) // 2):
        return "timm"
    return None


class _Builder:
    """Collects the converted tensors and the file tensors used, skipped (with a reason) or refused."""

    def __init__(self, state: Mapping[str, Tensor], own: Mapping[str, Tensor], no_embed_class: bool) -> None:
        self.state, self.own, self.no_embed_class = state, own, no_embed_class
        self.pending_cls_pos: Tensor | None = None
        self.out: dict[str, Tensor] = {}
        self.used: set[str] = set()
        self.skipped: dict[str, str] = {}
        self.nonzero: list[str] = []

    def put(self, target: str, value: Tensor, *sources: str) -> None:
        self.out[target] = value
        self.used.update(sources)

    def drop(self, key: str, value: Tensor | None = None, reason: str = "zero") -> None:
        """A file tensor (or a part of one) the encoder has no place for: allowed only when exactly zero."""
        value = self.state[key] if value is None else value
        if reason == "zero" and value.numel() and bool((value != 0).any()):
            self.nonzero.append(key)
        else:
            self.skipped[key] = reason
        self.used.add(key)


def _split_qkv_bias(b: _Builder, prefix_out: str, bias: Tensor, source: str, k_mask: Tensor | None) -> None:
    """A fused (3C,) q/k/v bias into timm's q_bias/v_bias (Eva dinov3 keeps k at zero) or a fused qkv.bias."""
    if prefix_out + "attn.qkv.bias" in b.own:
        b.put(prefix_out + "attn.qkv.bias", bias, source)
        return
    q, k, v = bias.chunk(3)
    if k_mask is None or bool((k_mask != 0).any()):
        b.drop(source, k, "zero")  # timm's Eva has no k bias: a non-zero one would change the features
    else:
        b.skipped[source + "[k]"] = "masked by bias_mask"
    for part, value in (("q_bias", q), ("v_bias", v)):
        if prefix_out + "attn." + part in b.own:
            b.put(prefix_out + "attn." + part, value, source)
        else:
            b.drop(source, value, "zero")  # the encoder has no q/v bias: only a zero bias is exact


def _convert_meta_dinov3(b: _Builder) -> None:
    for key, value in b.state.items():
        if key in _PRETRAIN_ONLY:
            b.drop(key, reason="pretraining-only")
        elif key.endswith("bias_mask"):
            b.used.add(key)  # read with its qkv.bias below
        elif key == "rope_embed.periods" or key.endswith(".periods"):
            b.used.add(key)  # compared with the encoder's own periods in _check_periods
        elif key.endswith("attn.qkv.bias"):
            mask = b.state.get(key + "_mask")
            k_mask = None if mask is None else mask.chunk(3)[1]
            _split_qkv_bias(b, key[: -len("attn.qkv.bias")], value, key, k_mask)
        else:
            target = key.replace("storage_tokens", "reg_token").replace("ls1.gamma", "gamma_1")
            target = target.replace("ls2.gamma", "gamma_2")
            b.put(target, value, key)


def _convert_meta_dinov2(b: _Builder) -> None:
    for key, value in b.state.items():
        if key in _PRETRAIN_ONLY:
            b.drop(key, reason="pretraining-only")
        elif key == "register_tokens":
            b.put("reg_token", value, key)
        elif key == "pos_embed":
            _put_pos_embed(b, value, key)
        else:
            b.put(key, value, key)


def _put_pos_embed(b: _Builder, pos: Tensor, source: str) -> None:
    """A (1, 1 + N, C) position table with the class position into timm's: kept as is, or (``no_embed_class``
    models, e.g. ``*_reg4_dinov2``) the class position folded into ``cls_token`` (the same sum happens in the
    forward) and the patch part kept."""
    if "pos_embed" not in b.own:
        b.drop(source, pos, "zero")
        return
    if b.no_embed_class:
        b.put("pos_embed", pos[:, 1:], source)
        b.pending_cls_pos = pos[:, :1]
    else:
        b.put("pos_embed", pos, source)


def _convert_hf(b: _Builder, v3: bool) -> None:
    fused = {}  # layer -> {"q": w, "k": w, "v": w, "qb":..., ...}
    for key, value in b.state.items():
        plain = re.sub(r"^(model|dinov3|dinov2)\.", "", key)
        match = _HF_LAYER.match(key)
        if match is None:
            if plain.endswith("mask_token"):
                b.drop(key, reason="pretraining-only")
            elif plain == "embeddings.cls_token":
                b.put("cls_token", value, key)
            elif plain == "embeddings.register_tokens":
                if value.shape[1] == 0 and "reg_token" not in b.own:
                    b.used.add(key)
                else:
                    b.put("reg_token", value, key)
            elif plain in ("embeddings.patch_embeddings.weight", "embeddings.patch_embeddings.projection.weight"):
                b.put("patch_embed.proj.weight", value, key)
            elif plain in ("embeddings.patch_embeddings.bias", "embeddings.patch_embeddings.projection.bias"):
                b.put("patch_embed.proj.bias", value, key)
            elif plain == "embeddings.position_embeddings":
                _put_pos_embed(b, value, key)
            elif plain.startswith(("norm.", "layernorm.")):
                b.put("norm." + plain.split(".", 1)[1], value, key)
            else:
                b.out.setdefault("__unknown__." + key, value)
            continue
        layer, rest = int(match.group(1)), match.group(2)
        out = f"blocks.{layer}."
        names = {
            "attention.q_proj": "q", "attention.attention.query": "q",
            "attention.k_proj": "k", "attention.attention.key": "k",
            "attention.v_proj": "v", "attention.attention.value": "v",
        }  # fmt: skip
        module, _, kind = rest.rpartition(".")
        if module in names:
            fused.setdefault(layer, {})[names[module] + kind[0]] = (value, key)  # "qw", "qb", ...
            continue
        if module in ("attention.o_proj", "attention.output.dense"):
            target = out + "attn.proj." + kind
        elif module in ("layer_scale1", "layer_scale2"):
            index = module[-1]
            target = out + (f"gamma_{index}" if v3 else f"ls{index}.gamma")
        elif module in ("norm1", "norm2"):
            target = out + rest
        elif module == "mlp.up_proj":
            target = out + ("mlp.fc1_x." if out + "mlp.fc1_x.weight" in b.own else "mlp.fc1.") + kind
        elif module == "mlp.gate_proj":
            target = out + "mlp.fc1_g." + kind
        elif module in ("mlp.down_proj", "mlp.fc2"):
            target = out + "mlp.fc2." + kind
        elif module == "mlp.fc1":
            target = out + "mlp.fc1." + kind
        else:
            b.out.setdefault("__unknown__." + key, value)
            continue
        b.put(target, value, key)
    for layer, parts in fused.items():
        out = f"blocks.{layer}.attn."
        weights = [parts.get(p + "w") for p in "qkv"]
        if any(w is None for w in weights):
            continue  # reported as missing qkv.weight
        if out + "qkv.weight" in b.own:
            b.put(out + "qkv.weight", torch.cat([w[0] for w in weights]), *(w[1] for w in weights))
        else:
            for p, w in zip("qkv", weights, strict=True):
                b.put(out + f"{p}_proj.weight", w[0], w[1])
        biases = {p: parts.get(p + "b") for p in "qkv"}
        if out + "qkv.bias" in b.own:
            zeros = torch.zeros_like(weights[0][0][:, 0])
            b.put(out + "qkv.bias", torch.cat([biases[p][0] if biases[p] else zeros for p in "qkv"]),
                  *(biases[p][1] for p in "qkv" if biases[p]))  # fmt: skip
            continue
        for p in "qkv":
            if biases[p] is None:
                continue
            value, source = biases[p]
            if out + f"{p}_bias" in b.own and isinstance(b.own[out + f"{p}_bias"], Tensor):
                b.put(out + f"{p}_bias", value, source)
            else:
                b.drop(source, value, "zero")


def _check_periods(state: Mapping[str, Tensor], encoder: nn.Module, path: Path) -> dict[str, str]:
    """Stored RoPE periods are recomputed by timm: equal ones are skipped, different ones are an error."""
    skipped = {}
    for key, value in state.items():
        if not key.endswith("periods"):
            continue
        rope = getattr(encoder, "rope", None)
        own = getattr(rope, "periods", None)
        if not isinstance(own, Tensor) or own.shape != value.shape:
            raise WeightsError(
                f"{path}: the file stores RoPE periods {key} {tuple(value.shape)} but the encoder "
                f"{type(encoder).__name__} computes {None if own is None else tuple(own.shape)}: another RoPE "
                "configuration (pick the matching --backbone / encoder kwargs)"
            )
        if not torch.allclose(own.double(), value.double(), rtol=1e-6, atol=0):
            raise WeightsError(
                f"{path}: the file's RoPE periods {key} differ from those the encoder computes (max relative "
                f"difference {((own.double() - value.double()).abs() / value.double().abs()).max():.2e}): another "
                "RoPE temperature or min/max period; build the encoder with the file's settings"
            )
        skipped[key] = "RoPE periods equal to the encoder's"
    return skipped


# ======================================================================================================================
def _resize_pos_embed(value: Tensor, target: Tensor, encoder: nn.Module, antialias: bool) -> Tensor:
    """A stored (1, [prefix +] h*w, C) position table resized to the encoder's grid once, at load time, the way
    the source model resizes it in its forward: bicubic, ``align_corners=False``, antialiased for the models with
    registers only (transformers' ``Dinov2WithRegistersModel``, Meta's ``*_reg`` models), not for ``Dinov2Model``.
    The antialiased bicubic kernel differs, so this choice decides whether the encoder built for an image size
    gives the source model's features at that size."""
    prefix = 0 if getattr(encoder, "no_embed_class", False) else int(getattr(encoder, "num_prefix_tokens", 1))
    grid = getattr(getattr(encoder, "patch_embed", None), "grid_size", None)
    if grid is None:
        raise WeightsError("cannot resize pos_embed: the encoder has no patch_embed.grid_size")
    head, table = value[:, :prefix], value[:, prefix:]
    side = int(round(table.shape[1] ** 0.5))
    if side * side != table.shape[1]:
        raise WeightsError(f"cannot resize a position table of {table.shape[1]} positions (not a square grid)")
    table = table.float().reshape(1, side, side, -1).permute(0, 3, 1, 2)
    table = torch.nn.functional.interpolate(
        table, size=tuple(grid), mode="bicubic", align_corners=False, antialias=antialias
    )
    table = table.permute(0, 2, 3, 1).reshape(1, -1, value.shape[-1])
    return torch.cat([head, table.to(value.dtype)], dim=1).to(target.dtype)


# torch.compile wraps a module as ``_orig_mod``: its state_dict keys hold that path component (``_orig_mod.blocks.0``,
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


def _choose_prefix(
    state: dict[str, Tensor], own: Mapping[str, Tensor], prefix: str | None, path: Path
) -> tuple[dict[str, Tensor], str, str]:
    if prefix is not None:
        sub = _strip(state, prefix)
        if not sub:
            raise WeightsError(f"{path}: no key starts with prefix={prefix!r} (keys such as {list(state)[:3]})")
        found = _detect(sub, own)
        if found is None:
            raise WeightsError(f"{path}: the keys under {prefix!r} are no known encoder layout ({list(sub)[:3]})")
        return sub, prefix, found
    candidates = [""]
    for first in PREFIXES:
        candidates.append(first)
        candidates.extend(first + second for second in PREFIXES if second != first)
    for candidate in candidates:
        sub = _strip(state, candidate) if candidate else state
        if sub and (found := _detect(sub, own)) is not None:
            return sub, candidate, found
    raise WeightsError(
        f"{path}: no known encoder layout (timm, Meta DINOv2/DINOv3, Hugging Face DINOv2/DINOv3ViT) under any "
        f"prefix {['', *PREFIXES]}: checkpoint keys such as {list(state)[:3]}, encoder keys such as {list(own)[:3]}. "
        "Pass prefix= (the CLI detects only these prefixes)"
    )


def load_encoder_weights(
    encoder: nn.Module, path: str | Path, *, strict: bool = True, prefix: str | None = None, verbose: bool = False
) -> EncoderLoadReport:
    """Load a local weights file (or directory) into a timm encoder, exactly; see the module docstring.

    Args:
        encoder: a timm ViT (``VisionTransformer``/``Eva``) or any module whose ``state_dict`` the file matches.
        path: a file (``.safetensors``, ``.pth``, ``.pt``, ``.bin``, ``.ckpt``) or a directory holding one.
        strict: every encoder tensor must come from the file and every unused file tensor must be exactly zero
            (else :class:`WeightsError`); ``False`` loads what matches and reports the rest in the result.
        prefix: the key prefix of the encoder in a training checkpoint (default: detected).
        verbose: print the report line (the CLI does).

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
    sub, used_prefix, kind = _choose_prefix(state, own, prefix, file)
    builder = _Builder(sub, own, bool(getattr(encoder, "no_embed_class", False)))
    skipped: dict[str, str] = {}
    if kind == "timm":
        builder.out = dict(sub)
        builder.used = set(sub)
    elif kind == "meta-dinov3":
        _convert_meta_dinov3(builder)
        skipped.update(_check_periods(sub, encoder, file))
    elif kind == "meta-dinov2":
        _convert_meta_dinov2(builder)
    else:
        _convert_hf(builder, v3=kind == "hf-dinov3")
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
                converted[key] = _resize_pos_embed(converted[key], own[key], encoder, antialias=registers)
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
