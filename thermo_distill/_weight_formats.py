"""The conversions of DINOv2/DINOv3 layouts (Meta's ``.pth``, Hugging Face) to a timm encoder's state_dict: the
format detected from the keys, each file tensor used, skipped on purpose (with the reason) or refused, the RoPE
periods compared, a position table resized. Used by :func:`thermo_distill.weights.load_encoder_weights`."""

from __future__ import annotations

import re
from collections.abc import Mapping
from pathlib import Path

import torch
from torch import Tensor, nn

from ._weight_files import WeightsError

__all__ = ["Builder", "detect", "convert", "resize_pos_embed"]

_PRETRAIN_ONLY = ("mask_token",)  # used only when masks are passed (iBOT pretraining); never in a plain forward


_HF_LAYER = re.compile(r"^(?:model\.|dinov3\.|dinov2\.)?(?:encoder\.)?layer\.(\d+)\.(.+)$")


def detect(state: Mapping[str, Tensor], own: Mapping[str, Tensor]) -> str | None:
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


class Builder:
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


def _split_qkv_bias(b: Builder, prefix_out: str, bias: Tensor, source: str, k_mask: Tensor | None) -> None:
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


def _convert_meta_dinov3(b: Builder) -> None:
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


def _convert_meta_dinov2(b: Builder) -> None:
    for key, value in b.state.items():
        if key in _PRETRAIN_ONLY:
            b.drop(key, reason="pretraining-only")
        elif key == "register_tokens":
            b.put("reg_token", value, key)
        elif key == "pos_embed":
            _put_pos_embed(b, value, key)
        else:
            b.put(key, value, key)


def _put_pos_embed(b: Builder, pos: Tensor, source: str) -> None:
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


def _convert_hf(b: Builder, v3: bool) -> None:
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
def resize_pos_embed(value: Tensor, target: Tensor, encoder: nn.Module, antialias: bool) -> Tensor:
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


def convert(builder: Builder, kind: str, encoder: nn.Module, file: Path) -> dict[str, str]:
    """Fill ``builder`` from its file state in ``kind``'s layout; returns the file tensors skipped by a check."""
    if kind == "timm":
        builder.out = dict(builder.state)
        builder.used = set(builder.state)
        return {}
    if kind == "meta-dinov3":
        _convert_meta_dinov3(builder)
        return _check_periods(builder.state, encoder, file)
    if kind == "meta-dinov2":
        _convert_meta_dinov2(builder)
    else:
        _convert_hf(builder, v3=kind == "hf-dinov3")
    return {}
