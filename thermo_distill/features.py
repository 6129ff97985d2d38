"""FeatureTap: read the patch-token maps of a vision encoder's blocks with forward hooks, paper Eq. 1.

The paper supervises every encoder layer: the output tokens of block ``l`` lose their class and register tokens
and are reshaped to a ``(C, H, W)`` map (Eq. 1). :class:`FeatureTap` does that for an encoder that a training loop
already runs: it hooks the blocks, so the model's own forward (``model(x)``, ``forward_features``,
``forward_intermediates``, ``get_intermediate_layers``...) is all it takes, and nothing about the model changes.

A tap is three pieces, each in its own module:

- *what the encoder looks like*: an :class:`~thermo_distill.EncoderLayout` (blocks, widths, prefix tokens, patch
  size, strides, channel order), found by discovery (``thermo_distill._discovery``) or declared by the user
  (``encoder_layout=``, or the single options ``blocks=``, ``prefix_tokens=``...);
- *the capture* (here): hooks on the patch embedding and the blocks, and the records they fill;
- *the conversion* of what a block returned to a ``(B, C, H, W)`` map (``thermo_distill._conversion``), on the
  captured outputs at :meth:`FeatureTap.pop` and on outputs a user extracted (:meth:`FeatureTap.maps_from`).

How the capture works (and why):

- A capture starts when the patch embedding runs (a forward pre-hook, which also reads the image size for the
  grid) and collects each hooked block's output by reference (no copy, no work in the hook: the autograd graph
  keeps these tensors anyway). Conversion to maps happens in :meth:`pop`. Several forwards before one :meth:`pop`
  are concatenated along the batch, in order.
- Hooks that fire during the backward pass (the recompute of activation checkpointing) are ignored, so nothing
  is stored twice; with ``grad_only=True`` forwards run without grad (validation under ``torch.no_grad()``) are
  not captured; with ``enabled=False`` nothing is captured outside :meth:`capturing`.
- A block output modified in place after it was captured, a block run twice in one forward, or a forward that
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

from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import Any

import torch
from torch import Tensor, nn

from ._capture import Capture
from ._conversion import MapConverter
from ._discovery import EncoderLayout, declare, discover, option_hint
from ._pairing import select_layers
from ._runtime import HOOK_DICTS, drop_hook_entries

__all__ = ["FeatureTap", "EncoderLayout", "live_taps", "unwrap_model"]


class _InertHook:
    """What a tap's hook becomes in a pickled or deep-copied model: nothing, then removed at its first call."""

    def __call__(self, module: nn.Module, *rest: Any) -> None:
        drop_hook_entries(module, lambda hook: isinstance(hook, _InertHook))


class _TapHook:
    """A :class:`FeatureTap` hook: a module-level callable, so the hooked model stays picklable; pickled or copied
    it becomes an :class:`_InertHook` (a copy of the model must never write into this tap)."""

    __slots__ = ("tap", "kind", "position")

    def __init__(self, tap: FeatureTap, kind: str, position: int = -1) -> None:
        self.tap, self.kind, self.position = tap, kind, position

    def __call__(self, module: nn.Module, *rest: Any) -> Any:
        capture = self.tap._capture
        if self.kind == "input":  # (module, args, kwargs)
            return capture.on_input(*rest)
        if self.kind == "block":  # (module, args, output)
            return capture.on_block(self.position, rest[-1])
        return capture.on_exit(rest[-1])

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
        for name in HOOK_DICTS:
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


class FeatureTap:
    """Forward hooks that capture the patch-token maps of chosen blocks of a ViT (or the maps of CNN stages).

    Detects timm ``VisionTransformer`` (incl. ``*_reg4_*``) and ``Eva`` (``vit_*_patch16_dinov3*``), Hugging Face
    ``Dinov2Model``/``Dinov2WithRegistersModel``/``DINOv3ViTModel``, facebookresearch/dinov3
    ``DinoVisionTransformer``, hierarchical encoders (timm Swin/ConvNeXt/Twins/Hiera, HF Swin/Swinv2/PvtV2/Hiera,
    ``layers``/``stages`` of other code), and any module with a ``blocks`` ModuleList; ``DistributedDataParallel`` and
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
            ``get_intermediate_layers`` does by default; ``False`` gives the raw block outputs. The hooks apply it
            inside the forward (so an FSDP2-sharded model's norm has its parameters whole, whatever its
            ``reshard_after_forward``).
        grad_only: capture only forwards run with grad enabled (nothing under ``torch.no_grad()`` or
            ``torch.inference_mode()``).
        enabled: capture at all; ``False`` captures only inside ``with tap.capturing():``.
        max_pending: most forwards kept between two :meth:`pop` calls; the oldest is dropped (with a warning)
            beyond it.
        layout: ``"NCHW"`` or ``"NHWC"``: the layout of 4-D block outputs (hierarchical encoders, CNN stages; not of
            the maps passed to :meth:`maps_from`, which take their own ``layout``);
            default: the model's ``output_fmt`` (timm Swin: NHWC), else read from each output's shape and the
            block's width (``feature_info``), else NCHW.
        strides: the grid of token outputs ``(B, N, C)`` whose grid is not the patch grid, as the stride of each
            block (an int for every block, or one int or (h, w) per block): block ``i`` of an ``H x W`` input has an
            ``H / s_i x W / s_i`` grid (floor or ceil). Rarely needed: a stage that returns its grid (MSCRF's Swin
            returns ``(tokens, H, W, ...)``) gives it, and the strides ``patch * 2^k`` of stages that halve their
            grid are tried for hierarchical encoders.
        options_name: the argument that holds these options where the caller wrote them, for error messages
            (``HierarchicalSupervision`` passes ``"student_options"``/``"teacher_options"``); None: ``blocks=``.
        encoder_layout: an :class:`~thermo_distill.EncoderLayout` declaring what the encoder looks like (a
            complete one, e.g. another tap's ``encoder_layout``, replaces discovery; its None fields are
            discovered); the single options above, where given, take the place of its fields.
        attach: hook the model (default). ``False``: no hooks, for :meth:`maps_from` alone (``removed`` is True).

    Attributes:
        model: the unwrapped model; ``blocks``; ``layers``: the non-negative indices; ``depth``: number of blocks;
        ``encoder_layout``: the complete :class:`~thermo_distill.EncoderLayout` (``print`` it: one line);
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
        encoder_layout: EncoderLayout | None = None,
        attach: bool = True,
    ) -> None:
        self.options_name = options_name
        if isinstance(max_pending, bool) or not isinstance(max_pending, int) or max_pending < 1:
            raise ValueError(f"max_pending must be a positive int, got {max_pending!r}")
        self.max_pending = max_pending
        self.model = unwrap_model(model)
        declared = declare(
            encoder_layout, blocks=blocks, prefix_tokens=prefix_tokens, patch_size=patch_size, layout=layout,
            strides=strides,
        )  # fmt: skip
        self.encoder_layout, found = discover(self.model, declared, option_hint(options_name))
        self.blocks: tuple[nn.Module, ...] = found
        self.depth = len(found)
        self.layers: tuple[int, ...] = select_layers(layers, self.depth, type(self.model).__name__)
        self.norm = bool(norm)
        norm_module = self._norm_module()
        entry = self.model.get_submodule(self.encoder_layout.input_module)
        self.converter = MapConverter(
            type(self.model).__name__, self.encoder_layout, norm_module, option_hint(options_name), type(entry).__name__
        )
        self._capture = Capture(
            type(self.model).__name__, self.layers, max_pending, grad_only=bool(grad_only), enabled=bool(enabled),
            at_capture=self.converter.normed if self.norm else None,
        )  # fmt: skip
        self._handles: list[Any] = []
        if not attach:
            return
        for module in self.model.modules():  # hooks of a copied/unpickled tap: inert, cleared now
            drop_hook_entries(module, lambda hook: isinstance(hook, _InertHook))
        self._handles.append(entry.register_forward_pre_hook(_TapHook(self, "input"), with_kwargs=True))
        captured = set(self.layers)
        for position, block in enumerate(self.blocks):
            # always_call: the hook also runs when the block raises (output None): that forward's record is dropped.
            kind = "block" if position in captured else "exit"
            self._handles.append(block.register_forward_hook(_TapHook(self, kind, position), always_call=True))
        for module in dict.fromkeys((entry, self.model)):
            self._handles.append(module.register_forward_hook(_TapHook(self, "exit"), always_call=True))

    def _norm_module(self) -> nn.Module | None:
        if not self.norm:
            return None
        if self.encoder_layout.norm is None:
            raise ValueError(f"norm=True but {type(self.model).__name__} has no final norm (`norm` or `layernorm`)")
        return self.model.get_submodule(self.encoder_layout.norm)

    # What discovery found, per layer where the wrapper reads it per layer.
    kind = property(lambda self: self.encoder_layout.kind)
    prefix_tokens = property(lambda self: self.encoder_layout.prefix_tokens)
    patch_size = property(lambda self: self.encoder_layout.patch_size)
    layout = property(lambda self: self.encoder_layout.layout)
    widths = property(lambda self: tuple(self.encoder_layout.widths[i] for i in self.layers))
    width_sources = property(lambda self: tuple(self.encoder_layout.width_sources[i] for i in self.layers))

    @property
    def enabled(self) -> bool:
        return self._capture.enabled

    @enabled.setter
    def enabled(self, value: bool) -> None:
        self._capture.enabled = bool(value)

    @property
    def grad_only(self) -> bool:
        return self._capture.grad_only

    @property
    def width(self) -> int | None:
        if self.kind == "hierarchical":  # one width when every captured stage has the same
            widths = set(self.widths)
            return widths.pop() if len(widths) == 1 else None
        return self.encoder_layout.width

    # ---------------------------------------------------------------------------------------------------------------
    @property
    def pending(self) -> int:
        """Number of forwards captured since the last :meth:`pop` / :meth:`clear`."""
        return len(self._capture.records)

    def clear(self) -> None:
        """Drop everything captured so far."""
        self._capture.clear()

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
        capture = self._capture
        records, orphans = capture.records, capture.orphans
        capture.clear()
        if not records:
            hint = " with grad enabled (forwards under torch.no_grad() are not captured)" if self.grad_only else ""
            if orphans:
                hint += (
                    f". Its blocks did run ({orphans} calls) but no image entered {self.converter.entry_name} with "
                    "capture enabled, which is where a capture starts: do not run the patch embedding under "
                    "no_grad, and do not call the blocks directly"
                )
            raise RuntimeError(
                f"FeatureTap on {type(self.model).__name__} captured nothing: run the model on an image first{hint}"
            )
        for number, record in enumerate(records):
            capture.check(number, record)
        per_record = [self._record_maps(record) for record in records]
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

    def _record_maps(self, record: dict) -> list[Tensor]:
        # with norm, the outputs normed inside the forward (where an FSDP2 owner's parameters are whole)
        outputs, sizes, normed = record["outputs"], record["sizes"], self.norm
        if normed:
            outputs = record["computed"]
        converted = {p: self.converter.to_map(p, outputs[p], sizes, normed=normed) for p in set(self.layers)}
        return [converted[position] for position in self.layers]

    def maps_from(
        self, outputs: Sequence[Any], image_size: int | tuple[int, int] | None = None, *, layout: str | None = None
    ) -> list[Tensor]:
        """The ``(B, C, H, W)`` maps of block outputs you extracted yourself, converted as :meth:`pop` converts the
        captured ones (prefix tokens dropped, the grid, ``norm``): one entry per element of ``layers``, in that
        order. Nothing is captured or released; the hooks need not be attached.

        Each entry may be a map ``(B, C, H, W)`` (``(B, H, W, C)`` with ``layout="NHWC"``: the layout of the maps
        passed, which is that of where they came from, not the blocks' ``encoder_layout.layout``: timm
        ``forward_intermediates`` returns NCHW also for timm Swin, whose blocks are NHWC), tokens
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
        return self.converter.maps_from(self.layers, outputs, image_size, layout)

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
