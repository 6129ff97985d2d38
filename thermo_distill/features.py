"""FeatureTap: read the patch-token maps of a vision encoder's blocks with forward hooks, paper Eq. 1.

The paper supervises every encoder layer: the output tokens of block ``l`` lose their class and register tokens
and are reshaped to a ``(C, H, W)`` map (Eq. 1). :class:`FeatureTap` does that for an encoder that a training loop
already runs: it hooks the blocks, so the model's own forward (``model(x)``, ``forward_features``,
``forward_intermediates``, ``get_intermediate_layers``...) is all it takes, and nothing about the model changes.

How it works (and why):

- *Blocks* are found without configuration: an explicit ``blocks=``; else Hugging Face models (a ``config`` with
  ``num_hidden_layers``): the first ``nn.ModuleList`` of that length, because its attribute path differs across
  models and transformers versions (``encoder.layer``, ``model.layer``); else the ``blocks`` container of timm
  ``VisionTransformer``/``Eva`` and of facebookresearch/dinov3 ``DinoVisionTransformer``.
- *Prefix tokens* (class + registers) come from the model: timm ``num_prefix_tokens`` (5 for the DINOv3 ``Eva``
  models, 1 + 4 for ``*_reg4_*``), dinov3 ``1 + n_storage_tokens``, HF ``1 + config.num_register_tokens``; else
  ``prefix_tokens=``; else the count beyond the patch grid.
- *The grid* comes from the spatial size of the image entering the patch embedding (a forward pre-hook on
  ``patch_embed`` / ``embeddings``, or on the model when it has neither) and the patch size, and is checked against
  the token count; ``floor`` and, for dynamically padded inputs, ``ceil`` of ``size / patch`` are tried. A 256 x 640
  input to a /16 model gives a 16 x 40 grid.
- A capture starts when the patch embedding runs and collects each hooked block's output by reference (no copy,
  no work in the hook: the autograd graph keeps these tensors anyway). Conversion to maps happens in :meth:`pop`.
  Several forwards before one :meth:`pop` are concatenated along the batch, in order.
- Hooks that fire during the backward pass (the recompute of activation checkpointing) are ignored, so nothing
  is stored twice; with ``grad_only=True`` forwards run without grad (validation under ``torch.no_grad()``) are
  not captured; with ``enabled=False`` nothing is captured outside :meth:`capturing`.
- Block outputs that are tuples (older transformers layers) give their first element; lists (dinov3's multi-crop
  path, one tensor per crop) give one map per crop, concatenated along the batch; 4-D outputs (hierarchical
  encoders such as timm Swin, whose stages are found as ``layers`` with their widths from ``feature_info``, and CNN
  stages) are maps with their own grid each: ``(B, H, W, C)`` ones (the model's ``output_fmt``, or the shape
  against the stage width) are permuted to ``(B, C, H, W)``.

A block output modified in place after it was captured, a block run twice in one forward, or a forward that
stopped before a requested block raises an error at :meth:`pop` instead of returning wrong maps.

Hooks in real loops (why they are built this way):

- The hooks are instances of a module-level class holding their tap, so a hooked model pickles
  (``torch.save(model)``, Lightning ``ddp_spawn``): a pickled or deep-copied hook (an EMA copy, timm
  ``ModelEmaV3``) becomes an inert hook that does nothing and removes itself at its first call, so a copy never
  writes into the original's tap; a new tap on a model also clears such inert hooks from it.
- A forward that raises inside the model leaves no capture behind (the hooks run with ``always_call=True`` and
  drop the forward's record), so the next step is not poisoned.
- At most ``max_pending`` forwards are kept between two :meth:`pop` calls: beyond that the oldest is dropped with
  a warning (grad-enabled passes without a loss would otherwise keep every activation graph alive).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import Any

import torch
from torch import Tensor, nn

from ._runtime import is_compiling as _is_compiling
from .functional import tokens_to_map

__all__ = ["FeatureTap", "live_taps", "unwrap_model"]

_HOOK_DICTS = ("_forward_hooks", "_forward_pre_hooks")
_HOOK_ID_SETS = ("_forward_hooks_with_kwargs", "_forward_hooks_always_called", "_forward_pre_hooks_with_kwargs")


def _drop_hook_entries(module: nn.Module, test: Any) -> int:
    """Delete the hooks of ``module`` for which ``test(hook)`` holds (and their ids in torch's side tables)."""
    count = 0
    for name in _HOOK_DICTS:
        hooks = module.__dict__.get(name)
        if not hooks:
            continue
        for key in [k for k, h in hooks.items() if test(h)]:
            del hooks[key]
            count += 1
            for table in _HOOK_ID_SETS:
                ids = module.__dict__.get(table)
                if isinstance(ids, dict):
                    ids.pop(key, None)
                elif isinstance(ids, set):
                    ids.discard(key)
    return count


class _InertHook:
    """What a tap's hook becomes in a pickled or deep-copied model: nothing, then removed at its first call."""

    def __call__(self, module: nn.Module, *rest: Any) -> None:
        _drop_hook_entries(module, lambda hook: isinstance(hook, _InertHook))


class _TapHook:
    """A :class:`FeatureTap` hook: a module-level callable, so the hooked model stays picklable; pickled or copied
    it becomes an :class:`_InertHook` (a copy of the model must never write into this tap)."""

    __slots__ = ("tap", "kind", "position")

    def __init__(self, tap: FeatureTap, kind: str, position: int = -1) -> None:
        self.tap, self.kind, self.position = tap, kind, position

    def __call__(self, module: nn.Module, *rest: Any) -> Any:
        if self.kind == "input":
            return self.tap._on_input(module, *rest)
        if self.kind == "block":
            return self.tap._on_block(self.position, module, *rest)
        return self.tap._on_exit(module, *rest)

    def __reduce__(self) -> tuple:
        return (_InertHook, ())


def live_taps(model: nn.Module) -> list[FeatureTap]:
    """The :class:`FeatureTap` objects whose hooks are on ``model`` or its submodules (not removed), in no order.

    Example:
        >>> net = nn.Sequential(nn.Linear(2, 2))
        >>> tap = FeatureTap(net, blocks=net, patch_size=1)
        >>> live_taps(net) == [tap]
        True
        >>> tap.remove(); live_taps(net)
        []
    """
    found: dict[int, FeatureTap] = {}
    for module in unwrap_model(model).modules():
        for name in _HOOK_DICTS:
            for hook in (module.__dict__.get(name) or {}).values():
                if isinstance(hook, _TapHook) and not hook.tap.removed:
                    found[id(hook.tap)] = hook.tap
    return list(found.values())


def unwrap_model(model: nn.Module) -> nn.Module:
    """The module under ``DistributedDataParallel``/``DataParallel`` (``.module``) and ``torch.compile``
    (``._orig_mod``) wrappers, however they are nested.

    Example:
        >>> net = nn.Linear(2, 2)
        >>> unwrap_model(torch.nn.DataParallel(net)) is net
        True
    """
    if not isinstance(model, nn.Module):
        raise TypeError(f"expected an nn.Module, got {type(model).__name__}")
    while True:
        if isinstance(model, (nn.parallel.DistributedDataParallel, nn.DataParallel)):
            model = model.module
        elif isinstance(getattr(model, "_orig_mod", None), nn.Module):
            model = model._orig_mod
        else:
            return model


def _in_backward() -> bool:
    """True while the autograd engine runs a backward pass (activation-checkpoint recomputation happens there)."""
    if _is_compiling():
        return False
    return torch._C._current_graph_task_id() != -1


def _pair(value: Any, name: str) -> tuple[int, int]:
    if isinstance(value, int) and not isinstance(value, bool):
        value = (value, value)
    if (
        isinstance(value, Sequence)
        and len(value) == 2
        and all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in value)
    ):
        return int(value[0]), int(value[1])
    raise ValueError(f"{name} must be a positive int or a pair of positive ints, got {value!r}")


def _hf_config(model: nn.Module) -> Any | None:
    config = getattr(model, "config", None)
    return config if isinstance(getattr(config, "num_hidden_layers", None), int) else None


def _hint(name: str, options_name: str | None) -> str:
    """How an error message names the option ``name``: ``blocks=`` for a :class:`FeatureTap` built directly,
    ``student_options={"blocks": ...}`` when :class:`~thermo_distill.HierarchicalSupervision` built it (it takes the
    tap's options in that dict), so that every hint names an argument the caller can write."""
    return f"{name}=" if options_name is None else f'{options_name}={{"{name}": ...}}'


# Attributes that hierarchical encoders from other code use for their per-stage widths (a list, one per stage):
# Swin-Transformer-Object-Detection / MSCRF `num_features`, PVT / SegFormer `embed_dims`, ConvNeXt `dims`.
_STAGE_WIDTH_LISTS = ("num_features", "embed_dims", "dims", "hidden_sizes", "out_channels", "channels")
# Attributes of one stage module that give its output width (timm stages: `out_dim`; conv stages: `out_channels`).
_STAGE_WIDTH_ATTRS = ("out_dim", "out_channels", "dim", "embed_dim", "num_features")


def _find_blocks(model: nn.Module, blocks: Any, options_name: str | None = None) -> tuple[list[nn.Module], str]:
    """The encoder's blocks in execution order and the name of the rule that found them."""
    if blocks is not None:
        if isinstance(blocks, str):
            try:
                blocks = model.get_submodule(blocks)
            except AttributeError as error:
                raise ValueError(f"blocks={blocks!r} is not a submodule path of {type(model).__name__}") from error
        if isinstance(blocks, nn.Module) and not isinstance(blocks, (nn.ModuleList, nn.Sequential)):
            raise TypeError(
                f"blocks must be an nn.ModuleList/nn.Sequential, a list of modules or a path, got "
                f"{type(blocks).__name__}"
            )
        found = list(blocks)
        if not found or not all(isinstance(b, nn.Module) for b in found):
            raise TypeError("blocks must be a non-empty sequence of nn.Module")
        return found, "explicit"
    config = _hf_config(model)
    if config is not None:
        depth = config.num_hidden_layers
        for _, module in model.named_modules():
            if isinstance(module, nn.ModuleList) and len(module) == depth:
                return list(module), "huggingface"
        raise ValueError(
            f"{type(model).__name__} has config.num_hidden_layers = {depth} but no nn.ModuleList of that length; "
            f"pass {_hint('blocks', options_name)} (the list of transformer layers)"
        )
    container = getattr(model, "blocks", None)
    if isinstance(container, (nn.ModuleList, nn.Sequential)) and len(container) > 0:
        kind = (
            "dinov3"
            if hasattr(model, "n_storage_tokens")
            else ("timm" if hasattr(model, "num_prefix_tokens") else "blocks")
        )
        return list(container), kind
    for name in ("layers", "stages"):  # hierarchical encoders (timm Swin, MSCRF's Swin, ConvNeXt): one map a stage
        stages = getattr(model, name, None)
        if isinstance(stages, (nn.ModuleList, nn.Sequential)) and len(stages) > 0:
            return list(stages), "hierarchical"
    raise ValueError(
        f"cannot find the blocks of {type(model).__name__}: expected a timm/dinov3 ViT (a `blocks` ModuleList), a "
        "Hugging Face model (a ModuleList of config.num_hidden_layers layers) or a hierarchical encoder (a `layers` "
        f"or `stages` ModuleList); pass {_hint('blocks', options_name)} (a ModuleList, a list of modules, or a "
        "submodule path such as 'encoder.layers')"
    )


def _find_prefix_tokens(model: nn.Module) -> int | None:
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
        getattr(getattr(model, "config", None), "patch_size", None),
    )
    for value in candidates:
        if value is not None and not isinstance(value, nn.Module):
            return _pair(tuple(value) if isinstance(value, Sequence) else value, "the model's patch size")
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


def _positive_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value > 0


def _find_block_widths(model: nn.Module, blocks: Sequence[nn.Module], stages: bool) -> list[tuple[int, str] | None]:
    """Output channels of each block and where they were read, for encoders whose blocks differ in width.

    In order: timm's ``feature_info``; a per-stage list on the model (``num_features``, ``embed_dims``, ``dims``,
    ``config.hidden_sizes``..., as long as there are blocks); for stages (``stages=True``), a width attribute of the
    stage module (``out_dim``, ``out_channels``, ``dim``...). ``None`` where nothing says. What the blocks really
    output is compared with these at every :meth:`FeatureTap.pop`, so a wrong guess is an error, never wrong maps.
    """
    widths: list[tuple[int, str] | None] = [None] * len(blocks)
    info = getattr(model, "feature_info", None)
    if isinstance(info, (list, tuple)):
        index = {id(b): i for i, b in enumerate(blocks)}
        for entry in info:
            if not isinstance(entry, dict) or not _positive_int(entry.get("num_chs")):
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
            if isinstance(value, (list, tuple)) and len(value) == len(blocks) and all(map(_positive_int, value)):
                return [w if w is not None else (int(v), prefix + name) for w, v in zip(widths, value, strict=True)]
    if stages:
        names = {id(m): n for n, m in model.named_modules()}
        for i, block in enumerate(blocks):
            for name in _STAGE_WIDTH_ATTRS:
                value = getattr(block, name, None)
                if widths[i] is None and _positive_int(value):
                    widths[i] = (int(value), f"{names.get(id(block), type(block).__name__)}.{name}")
    return widths


def _find_norm(model: nn.Module) -> nn.Module | None:
    for name in ("norm", "layernorm"):  # timm, dinov3, HF DINOv3ViT: `norm`; HF Dinov2: `layernorm`
        module = getattr(model, name, None)
        if isinstance(module, nn.Module):
            return module
    return None


def _find_input_module(model: nn.Module) -> nn.Module:
    """The module whose input is the image: the patch embedding, so that every entry point of the model
    (``forward``, ``forward_intermediates``, ``get_intermediate_layers``) is seen; else the model itself."""
    for name in ("patch_embed", "embeddings"):
        module = getattr(model, name, None)
        if isinstance(module, nn.Module):
            return module
    return model


def _image_sizes(args: tuple, kwargs: dict) -> list[tuple[int, int]]:
    """Spatial sizes of the (B, C, H, W) image(s) in a call: the first 4-D tensor, or a list of them."""
    for value in (*args, *kwargs.values()):
        if isinstance(value, Tensor) and value.ndim == 4:
            return [(int(value.shape[-2]), int(value.shape[-1]))]
        if isinstance(value, (list, tuple)) and value and all(isinstance(v, Tensor) and v.ndim == 4 for v in value):
            return [(int(v.shape[-2]), int(v.shape[-1])) for v in value]
    return []


def _tensors_of(output: Any) -> list[Tensor]:
    if isinstance(output, Tensor):
        return [output]
    if isinstance(output, (list, tuple)):
        return [t for t in output if isinstance(t, Tensor)]
    return []


class FeatureTap:
    """Forward hooks that capture the patch-token maps of chosen blocks of a ViT (or the maps of CNN stages).

    Detects timm ``VisionTransformer`` (incl. ``*_reg4_*``) and ``Eva`` (``vit_*_patch16_dinov3*``), Hugging Face
    ``Dinov2Model``/``Dinov2WithRegistersModel``/``DINOv3ViTModel``, facebookresearch/dinov3
    ``DinoVisionTransformer``, and any module with a ``blocks`` ModuleList; ``DistributedDataParallel`` and
    ``torch.compile`` wrappers are unwrapped (the hooks go on the wrapped module, so calls through the wrapper are
    captured). See the module docstring for the rules. The tap is not an ``nn.Module``: it owns no parameters and
    never registers the model.

    Args:
        model: the encoder.
        layers: block indices to capture, in the order the maps are returned; negative indices count from the end;
            duplicates are allowed. Default: every block.
        blocks: the encoder's blocks, when they cannot be found: an ``nn.ModuleList``/``nn.Sequential``, a list of
            modules, or a submodule path such as ``"encoder.layers"``.
        prefix_tokens: number of class/register tokens in front of the patch tokens (default: from the model).
        patch_size: int or (h, w) (default: from the model).
        norm: apply the model's final norm (``norm``/``layernorm``) to each captured layer, as DINOv3's
            ``get_intermediate_layers`` does by default; ``False`` gives the raw block outputs.
        grad_only: capture only forwards run with grad enabled (nothing under ``torch.no_grad()`` or
            ``torch.inference_mode()``).
        enabled: capture at all; ``False`` captures only inside ``with tap.capturing():``.
        max_pending: most forwards kept between two :meth:`pop` calls; the oldest is dropped (with a warning)
            beyond it.
        layout: ``"NCHW"`` or ``"NHWC"``: the layout of 4-D block outputs (hierarchical encoders, CNN stages);
            default: the model's ``output_fmt`` (timm Swin: NHWC), else read from each output's shape and the
            block's width (``feature_info``), else NCHW.
        strides: the grid of token outputs ``(B, N, C)`` whose grid is not the patch grid, as the stride of each
            block (an int for every block, or one int or (h, w) per block): block ``i`` of an ``H x W`` input has an
            ``H / s_i x W / s_i`` grid (floor or ceil). Rarely needed: a stage that returns its grid (MSCRF's Swin
            returns ``(tokens, H, W, ...)``) gives it, and the strides ``patch * 2^k`` of stages that halve their
            grid are tried for hierarchical encoders.
        options_name: the argument that holds these options where the caller wrote them, for error messages
            (``HierarchicalSupervision`` passes ``"student_options"``/``"teacher_options"``); None: ``blocks=``.

    Attributes:
        model: the unwrapped model; ``blocks``; ``layers``: the non-negative indices; ``depth``: number of blocks;
        ``prefix_tokens``; ``patch_size``; ``width``: channel count read from the model (``embed_dim``,
        ``num_features`` or ``config.hidden_size``), or None; ``widths``: one per captured layer (different per
        stage for hierarchical encoders: ``feature_info``, a per-stage list such as ``num_features``, or the stage's
        ``out_dim``/``dim``); ``width_sources``: where each of ``widths`` was read; ``kind``: which detection rule
        applied (``hierarchical`` for stages).

    Shape:
        - :meth:`pop` returns ``len(layers)`` tensors :math:`(B, C, H, W)`, :math:`B` summed over the forwards
          captured since the last :meth:`pop`.

    Example:
        >>> import timm
        >>> vit = timm.create_model("vit_small_patch16_dinov3", pretrained=False, depth=2, embed_dim=32, num_heads=2)
        >>> tap = FeatureTap(vit, layers=[0, -1])
        >>> _ = vit(torch.randn(2, 3, 32, 64))
        >>> [tuple(m.shape) for m in tap.pop()]
        [(2, 32, 2, 4), (2, 32, 2, 4)]
        >>> tap.remove()
    """

    def __init__(
        self,
        model: nn.Module,
        layers: Sequence[int] | None = None,
        *,
        blocks: nn.Module | Sequence[nn.Module] | str | None = None,
        prefix_tokens: int | None = None,
        patch_size: int | tuple[int, int] | None = None,
        norm: bool = False,
        grad_only: bool = False,
        enabled: bool = True,
        max_pending: int = 32,
        layout: str | None = None,
        strides: int | tuple[int, int] | Sequence[int | tuple[int, int]] | None = None,
        options_name: str | None = None,
    ) -> None:
        self.options_name = options_name
        if layout not in (None, "NCHW", "NHWC"):
            raise ValueError(f"layout must be 'NCHW', 'NHWC' or None (detect), got {layout!r}")
        if isinstance(max_pending, bool) or not isinstance(max_pending, int) or max_pending < 1:
            raise ValueError(f"max_pending must be a positive int, got {max_pending!r}")
        self.max_pending = max_pending
        self.role: str | None = None  # who owns the tap (HierarchicalSupervision marks its student tap)
        self.model = unwrap_model(model)
        found, self.kind = _find_blocks(self.model, blocks, options_name)
        self.blocks: tuple[nn.Module, ...] = tuple(found)
        self.depth = len(self.blocks)
        self.layers: tuple[int, ...] = self._normalize_layers(layers)
        if prefix_tokens is not None and (
            isinstance(prefix_tokens, bool) or not isinstance(prefix_tokens, int) or prefix_tokens < 0
        ):
            raise ValueError(f"prefix_tokens must be a non-negative int or None, got {prefix_tokens!r}")
        self.prefix_tokens = prefix_tokens if prefix_tokens is not None else _find_prefix_tokens(self.model)
        self.patch_size = _pair(patch_size, "patch_size") if patch_size is not None else _find_patch_size(self.model)
        self._strides = self._normalize_strides(strides)
        found_widths = _find_block_widths(self.model, self.blocks, stages=self.kind in ("hierarchical", "explicit"))
        block_widths = [w[0] if w is not None else None for w in found_widths]
        self._block_widths = block_widths
        self.width = _find_width(self.model) if self.kind != "hierarchical" else None
        if self.kind == "hierarchical" and len({block_widths[i] for i in self.layers}) == 1:
            self.width = block_widths[self.layers[0]]
        # Per captured layer (hierarchical encoders: one width per stage); None where unknown.
        self.widths: tuple[int | None, ...] = tuple(
            block_widths[i] if block_widths[i] is not None else self.width for i in self.layers
        )
        model_width = "the model's embed_dim/num_features/config.hidden_size"
        self.width_sources: tuple[str | None, ...] = tuple(
            found_widths[i][1] if found_widths[i] is not None else (model_width if self.width is not None else None)
            for i in self.layers
        )
        self._grids: dict[tuple, tuple[tuple[int, int], int]] = {}  # (block, tokens, input size) -> (grid, prefix)
        model_format = getattr(self.model, "output_fmt", None)
        self.layout = layout or (str(model_format) if model_format in ("NCHW", "NHWC") else None)
        self.norm = bool(norm)
        self._norm_module = _find_norm(self.model) if self.norm else None
        if self.norm and self._norm_module is None:
            raise ValueError(f"norm=True but {type(self.model).__name__} has no final norm (`norm` or `layernorm`)")
        self.grad_only = bool(grad_only)
        self.enabled = bool(enabled)

        self._records: list[dict] = []
        self._current: dict | None = None
        self._orphans = 0
        self._dropped = 0
        self._handles: list[Any] = []
        self._input_module = _find_input_module(self.model)
        for module in self.model.modules():  # hooks of a copied/unpickled tap: inert, cleared now
            _drop_hook_entries(module, lambda hook: isinstance(hook, _InertHook))
        self._handles.append(self._input_module.register_forward_pre_hook(_TapHook(self, "input"), with_kwargs=True))
        captured = set(self.layers)
        for position, block in enumerate(self.blocks):
            # always_call: the hook also runs when the block raises (output None): that forward's record is dropped.
            kind = "block" if position in captured else "exit"
            self._handles.append(block.register_forward_hook(_TapHook(self, kind, position), always_call=True))
        for module in dict.fromkeys((self._input_module, self.model)):
            self._handles.append(module.register_forward_hook(_TapHook(self, "exit"), always_call=True))

    # ---------------------------------------------------------------------------------------------------------------
    def _hint(self, name: str) -> str:
        return _hint(name, self.options_name)

    def _normalize_strides(self, strides: Any) -> list[tuple[int, int]] | None:
        if strides is None:
            return None
        if isinstance(strides, int) and not isinstance(strides, bool):
            return [_pair(strides, "strides")] * self.depth
        if isinstance(strides, str) or not isinstance(strides, Sequence) or len(strides) != self.depth:
            raise ValueError(
                f"strides must be an int, or one int or (h, w) pair for each of the {self.depth} blocks, got "
                f"{strides!r}"
            )
        return [_pair(v, "strides") for v in strides]

    def _normalize_layers(self, layers: Sequence[int] | None) -> tuple[int, ...]:
        if layers is None:
            return tuple(range(self.depth))
        if isinstance(layers, (int, str)) or not isinstance(layers, Sequence):
            raise TypeError(f"layers must be a sequence of block indices (e.g. [-1]) or None, got {layers!r}")
        if len(layers) == 0:
            raise ValueError("layers must not be empty (None means every block)")
        out = []
        for index in layers:
            if isinstance(index, bool) or not isinstance(index, int):
                raise TypeError(f"layer indices must be ints, got {index!r}")
            if not -self.depth <= index < self.depth:
                raise ValueError(
                    f"layer index {index} is out of range for {type(self.model).__name__} with {self.depth} blocks: "
                    f"valid indices are {-self.depth}..{self.depth - 1}"
                )
            out.append(index % self.depth)
        return tuple(out)

    def _active(self) -> bool:
        if not self.enabled or (self.grad_only and not torch.is_grad_enabled()):
            return False
        return not _in_backward()

    def _on_input(self, module: nn.Module, args: tuple, kwargs: dict) -> None:
        if _in_backward():  # activation-checkpoint recomputation: not a forward of its own
            return
        if not self._active():
            # A forward we must not capture (e.g. under no_grad): its blocks must not land in an older record.
            self._current = None
            return
        sizes = _image_sizes(args, kwargs)
        current = self._current
        if current is not None and not current["outputs"]:
            # The embedding runs once per crop before any block (dinov3 multi-crop lists): same forward.
            current["sizes"].extend(sizes)
            return
        current = {"sizes": list(sizes), "outputs": {}, "versions": {}, "repeated": []}
        if len(self._records) >= self.max_pending:
            self._records.pop(0)
            self._dropped += 1
            if self._dropped == 1:
                warnings.warn(
                    f"FeatureTap on {type(self.model).__name__}: more than max_pending={self.max_pending} forwards "
                    "captured without pop(); dropping the oldest. Call hs(rgb) after every training forward, run "
                    "other passes under torch.no_grad(), or call hs.clear() / tap.clear()",
                    stacklevel=4,
                )
        self._records.append(current)
        self._current = current

    def _abort(self) -> None:
        """The forward being captured raised: forget its record, so the next step starts clean."""
        current = self._current
        if current is not None:
            self._records = [r for r in self._records if r is not current]
            self._current = None

    def _on_exit(self, module: nn.Module, args: tuple, output: Any) -> None:
        # torch calls always_call hooks with None when forward raised. In the backward pass (a recomputation of
        # non-reentrant activation checkpointing) None only means the recomputation stopped early, as it does once
        # it has what backward needs: the forward's capture must survive it.
        if output is None and not _is_compiling() and not _in_backward():
            self._abort()

    def _on_block(self, position: int, module: nn.Module, args: tuple, output: Any) -> None:
        if _in_backward():  # recomputation (see _on_exit): neither a new capture nor an aborted forward
            return
        if output is None and not _is_compiling():
            self._abort()
            return
        current = self._current
        if current is None or not self._active():
            if current is None and self._active():
                self._orphans += 1  # explained by pop() if nothing else was captured
            return
        if position in current["outputs"]:
            current["repeated"].append(position)
            return
        current["outputs"][position] = output
        if not _is_compiling():
            current["versions"][position] = [t._version for t in _tensors_of(output)]

    # ---------------------------------------------------------------------------------------------------------------
    @property
    def pending(self) -> int:
        """Number of forwards captured since the last :meth:`pop` / :meth:`clear`."""
        return len(self._records)

    def clear(self) -> None:
        """Drop everything captured so far."""
        self._records = []
        self._current = None
        self._orphans = 0
        self._dropped = 0

    @contextmanager
    def capturing(self) -> Iterator[FeatureTap]:
        """Capture inside this block even when the tap was created with ``enabled=False``."""
        previous = self.enabled
        self.enabled = True
        try:
            yield self
        finally:
            self.enabled = previous

    def pop(self) -> list[Tensor]:
        """The captured maps, one ``(B, C, H, W)`` tensor per entry of ``layers``, forwards concatenated along the
        batch; then forgets them.

        Raises:
            RuntimeError: nothing was captured, a forward did not run every requested block, a block ran twice in
                one forward, or a captured output was modified in place afterwards.
            ValueError: tokens that do not fit the input's patch grid, or forwards with different grids.
        """
        records, orphans = self._records, self._orphans
        self.clear()
        if not records:
            hint = " with grad enabled (forwards under torch.no_grad() are not captured)" if self.grad_only else ""
            if orphans:
                hint += (
                    f". Its blocks did run ({orphans} calls) but no image entered "
                    f"{type(self._input_module).__name__} with capture enabled, which is where a capture starts: "
                    "do not run the patch embedding under no_grad, and do not call the blocks directly"
                )
            raise RuntimeError(
                f"FeatureTap on {type(self.model).__name__} captured nothing: run the model on an image first{hint}"
            )
        per_record = [self._record_maps(number, record) for number, record in enumerate(records)]
        if len(per_record) == 1:
            return per_record[0]
        maps = []
        for slot, position in enumerate(self.layers):
            shapes = {tuple(r[slot].shape[1:]) for r in per_record}
            if len(shapes) > 1:
                raise ValueError(
                    f"block {position}: the {len(records)} forwards captured since the last pop() give maps of "
                    f"different shapes {sorted(shapes)}; they can only be concatenated along the batch when the "
                    "inputs have the same size"
                )
            maps.append(torch.cat([r[slot] for r in per_record]))
        return maps

    def _record_maps(self, number: int, record: dict) -> list[Tensor]:
        outputs = record["outputs"]
        where = f"forward #{number + 1} since the last pop()"
        if record["repeated"]:
            raise RuntimeError(
                f"{where} ran block(s) {sorted(set(record['repeated']))} more than once; FeatureTap expects each "
                "block to run once per forward (call the model once per input instead of reusing blocks)"
            )
        missing = sorted(set(self.layers) - set(outputs))
        if missing:
            raise RuntimeError(
                f"{where} did not capture block(s) {missing} of {type(self.model).__name__} (captured "
                f"{sorted(outputs)}): the forward stopped early, raised, or ran those blocks without grad. "
                "Reentrant activation checkpointing (use_reentrant=True) runs blocks under no_grad; use "
                "use_reentrant=False, or capture fewer layers"
            )
        for position, versions in record["versions"].items():
            now = [t._version for t in _tensors_of(outputs[position])]
            if now != versions:
                raise RuntimeError(
                    f"the output of block {position} was modified in place after FeatureTap captured it ({where}); "
                    "the captured map would be wrong. Avoid in-place ops on block outputs (e.g. x += ...)"
                )
        converted: dict[int, Tensor] = {}
        for position in set(self.layers):
            converted[position] = self._to_map(position, outputs[position], record["sizes"])
        return [converted[position] for position in self.layers]

    def maps_from(self, outputs: Sequence[Any], image_size: int | tuple[int, int] | None = None) -> list[Tensor]:
        """The ``(B, C, H, W)`` maps of block outputs you extracted yourself, converted as :meth:`pop` converts the
        captured ones (prefix tokens dropped, the grid, ``norm``, the layout): one entry per element of ``layers``,
        in that order. Nothing is captured or released; the hooks need not be attached.

        Each entry may be a map ``(B, C, H, W)`` (``(B, H, W, C)`` under ``layout="NHWC"``), tokens
        ``(B, P + H*W, C)`` with or without their ``P`` prefix tokens (Hugging Face ``output_hidden_states``,
        dinov3 ``get_intermediate_layers(..., reshape=False)``), or a block's tuple output. Tokens need
        ``image_size``, the ``(H, W)`` of the image the model ran on, for their grid.

        Example:
            >>> import timm
            >>> vit = timm.create_model("vit_small_patch16_dinov3", pretrained=False, depth=2, embed_dim=32,
            ...                         num_heads=2)
            >>> tap = FeatureTap(vit, layers=[0, 1])
            >>> tap.remove()  # no hooks needed
            >>> tokens = [torch.randn(2, 5 + 2 * 4, 32), torch.randn(2, 2 * 4, 32)]  # with and without the prefix
            >>> [tuple(m.shape) for m in tap.maps_from(tokens, image_size=(32, 64))]
            [(2, 32, 2, 4), (2, 32, 2, 4)]
        """
        if isinstance(outputs, Tensor) or not isinstance(outputs, Sequence):
            raise TypeError(
                f"outputs must be a sequence of tensors, one per entry of layers {list(self.layers)}, got "
                f"{type(outputs).__name__}"
            )
        if len(outputs) != len(self.layers):
            raise ValueError(
                f"expected {len(self.layers)} outputs, one per entry of layers {list(self.layers)} in that order, got "
                f"{len(outputs)}"
            )
        sizes = [] if image_size is None else [_pair(image_size, "image_size")]
        return [
            self._to_map(position, output, sizes, explicit=True)
            for position, output in zip(self.layers, outputs, strict=True)
        ]

    def _to_map(self, position: int, output: Any, sizes: list[tuple[int, int]], explicit: bool = False) -> Tensor:
        stated = None
        if isinstance(output, list):  # dinov3 list path: one tensor per crop
            crops = output
            if not all(isinstance(t, Tensor) for t in crops):
                raise ValueError(f"block {position} returned a list that is not all tensors")
            crop_sizes = sizes[-len(crops) :] if len(sizes) >= len(crops) else [None] * len(crops)
        elif isinstance(output, tuple):
            # older transformers layers: (hidden_states, attentions, ...); Swin stages of detection code (MSCRF):
            # (tokens, H, W, downsampled tokens, H/2, W/2), whose two ints are the grid of the tokens
            if not output or not isinstance(output[0], Tensor):
                raise ValueError(f"block {position} returned a tuple whose first element is not a tensor")
            crops, crop_sizes = [output[0]], [sizes[-1] if sizes else None]
            if len(output) >= 3 and all(_positive_int(v) for v in output[1:3]):
                stated = (int(output[1]), int(output[2]))
        elif isinstance(output, Tensor):
            crops, crop_sizes = [output], [sizes[-1] if sizes else None]
        else:
            raise ValueError(
                f"block {position} returned {type(output).__name__}; FeatureTap understands a tensor, a tuple whose "
                "first element is the hidden states, or a list of tensors"
            )
        maps = [
            self._tensor_to_map(position, t, size, stated, explicit) for t, size in zip(crops, crop_sizes, strict=True)
        ]
        if len(maps) == 1:
            return maps[0]
        if len({tuple(m.shape[1:]) for m in maps}) > 1:
            raise ValueError(
                f"block {position} processed {len(maps)} crops of different sizes in one forward; call the model "
                "once per crop size"
            )
        return torch.cat(maps)

    def _tensor_to_map(
        self,
        position: int,
        tokens: Tensor,
        size: tuple[int, int] | None,
        stated: tuple[int, int] | None = None,
        explicit: bool = False,
    ) -> Tensor:
        if tokens.ndim == 4:
            if self.norm:
                raise ValueError(f"norm=True applies to tokens, but block {position} returned a 4-D map")
            return self._nchw(position, tokens)
        if tokens.ndim != 3:
            raise ValueError(
                f"block {position} returned a {tokens.ndim}-D tensor {tuple(tokens.shape)}; expected tokens "
                "(B, N, C) or a map (B, C, H, W)"
            )
        if stated is not None and tokens.shape[1] == stated[0] * stated[1]:
            grid, prefix = stated, 0
        else:
            if size is None:
                where = (
                    "image_size was not given" if explicit else
                    f"no (B, C, H, W) image reached {type(self._input_module).__name__}"
                )  # fmt: skip
                raise ValueError(f"cannot reshape the tokens of block {position}: {where}, so the grid is unknown")
            if self.patch_size is None and self._strides is None and self.kind not in ("hierarchical", "explicit"):
                raise ValueError(
                    f"cannot reshape the tokens of block {position}: the patch size of {type(self.model).__name__} "
                    f"is unknown; pass {self._hint('patch_size')}"
                )
            grid, prefix = self._grid(position, tokens.shape[1], size, explicit)
        if self._norm_module is not None:
            tokens = self._norm_module(tokens[:, prefix:])
            prefix = 0
        return tokens_to_map(tokens, grid, prefix_tokens=prefix)

    def _nchw(self, position: int, output: Tensor) -> Tensor:
        """A 4-D block output as (B, C, H, W): NHWC stages (timm Swin) are permuted (a view, no copy)."""
        width, layout = self._block_widths[position], self.layout
        if layout is None and width is not None:
            if output.shape[1] == width:
                layout = "NCHW"
            elif output.shape[-1] == width:
                layout = "NHWC"
        layout = layout or "NCHW"
        channels = output.shape[1] if layout == "NCHW" else output.shape[-1]
        if width is not None and channels != width and self._width_is_stated(position):
            raise ValueError(
                f"block {position} returned {tuple(output.shape)}, read as {layout}: {channels} channels, but its "
                f"width is {width} (feature_info); pass {self._hint('layout')} 'NCHW' or 'NHWC'"
            )
        return output.permute(0, 3, 1, 2) if layout == "NHWC" else output

    def _width_is_stated(self, position: int) -> bool:
        """Whether the width of block ``position`` is the model's own statement (timm ``feature_info``) rather than
        a reading of attributes, which may be wrong (HierarchicalSupervision checks those against the output)."""
        return position in self.layers and self.width_sources[self.layers.index(position)] == "feature_info"

    def _grid(self, position: int, count: int, size: tuple[int, int], explicit: bool) -> tuple[tuple[int, int], int]:
        key = (position, count, size, explicit)
        found = self._grids.get(key)
        if found is None:
            found = self._find_grid(position, count, size, explicit)
            if len(self._grids) > 256:  # input sizes are few in practice; keep the cache bounded anyway
                self._grids.clear()
            self._grids[key] = found
        return found

    def _find_grid(
        self, position: int, count: int, size: tuple[int, int], explicit: bool
    ) -> tuple[tuple[int, int], int]:
        """The token grid of block ``position`` for an input of ``size``, and its prefix token count.

        Tried in order: the stride given for the block (``strides=``); the patch grid (floor, then ceil for
        dynamically padded inputs), for a ViT with the model's prefix count or whatever exceeds the grid; for
        hierarchical encoders (and explicit blocks), the strides ``patch * 2^k`` (k = 1..6) of stages that halve
        their grid. Except for a ViT's patch grid, the prefix must be exactly the model's count (or none), so that
        dropped tokens are never mistaken for a coarser grid plus a prefix.
        """
        height, width = size
        known = self.prefix_tokens
        exact = [known] if known is not None else [0]
        if explicit and 0 not in exact:
            exact.append(0)  # tokens extracted by the user may come without their prefix (dinov3 reshape=False)
        loose = exact if explicit and known is not None else ([known] if known is not None else [None])

        def fits(grid: tuple[int, int], prefixes: list[int | None]) -> int | None:
            if grid[0] <= 0 or grid[1] <= 0:
                return None
            for wanted in prefixes:
                prefix = count - grid[0] * grid[1] if wanted is None else wanted
                if prefix >= 0 and prefix + grid[0] * grid[1] == count:
                    return prefix
            return None

        def grids(stride: tuple[int, int]) -> list[tuple[int, int]]:
            floor = (height // stride[0], width // stride[1])
            ceil = (math.ceil(height / stride[0]), math.ceil(width / stride[1]))  # timm dynamic_img_pad
            return list(dict.fromkeys((floor, ceil)))

        if self._strides is not None:
            candidates = [(self._strides[position], exact)]
        else:
            patch_prefixes = exact if self.kind == "hierarchical" else loose
            candidates = [(self.patch_size, patch_prefixes)] if self.patch_size is not None else []
            if self.kind in ("hierarchical", "explicit"):
                base = self.patch_size or (1, 1)
                first = 1 if self.patch_size is not None else 0
                candidates += [((base[0] << k, base[1] << k), exact) for k in range(first, 7)]
        for stride, prefixes in candidates:
            for grid in grids(stride):
                prefix = fits(grid, prefixes)
                if prefix is not None:
                    return grid, prefix
        stride = self._strides[position] if self._strides is not None else self.patch_size
        if stride is None:
            described = f"no stride 2^k (k = 0..6) gives a grid of {count} tokens"
        else:
            floor = grids(stride)[0]
            expected = "?" if known is None else f"{known} + {floor[0]}*{floor[1]}"
            what = "stride" if self._strides is not None else "patch size"
            described = (
                f"a {height}x{width} input with {what} {stride[0]}x{stride[1]} gives a {floor[0]}x{floor[1]} grid "
                f"({expected} tokens with the prefix)"
            )
            if self.kind in ("hierarchical", "explicit") and self._strides is None:
                described += ", and no stride patch * 2^k (k = 1..6) fits either"
        raise ValueError(
            f"block {position} output {count} tokens, but {described}; pass the right {self._hint('patch_size')} / "
            f"{self._hint('prefix_tokens')}, {self._hint('strides')} (one stride per block, for stages with "
            "grids of their own), or disable token dropping (patch dropout) for distillation"
        )

    # ---------------------------------------------------------------------------------------------------------------
    def remove(self) -> None:
        """Take every hook off the model and drop the captures; the model is exactly as before."""
        for handle in self._handles:
            handle.remove()
        self._handles = []
        self.clear()

    @property
    def removed(self) -> bool:
        return not self._handles

    def __enter__(self) -> FeatureTap:
        return self

    def __getstate__(self) -> None:
        raise TypeError(
            "a FeatureTap cannot be pickled or copied (its hooks belong to one model); pickle the model (its hooks "
            "become inert) or HierarchicalSupervision (which re-attaches its taps), or make a new FeatureTap"
        )

    def __exit__(self, *exc: object) -> None:
        self.remove()

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}({type(self.model).__name__}, kind={self.kind!r}, layers={list(self.layers)}, "
            f"prefix_tokens={self.prefix_tokens}, patch_size={self.patch_size}, norm={self.norm}, "
            f"grad_only={self.grad_only}, enabled={self.enabled})"
        )
