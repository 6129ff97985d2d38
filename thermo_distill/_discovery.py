"""What an encoder looks like to a tap, as one declared value: :class:`EncoderLayout`, and the discovery that fills
in what a declaration leaves open.

A layout says where the blocks are (and which rule found them), each block's output width and where it was read,
the class/register tokens in front of the patch tokens, the patch size, the stride of blocks whose grid is not the
patch grid, the channel order of 4-D outputs, where the image enters (for the grid) and the final norm. Discovery
reads each from the model (the rules below); a field given in the declaration is taken as it is, so a user whose
encoder the rules cannot read declares what they know and discovery finds the rest. The layout is plain data: it
prints in one line (``str``), its ``repr`` can be written back as code, and it can be passed again
(``FeatureTap(model, encoder_layout=...)``, ``HierarchicalSupervision(..., student_options={"encoder_layout": ...})``).

The rules (timm's ``FeatureInfo`` idea: a model declares its stages; here the declaration is read off the model):

- *blocks*: ``blocks=``; else hierarchical Hugging Face models (a ``config`` with a ``depths`` list: Swin, Swinv2,
  PvtV2, Hiera): the first ``nn.ModuleList`` of ``len(depths)`` stages, and of a stage that merges patches at its end
  (a ``downsample`` after its ``blocks``: HF Swin/Swinv2, whose stage output is the merged grid) its last block,
  which returns the stage's own features; else Hugging Face ViTs (a ``config`` with ``num_hidden_layers``): the
  first ``nn.ModuleList`` of that length, as its path differs across models and transformers versions; else the
  ``blocks`` container (timm ``VisionTransformer``/``Eva``, facebookresearch/dinov3 ``DinoVisionTransformer``), of
  which a model whose ``feature_info`` names some blocks at several reductions (timm Hiera) takes those stage ends,
  and a container of block lists (timm Twins: lists that are never called) the last block of each list; else the
  ``layers``/``stages`` of a hierarchical encoder (timm Swin, MSCRF's Swin, ConvNeXt). A block must be a module
  that runs (an ``nn.ModuleList`` has no forward, so a hook on it never fires): one that cannot is refused.
- *prefix tokens*: timm ``num_prefix_tokens``, dinov3 ``1 + n_storage_tokens``, HF ``1 + config.num_register_tokens``
  (none for hierarchical HF models).
- *patch size*: ``patch_embed.patch_size``, ``patch_size``, ``patch_stride`` (Hiera: a 7x7 kernel at stride 4),
  ``config.patch_stride``, ``config.patch_size``.
- *widths*: timm ``feature_info``; a per-stage list (``num_features``, ``embed_dims``, ``dims``,
  ``config.hidden_sizes``...); for hierarchical HF models without one, ``config.embed_dim`` times
  ``config.embed_dim_multiplier`` (2 by default: Swin's doubling) per stage; a stage's own
  ``out_dim``/``out_channels``/``dim``; the model's ``embed_dim``/``num_features``/``config.hidden_size`` for the
  blocks of a ViT.
- *channel order* of 4-D block outputs: the model's ``output_fmt`` (timm Swin: NHWC), else read from each output.
- *token order* of token outputs: ``"raster"`` (row by row, what a reshape reads), or ``"mask-unit"`` for a model
  with a ``reroll`` (timm Hiera, on the model; HF Hiera, on its ``encoder``): its blocks hold the tokens unrolled
  into mask units, and only the model's own reroll (``forward_intermediates``, ``reshaped_hidden_states``) puts
  them back in place, so such tokens are refused (the message names the explicit path), never reshaped.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from torch import nn

from ._checks import int_pair, positive_int

__all__ = ["EncoderLayout", "declare", "discover", "find_blocks", "option_hint", "Hint"]

Hint = Callable[[str], str]

LAYOUTS = ("NCHW", "NHWC")
TOKEN_ORDERS = ("raster", "mask-unit")
# Attributes that hierarchical encoders from other code use for their per-stage widths (a list, one per stage):
# Swin-Transformer-Object-Detection / MSCRF `num_features`, PVT / SegFormer `embed_dims`, ConvNeXt `dims`.
_STAGE_WIDTH_LISTS = ("num_features", "embed_dims", "dims", "hidden_sizes", "out_channels", "channels")
# Attributes of one stage module that give its output width (timm stages: `out_dim`; conv stages: `out_channels`).
_STAGE_WIDTH_ATTRS = ("out_dim", "out_channels", "dim", "embed_dim", "num_features")
MODEL_WIDTH = "the model's embed_dim/num_features/config.hidden_size"


def option_hint(options_name: str | None) -> Hint:
    """How an error message names an option: ``blocks=`` for a tap built directly, ``student_options={"blocks":
    ...}`` when the wrapper built it from that dict, so that every hint names an argument the caller can write."""
    if options_name is None:
        return lambda name: f"{name}="
    return lambda name: f'{options_name}={{"{name}": ...}}'


@dataclass(frozen=True)
class EncoderLayout:
    """What an encoder looks like to the taps; ``None`` fields of a declaration are discovered.

    Attributes:
        blocks: where the blocks are: the path of their container (``"blocks"``, ``"encoder.layer"``; ``""`` is the
            model itself) or one path per block, in execution order.
        kind: which rule found the blocks (``timm``, ``dinov3``, ``huggingface``, ``blocks``, ``hierarchical``, or
            ``explicit`` for declared blocks); ``hierarchical`` and ``explicit`` blocks may have grids of their own.
        widths: each block's output channels (None where nothing says); ``width_sources``: where each was read.
        width: the model's own width (``embed_dim``...), None for hierarchical encoders.
        prefix_tokens: class and register tokens in front of the patch tokens (None: unknown, the count beyond the
            patch grid).
        patch_size: ``(h, w)``, or None when unknown.
        strides: the ``(h, w)`` stride of each block's token grid, for blocks whose grid is not the patch grid.
        layout: channel order of 4-D block outputs, ``"NCHW"`` or ``"NHWC"``; None: read from each output.
        input_module: the path of the module whose input is the image (the patch embedding; ``""``: the model).
        norm: the path of the final norm (for ``norm=True``), or None.
        token_order: the order of the tokens in token outputs: ``"raster"`` (row by row on the grid) or
            ``"mask-unit"`` (Hiera's unrolled order: refused, as no reshape puts them in place).

    Example:
        >>> import timm
        >>> vit = timm.create_model("vit_small_patch16_dinov3", pretrained=False, depth=2, embed_dim=32, num_heads=2)
        >>> layout = discover(vit)[0]
        >>> print(layout)  # doctest: +ELLIPSIS
        timm encoder: 2 blocks at 'blocks', widths 32 (feature_info), 5 prefix tokens, patch 16x16, image at ...
        >>> layout.widths, layout.prefix_tokens, layout.patch_size
        ((32, 32), 5, (16, 16))
        >>> discover(vit, EncoderLayout(prefix_tokens=1))[0].prefix_tokens  # declared: taken as it is
        1
    """

    blocks: str | tuple[str, ...] | None = None
    kind: str | None = None
    widths: tuple[int | None, ...] | None = None
    width_sources: tuple[str | None, ...] | None = None
    width: int | None = None
    prefix_tokens: int | None = None
    patch_size: tuple[int, int] | None = None
    strides: tuple[tuple[int, int], ...] | None = None
    layout: str | None = None
    input_module: str | None = None
    norm: str | None = None
    token_order: str | None = None

    def __str__(self) -> str:
        depth = len(self.widths) if self.widths is not None else "?"
        where = repr(self.blocks) if isinstance(self.blocks, str) else _describe_paths(self.blocks)
        parts = [f"{self.kind} encoder: {depth} blocks at {where}", f"widths {_describe_widths(self)}"]
        if self.prefix_tokens is not None:
            parts.append(f"{self.prefix_tokens} prefix tokens")
        if self.patch_size is not None:
            parts.append(f"patch {self.patch_size[0]}x{self.patch_size[1]}")
        if self.strides is not None:
            parts.append("strides " + ", ".join(f"{h}x{w}" if h != w else str(h) for h, w in self.strides))
        if self.layout is not None:
            parts.append(f"4-D outputs {self.layout}")
        parts.append(f"image at {self.input_module!r}" if self.input_module else "image at the model's input")
        if self.norm is not None:
            parts.append(f"norm {self.norm!r}")
        if self.token_order not in (None, "raster"):
            parts.append(f"tokens in {self.token_order} order")
        return ", ".join(parts)


def _describe_paths(paths: Any) -> str:
    if not isinstance(paths, tuple) or not paths:
        return "declared paths"
    shown = [repr(p) for p in paths] if len(paths) <= 2 else [repr(paths[0]), "...", repr(paths[-1])]
    return ", ".join(shown)


def _describe_widths(layout: EncoderLayout) -> str:
    widths, sources = layout.widths or (), layout.width_sources or ()
    if widths and len(set(widths)) == 1 and len(set(sources)) == 1:
        return f"{widths[0]} ({sources[0]})" if sources[0] else str(widths[0])
    return "(" + ", ".join(str(w) if w is not None else "?" for w in widths) + ")"


def _hf_config(model: nn.Module) -> Any | None:
    config = getattr(model, "config", None)
    return config if isinstance(getattr(config, "num_hidden_layers", None), int) else None


def _hf_stage_config(model: nn.Module) -> Any | None:
    """The config of a hierarchical Hugging Face model (a ``depths`` list: Swin, Swinv2, PvtV2, Hiera), or None."""
    config = getattr(model, "config", None)
    depths = getattr(config, "depths", None)
    if isinstance(depths, (list, tuple)) and depths and all(map(positive_int, depths)):
        return config
    return None


def _path_of(model: nn.Module, module: nn.Module) -> str | None:
    return next((name for name, m in model.named_modules(remove_duplicate=False) if m is module), None)


def _declared_blocks(model: nn.Module, blocks: Any) -> list[nn.Module]:
    if isinstance(blocks, str):
        try:
            blocks = model.get_submodule(blocks)
        except AttributeError as error:
            raise ValueError(f"blocks={blocks!r} is not a submodule path of {type(model).__name__}") from error
    elif isinstance(blocks, tuple) and blocks and all(isinstance(b, str) for b in blocks):  # one path per block
        try:
            blocks = [model.get_submodule(path) for path in blocks]
        except AttributeError as error:
            raise ValueError(f"blocks={blocks!r}: {error}") from error
    if isinstance(blocks, nn.Module) and not isinstance(blocks, (nn.ModuleList, nn.Sequential)):
        raise TypeError(
            f"blocks must be an nn.ModuleList/nn.Sequential, a list of modules or a path, got {type(blocks).__name__}"
        )
    found = list(blocks)
    if not found or not all(isinstance(b, nn.Module) for b in found):
        raise TypeError("blocks must be a non-empty sequence of nn.Module")
    return found


def _runs(module: nn.Module) -> bool:
    """Whether calling ``module`` runs code of its own (``nn.ModuleList``/``ModuleDict`` have no forward)."""
    return type(module).forward is not nn.Module.forward


def _check_blocks_run(model: nn.Module, blocks: Sequence[nn.Module], where: Any, hint: Hint) -> None:
    """Refuse blocks that are never called (a hook on them would never fire, and the capture would seem to miss
    every forward), naming the modules inside them that run."""
    idle = [i for i, block in enumerate(blocks) if not _runs(block)]
    if not idle:
        return
    first = blocks[idle[0]]
    path = _path_of(model, first) or f"block {idle[0]}"
    inner = [name for name, m in first.named_children() if _runs(m)]
    inside = f" (it holds {len(inner)} modules that do: {inner[:4]}{'...' if len(inner) > 4 else ''})" if inner else ""
    container = where if isinstance(where, str) else "the declared blocks"
    example = f"[stage[-1] for stage in model.{container}]" if isinstance(where, str) and where else "[...]"
    raise ValueError(
        f"block(s) {idle} of {type(model).__name__} ({path!r}, a {type(first).__name__}) are never called: a "
        f"{type(first).__name__} has no forward of its own, so the model runs the modules inside it and a hook on "
        f"it never fires{inside}; pass {hint('blocks')} the modules that run, e.g. the last block of each stage, "
        f"{example}, or a list of their paths"
    )


def _hf_stages(model: nn.Module, config: Any) -> tuple[list[nn.Module], str | tuple[str, ...]] | None:
    """The stages of a hierarchical HF model, as the modules that return each stage's own features."""
    depths = list(config.depths)
    for name, module in model.named_modules():
        if not (isinstance(module, nn.ModuleList) and len(module) == len(depths) and all(map(_runs, module))):
            continue
        # a stage holds its config.depths[i] blocks (not the patch embeddings beside them: SegFormer)
        if not all(
            any(isinstance(c, nn.ModuleList) and len(c) == depth for c in stage.children())
            for stage, depth in zip(module, depths, strict=True)
        ):
            continue
        merged_at_end = all(
            isinstance(getattr(stage, "blocks", None), nn.ModuleList)
            and len(stage.blocks) > 0
            and hasattr(stage, "downsample")
            for stage in module
        )
        if not merged_at_end:
            return list(module), name
        # HF Swin/Swinv2: the stage returns its tokens after patch merging (half the grid, twice the width); its
        # last block returns the stage's own features, what timm's Swin stages and the paper's maps are
        paths = tuple(f"{name}.{i}.blocks.{len(stage.blocks) - 1}" for i, stage in enumerate(module))
        return [stage.blocks[-1] for stage in module], paths
    return None


def _stage_ends(model: nn.Module, container: nn.Module) -> tuple[list[nn.Module], tuple[str, ...]] | None:
    """The blocks that timm's ``feature_info`` names, when they are some of ``container`` at several reductions
    (timm Hiera: one ``blocks`` list across stages of different widths and grids)."""
    info = getattr(model, "feature_info", None)
    if not isinstance(info, (list, tuple)) or not all(isinstance(e, dict) for e in info):
        return None
    members = {id(b) for b in container}
    found, paths = [], []
    for entry in info:
        try:
            module = model.get_submodule(str(entry.get("module", "")))
        except AttributeError:
            return None
        if id(module) not in members:
            return None
        found.append(module)
        paths.append(str(entry["module"]))
    if len(found) < len(container) and len({e.get("reduction") for e in info}) > 1:
        return found, tuple(paths)
    return None


def find_blocks(model: nn.Module, blocks: Any, hint: Hint) -> tuple[list[nn.Module], str, str | tuple[str, ...]]:
    """The encoder's blocks in execution order, the rule that found them, and where they are (see
    :attr:`EncoderLayout.blocks`)."""
    found, kind, where = _find_blocks(model, blocks, hint)
    _check_blocks_run(model, found, where, hint)
    return found, kind, where


def _find_blocks(model: nn.Module, blocks: Any, hint: Hint) -> tuple[list[nn.Module], str, str | tuple[str, ...]]:
    if blocks is not None:
        found = _declared_blocks(model, blocks)
        if isinstance(blocks, str):
            return found, "explicit", blocks
        container = blocks if isinstance(blocks, nn.Module) else None
        path = _path_of(model, container) if container is not None else None
        if path is None:
            paths = tuple(_path_of(model, b) for b in found)
            path = paths if all(p is not None for p in paths) else f"<{len(found)} modules>"
        return found, "explicit", path
    stage_config = _hf_stage_config(model)
    if stage_config is not None:
        stages = _hf_stages(model, stage_config)
        if stages is not None:
            return stages[0], "hierarchical", stages[1]
    config = _hf_config(model)
    if config is not None:
        depth = config.num_hidden_layers
        for name, module in model.named_modules():
            if isinstance(module, nn.ModuleList) and len(module) == depth:
                return list(module), "huggingface", name
        raise ValueError(
            f"{type(model).__name__} has config.num_hidden_layers = {depth} but no nn.ModuleList of that length; "
            f"pass {hint('blocks')} (the list of transformer layers)"
        )
    container = getattr(model, "blocks", None)
    if isinstance(container, (nn.ModuleList, nn.Sequential)) and len(container) > 0:
        ends = _stage_ends(model, container)
        if ends is not None:
            return ends[0], "hierarchical", ends[1]
        if all(isinstance(b, nn.ModuleList) and len(b) > 0 for b in container):
            # timm Twins: one list of blocks per stage, run one by one; a stage's last block gives its features
            paths = tuple(f"blocks.{i}.{len(stage) - 1}" for i, stage in enumerate(container))
            return [stage[-1] for stage in container], "hierarchical", paths
        kind = (
            "dinov3"
            if hasattr(model, "n_storage_tokens")
            else ("timm" if hasattr(model, "num_prefix_tokens") else "blocks")
        )
        return list(container), kind, "blocks"
    for name in ("layers", "stages"):  # hierarchical encoders (timm Swin, MSCRF's Swin, ConvNeXt): one map a stage
        stages = getattr(model, name, None)
        if isinstance(stages, (nn.ModuleList, nn.Sequential)) and len(stages) > 0:
            return list(stages), "hierarchical", name
    raise ValueError(
        f"cannot find the blocks of {type(model).__name__}: expected a timm/dinov3 ViT (a `blocks` ModuleList), a "
        "Hugging Face model (a ModuleList of config.num_hidden_layers layers, or of len(config.depths) stages) or a "
        f"hierarchical encoder (a `layers` or `stages` ModuleList); pass {hint('blocks')} (a ModuleList, a list of "
        "modules, or a submodule path such as 'encoder.layers')"
    )


def _find_prefix_tokens(model: nn.Module) -> int | None:
    if _hf_stage_config(model) is not None:  # HF Swin, PvtV2, Hiera: patch tokens only
        return 0
    value = getattr(model, "num_prefix_tokens", None)  # timm VisionTransformer / Eva
    if isinstance(value, int):
        return value
    value = getattr(model, "n_storage_tokens", None)  # facebookresearch/dinov3: class token + storage tokens
    if isinstance(value, int):
        return 1 + value
    config = _hf_config(model)
    if config is not None:  # HF Dinov2 / Dinov2WithRegisters / DINOv3ViT: class token + registers
        return 1 + int(getattr(config, "num_register_tokens", 0) or 0)
    return None


def _find_patch_size(model: nn.Module) -> tuple[int, int] | None:
    candidates = (
        getattr(getattr(model, "patch_embed", None), "patch_size", None),
        getattr(model, "patch_size", None),
        getattr(model, "patch_stride", None),  # timm Hiera: the stride of its patch embedding (kernel 7)
        getattr(getattr(model, "config", None), "patch_stride", None),  # HF Hiera
        getattr(getattr(model, "config", None), "patch_size", None),
    )
    for value in candidates:
        if value is not None and not isinstance(value, nn.Module):
            return int_pair(tuple(value) if isinstance(value, Sequence) else value, "the model's patch size")
    return None


def _find_width(model: nn.Module) -> int | None:
    for value in (
        getattr(model, "embed_dim", None),
        getattr(model, "num_features", None),
        getattr(getattr(model, "config", None), "hidden_size", None),
    ):
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    return None


def _find_block_widths(model: nn.Module, blocks: Sequence[nn.Module], stages: bool) -> list[tuple[int, str] | None]:
    """Output channels of each block and where they were read, for encoders whose blocks differ in width.

    In order: timm's ``feature_info``; a per-stage list on the model (``num_features``, ``embed_dims``, ``dims``,
    ``config.hidden_sizes``..., as long as there are blocks); for stages (``stages=True``), a width attribute of the
    stage module (``out_dim``, ``out_channels``, ``dim``...). ``None`` where nothing says. What the blocks really
    output is compared with these at every call, so a wrong guess is an error, never wrong maps.
    """
    widths: list[tuple[int, str] | None] = [None] * len(blocks)
    info = getattr(model, "feature_info", None)
    if isinstance(info, (list, tuple)):
        index = {id(b): i for i, b in enumerate(blocks)}
        for entry in info:
            if not isinstance(entry, dict) or not positive_int(entry.get("num_chs")):
                continue
            try:
                module = model.get_submodule(str(entry.get("module", "")))
            except AttributeError:
                continue
            if id(module) in index:
                widths[index[id(module)]] = (entry["num_chs"], "feature_info")
    if all(w is not None for w in widths):
        return widths
    for owner, prefix in ((model, ""), (getattr(model, "config", None), "config.")):
        for name in _STAGE_WIDTH_LISTS:
            value = getattr(owner, name, None) if owner is not None else None
            if isinstance(value, (list, tuple)) and len(value) == len(blocks) and all(map(positive_int, value)):
                return [w if w is not None else (int(v), prefix + name) for w, v in zip(widths, value, strict=True)]
    config = _hf_stage_config(model)
    if config is not None and positive_int(getattr(config, "embed_dim", None)):
        # HF Swin/Swinv2/Hiera: stage i is embed_dim * multiplier^i wide (config.hidden_size is the last stage's)
        factor = getattr(config, "embed_dim_multiplier", 2)
        source = f"config.embed_dim * {factor:g}^i"
        return [w if w is not None else (int(config.embed_dim * factor**i), source) for i, w in enumerate(widths)]
    if stages:
        names = {id(m): n for n, m in model.named_modules()}
        for i, block in enumerate(blocks):
            for name in _STAGE_WIDTH_ATTRS:
                value = getattr(block, name, None)
                if widths[i] is None and positive_int(value):
                    widths[i] = (int(value), f"{names.get(id(block), type(block).__name__)}.{name}")
    return widths


def _find_token_order(model: nn.Module) -> str:
    """``"mask-unit"`` for a model that rerolls its tokens to place them (timm Hiera; HF Hiera's encoder), else
    ``"raster"``."""
    for owner in (model, getattr(model, "encoder", None)):
        if owner is not None and callable(getattr(owner, "reroll", None)):
            return "mask-unit"
    return "raster"


def _find_module(model: nn.Module, names: Sequence[str]) -> str | None:
    for name in names:
        if isinstance(getattr(model, name, None), nn.Module):
            return name
    return None


def _strides(value: Any, depth: int) -> tuple[tuple[int, int], ...] | None:
    if value is None:
        return None
    if isinstance(value, int) and not isinstance(value, bool):
        return (int_pair(value, "strides"),) * depth
    if isinstance(value, str) or not isinstance(value, Sequence) or len(value) != depth:
        raise ValueError(
            f"strides must be an int, or one int or (h, w) pair for each of the {depth} blocks, got {value!r}"
        )
    return tuple(int_pair(v, "strides") for v in value)


def _declared_widths(value: Any, depth: int) -> tuple[int | None, ...]:
    if positive_int(value):
        return (int(value),) * depth
    if isinstance(value, Sequence) and len(value) == depth and all(v is None or positive_int(v) for v in value):
        return tuple(None if v is None else int(v) for v in value)
    raise ValueError(f"widths must be a positive int or {depth} positive ints or None (one per block), got {value!r}")


def declare(encoder_layout: EncoderLayout | None, **options: Any) -> EncoderLayout:
    """``encoder_layout`` (or an empty declaration) with the single options given (not None) in its fields."""
    if encoder_layout is not None and not isinstance(encoder_layout, EncoderLayout):
        raise TypeError(f"encoder_layout must be an EncoderLayout, got {type(encoder_layout).__name__}")
    given = {k: v for k, v in options.items() if v is not None}
    return dataclasses.replace(encoder_layout or EncoderLayout(), **given)


def discover(
    model: nn.Module, declared: EncoderLayout | None = None, hint: Hint | None = None
) -> tuple[EncoderLayout, tuple[nn.Module, ...]]:
    """The complete layout of ``model`` (every field the declaration leaves None read from the model by the rules
    above) and its blocks. ``hint`` names options in error messages (see :func:`option_hint`)."""
    declared = declared if declared is not None else EncoderLayout()
    if not isinstance(declared, EncoderLayout):
        raise TypeError(f"encoder_layout must be an EncoderLayout, got {type(declared).__name__}")
    hint = hint or option_hint(None)
    blocks, kind, where = find_blocks(model, declared.blocks, hint)
    kind = declared.kind or kind
    depth = len(blocks)
    prefix = declared.prefix_tokens
    if prefix is not None and (isinstance(prefix, bool) or not isinstance(prefix, int) or prefix < 0):
        raise ValueError(f"prefix_tokens must be a non-negative int or None, got {prefix!r}")
    patch = declared.patch_size
    patch = int_pair(patch, "patch_size") if patch is not None else _find_patch_size(model)
    layout = declared.layout
    if layout not in (None, *LAYOUTS):
        raise ValueError(f"layout must be 'NCHW', 'NHWC' or None (detect), got {layout!r}")
    order = declared.token_order
    if order not in (None, *TOKEN_ORDERS):
        raise ValueError(f"token_order must be 'raster', 'mask-unit' or None (detect), got {order!r}")
    model_format = getattr(model, "output_fmt", None)
    width = _find_width(model) if kind != "hierarchical" else None
    if declared.widths is not None:
        widths = _declared_widths(declared.widths, depth)
        sources = tuple(declared.width_sources or ("encoder_layout",) * depth)
    else:
        found = _find_block_widths(model, blocks, stages=kind in ("hierarchical", "explicit"))
        widths = tuple(w[0] if w is not None else width for w in found)
        sources = tuple(w[1] if w is not None else (MODEL_WIDTH if width is not None else None) for w in found)
    norm = declared.norm if declared.norm is not None else _find_module(model, ("norm", "layernorm"))
    entry = declared.input_module
    entry = entry if entry is not None else (_find_module(model, ("patch_embed", "embeddings")) or "")
    complete = dataclasses.replace(
        declared,
        blocks=where,
        kind=kind,
        widths=widths,
        width_sources=sources,
        width=declared.width if declared.width is not None else width,
        prefix_tokens=prefix if prefix is not None else _find_prefix_tokens(model),
        patch_size=patch,
        strides=_strides(declared.strides, depth),
        layout=layout or (str(model_format) if model_format in LAYOUTS else None),
        input_module=entry,
        norm=norm,
        token_order=order or _find_token_order(model),
    )
    return complete, tuple(blocks)
