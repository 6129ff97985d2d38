"""Block outputs to ``(B, C, H, W)`` maps (paper Eq. 1), from an encoder's :class:`~thermo_distill.EncoderLayout`: no
hooks, no capture; used on what the hooks captured and on what a user extracted (the explicit path).

What a block may return and how it is read:

- tokens ``(B, P + H*W, C)``: the ``P`` prefix tokens (class, registers) are dropped and the patch tokens reshaped in
  raster order on the grid of the image size (floor, then ceil for dynamically padded inputs) and the patch size;
  for hierarchical encoders the strides ``patch * 2^k`` of stages that halve their grid, or the declared
  ``strides``; with ``norm``, the model's final norm is applied to the patch tokens first (on the hook path inside
  the forward, by :meth:`MapConverter.normed`, where an FSDP2-sharded owner has gathered its parameters whole);
- tokens of an encoder whose layout holds them in another order than raster (``token_order="mask-unit"``: Hiera)
  are refused, with the way to pass maps in place (the explicit path): a reshape would put their values in the
  wrong places;
- a 4-D map captured from a block: ``(B, C, H, W)``, or ``(B, H, W, C)`` by the layout's channel order or, without
  one, by the shape against the block's width; permuted to NCHW (a view). A 4-D map the user extracted (the
  explicit path) is in the layout of where it came from, not of the blocks: ``(B, C, H, W)`` (timm
  ``forward_intermediates``, which permutes timm Swin's NHWC stages, dinov3 ``get_intermediate_layers``) unless
  the call says ``layout="NHWC"`` (HF Hiera's ``reshaped_hidden_states``);
- a tuple: its first element (older transformers layers; HF PvtV2's ``((tokens,), H, W)`` nests it once more),
  with the grid the block states when its next two elements are ints (the Swin stages of detection code, MSCRF's:
  ``(tokens, H, W, ...)``; PvtV2);
- a list (dinov3's multi-crop path): one map per crop, concatenated along the batch.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor, nn

from ._checks import int_pair, positive_int
from ._discovery import EncoderLayout, Hint
from ._distributed import is_sharded
from .functional import tokens_to_map

__all__ = ["MapConverter", "GridError"]

# Input sizes are few in practice; the grid cache is bounded anyway.
_GRID_CACHE = 256


class GridError(ValueError):
    """Tokens that fit no grid of the image size they were given (the caller may know why: another image size)."""


class MapConverter:
    """Converts the outputs of an encoder's blocks to maps by its layout (see the module docstring).

    Args:
        model_name: the encoder's class name, for messages.
        layout: the encoder's complete :class:`~thermo_distill.EncoderLayout`.
        norm: the final norm applied to token outputs, or None.
        hint: how messages name an option (``patch_size=`` or ``student_options={"patch_size": ...}``).
        entry_name: the class name of the module the image enters, for messages.
    """

    def __init__(
        self, model_name: str, layout: EncoderLayout, norm: nn.Module | None, hint: Hint, entry_name: str
    ) -> None:
        self.model_name, self.layout, self.norm, self.hint, self.entry_name = model_name, layout, norm, hint, entry_name
        self._grids: dict[tuple, tuple[tuple[int, int], int]] = {}  # (block, tokens, input size) -> (grid, prefix)

    def maps_from(
        self, layers: Sequence[int], outputs: Any, image_size: Any, layout: str | None = None
    ) -> list[Tensor]:
        """The maps of ``outputs`` extracted by the user, one per entry of ``layers``; 4-D ones in ``layout``
        (None: ``"NCHW"``, what ``forward_intermediates`` returns), never in the blocks' layout."""
        if layout not in (None, "NCHW", "NHWC"):
            raise ValueError(f"layout must be 'NCHW' or 'NHWC' (the layout of the 4-D maps passed), got {layout!r}")
        if isinstance(outputs, Tensor) or not isinstance(outputs, Sequence):
            raise TypeError(
                f"outputs must be a sequence of tensors, one per entry of layers {list(layers)}, got "
                f"{type(outputs).__name__}"
            )
        if len(outputs) != len(layers):
            raise ValueError(
                f"expected {len(layers)} outputs, one per entry of layers {list(layers)} in that order, got "
                f"{len(outputs)}"
            )
        sizes = [] if image_size is None else [int_pair(image_size, "image_size")]
        return [
            self.to_map(position, output, sizes, explicit=layout or "NCHW")
            for position, output in zip(layers, outputs, strict=True)
        ]

    def normed(self, output: Any) -> Any:
        """``output`` (a block's, as it returned it) with the final norm applied to its tokens ``(B, N, C)``: all of
        them, prefix included, which for the per-token norms of ViTs (LayerNorm, RMSNorm) gives the patch tokens
        exactly what norming them alone gives. Called by the tap's block hook, inside the model's forward: there an
        FSDP2 owner of the norm has its parameters whole whatever its ``reshard_after_forward`` (after the forward
        they are shards, DTensors, and the norm fails with "mixed torch.Tensor and DTensor"). Maps (4-D) are
        left as they are (:meth:`to_map` refuses them with ``norm``)."""
        if self.norm is None:
            return output
        if isinstance(output, Tensor):
            return self.norm(output) if output.ndim == 3 else output
        if isinstance(output, list):
            return [self.normed(t) for t in output]
        if isinstance(output, tuple) and output and isinstance(output[0], (Tensor, tuple)):
            return (self.normed(output[0]), *output[1:])  # a tuple nested once more: HF PvtV2's ((tokens,), H, W)
        return output  # to_map says what it cannot read

    def to_map(
        self,
        position: int,
        output: Any,
        sizes: list[tuple[int, int]],
        explicit: str | None = None,
        normed: bool = False,
    ) -> Tensor:
        """The map of block ``position``'s ``output`` for images of ``sizes`` (one per crop; the last for one);
        ``explicit``: the layout of a 4-D output the user extracted (None: a captured block output); ``normed``: the
        final norm was applied already (:meth:`normed`)."""
        stated = None
        if isinstance(output, list):  # dinov3 list path: one tensor per crop
            crops = output
            if not all(isinstance(t, Tensor) for t in crops):
                raise ValueError(f"block {position} returned a list that is not all tensors")
            crop_sizes = sizes[-len(crops) :] if len(sizes) >= len(crops) else [None] * len(crops)
        elif isinstance(output, tuple):
            # older transformers layers: (hidden_states, attentions, ...); Swin stages of detection code (MSCRF):
            # (tokens, H, W, downsampled tokens, H/2, W/2), whose two ints are the grid of the tokens
            head = output[0] if output else None
            if isinstance(head, (tuple, list)) and head and isinstance(head[0], Tensor):
                head = head[0]  # HF PvtV2: ((tokens, [attentions]), H, W)
            if not isinstance(head, Tensor):
                raise ValueError(
                    f"block {position} returned a tuple whose first element is "
                    f"{type(head).__name__ if output else 'missing'}, not a tensor (or a tuple starting with one); "
                    f"pass {self.hint('blocks')} modules that return their tokens or maps (e.g. the blocks inside "
                    "that stage)"
                )
            crops, crop_sizes = [head], [sizes[-1] if sizes else None]
            if len(output) >= 3 and all(positive_int(v) for v in output[1:3]):
                stated = (int(output[1]), int(output[2]))
        elif isinstance(output, Tensor):
            crops, crop_sizes = [output], [sizes[-1] if sizes else None]
        else:
            raise ValueError(
                f"block {position} returned {type(output).__name__}; FeatureTap understands a tensor, a tuple whose "
                "first element is the hidden states, or a list of tensors"
            )
        maps = [
            self._tensor_to_map(position, t, size, stated, explicit, normed)
            for t, size in zip(crops, crop_sizes, strict=True)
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
        stated: tuple[int, int] | None,
        explicit: str | None,
        normed: bool = False,
    ) -> Tensor:
        if tokens.ndim == 4:
            if self.norm is not None:
                raise ValueError(f"norm=True applies to tokens, but block {position} returned a 4-D map")
            return self._nchw(position, tokens) if explicit is None else self._explicit_nchw(position, tokens, explicit)
        if tokens.ndim != 3:
            raise ValueError(
                f"block {position} returned a {tokens.ndim}-D tensor {tuple(tokens.shape)}; expected tokens "
                "(B, N, C) or a map (B, C, H, W)"
            )
        layout = self.layout
        if layout.token_order not in (None, "raster"):
            self._refuse_token_order(position, explicit is not None)
        if stated is not None and tokens.shape[1] == stated[0] * stated[1]:
            grid, prefix = stated, 0
        else:
            if size is None:
                where = (
                    "image_size was not given"
                    if explicit is not None
                    else f"no (B, C, H, W) image reached {self.entry_name}"
                )
                raise ValueError(f"cannot reshape the tokens of block {position}: {where}, so the grid is unknown")
            if layout.patch_size is None and layout.strides is None and layout.kind not in ("hierarchical", "explicit"):
                raise ValueError(
                    f"cannot reshape the tokens of block {position}: the patch size of {self.model_name} is unknown; "
                    f"pass {self.hint('patch_size')}"
                )
            grid, prefix = self._grid(position, tokens.shape[1], size, explicit is not None)
        if self.norm is not None and not normed:
            if is_sharded(self.norm):
                raise ValueError(
                    f"norm=True (token_norm=True): the final norm of {self.model_name} holds FSDP2-sharded parameters "
                    "(DTensors) outside its forward, so the tokens of block "
                    f"{position} passed here cannot be normed; pass them normed already (timm "
                    "forward_intermediates(norm=True), dinov3 get_intermediate_layers(norm=True)) to a wrapper built "
                    "with token_norm=False, or let the hooks capture them (they apply the norm inside the forward)"
                )
            tokens = self.norm(tokens[:, prefix:])
            prefix = 0
        return tokens_to_map(tokens, grid, prefix_tokens=prefix)

    def _nchw(self, position: int, output: Tensor) -> Tensor:
        """A 4-D block output as (B, C, H, W): NHWC stages (timm Swin) are permuted (a view, no copy)."""
        width, layout = self.layout.widths[position], self.layout.layout
        if layout is None and width is not None:
            if output.shape[1] == width:
                layout = "NCHW"
            elif output.shape[-1] == width:
                layout = "NHWC"
        layout = layout or "NCHW"
        channels = output.shape[1] if layout == "NCHW" else output.shape[-1]
        # feature_info is the model's own statement of a width; other readings may be wrong (the wrapper checks
        # those against the output), so only it contradicts the channel order
        if width is not None and channels != width and self.layout.width_sources[position] == "feature_info":
            raise ValueError(
                f"block {position} returned {tuple(output.shape)}, read as {layout}: {channels} channels, but its "
                f"width is {width} (feature_info); pass {self.hint('layout')} 'NCHW' or 'NHWC'"
            )
        return output.permute(0, 3, 1, 2) if layout == "NHWC" else output

    def _refuse_token_order(self, position: int, explicit: bool) -> None:
        where = "were passed as tokens" if explicit else "returned tokens"
        raise ValueError(
            f"block {position} of {self.model_name} {where} in {self.layout.token_order} order (Hiera unrolls its "
            "tokens into mask units; only the model's own reroll puts them back in place), so no reshape gives its "
            "map: the values would land in the wrong places. Pass maps in place through the explicit path: build "
            "HierarchicalSupervision(..., capture=False) and call hs(rgb, student_maps=maps), with timm "
            "maps = model.forward_intermediates(x, indices=list(hs.layers), intermediates_only=True) (NCHW), or "
            "Hugging Face out = model(x, output_hidden_states=True); maps = [out.reshaped_hidden_states[i + 1] for "
            "i in hs.layers] with hs(rgb, student_maps=maps, maps_layout='NHWC'). If this encoder's tokens are in "
            f"raster order, declare it with {self.hint('encoder_layout')} (an EncoderLayout(token_order='raster'))"
        )

    def _explicit_nchw(self, position: int, output: Tensor, layout: str) -> Tensor:
        """A 4-D map the user extracted, in the declared ``layout`` of its source, as (B, C, H, W). A map whose
        channels contradict the block's width where the other layout would fit is refused, naming ``layout``."""
        width = self.layout.widths[position]
        channels, other = (
            (output.shape[1], output.shape[-1]) if layout == "NCHW" else (output.shape[-1], output.shape[1])
        )
        if width is not None and channels != width and other == width:
            flip = "NHWC" if layout == "NCHW" else "NCHW"
            raise ValueError(
                f"the map for block {position} is {tuple(output.shape)}: read as {layout} (the layout of the maps "
                f"passed, {'by default' if layout == 'NCHW' else 'as declared'}) it has {channels} channels, but the "
                f"block is {width} wide, which its {flip} reading gives; if the maps are {flip}, pass "
                f"maps_layout={flip!r} to hs(rgb, student_maps=...) (layout={flip!r} to FeatureTap.maps_from)"
            )
        return output.permute(0, 3, 1, 2) if layout == "NHWC" else output

    def _grid(self, position: int, count: int, size: tuple[int, int], explicit: bool) -> tuple[tuple[int, int], int]:
        key = (position, count, size, explicit)
        found = self._grids.get(key)
        if found is None:
            found = self._find_grid(position, count, size, explicit)
            if len(self._grids) > _GRID_CACHE:
                self._grids.clear()
            self._grids[key] = found
        return found

    def _find_grid(
        self, position: int, count: int, size: tuple[int, int], explicit: bool
    ) -> tuple[tuple[int, int], int]:
        """The token grid of block ``position`` for an input of ``size``, and its prefix token count.

        Tried in order: the stride given for the block (``strides``); the patch grid (floor, then ceil for
        dynamically padded inputs), for a ViT with the model's prefix count or whatever exceeds the grid; for
        hierarchical encoders (and explicit blocks), the strides ``patch * 2^k`` (k = 1..6) of stages that halve
        their grid. Except for a ViT's patch grid, the prefix must be exactly the model's count (or none), so that
        dropped tokens are never mistaken for a coarser grid plus a prefix.
        """
        layout, hint = self.layout, self.hint
        height, width = size
        known = layout.prefix_tokens
        exact = [known] if known is not None else [0]
        if explicit and 0 not in exact:
            exact.append(0)  # tokens extracted by the user may come without their prefix (dinov3 reshape=False)
        loose = exact if explicit and known is not None else ([known] if known is not None else [None])
        staged = layout.kind in ("hierarchical", "explicit")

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

        if layout.strides is not None:
            candidates = [(layout.strides[position], exact)]
        else:
            patch_prefixes = exact if layout.kind == "hierarchical" else loose
            candidates = [(layout.patch_size, patch_prefixes)] if layout.patch_size is not None else []
            if staged:
                base = layout.patch_size or (1, 1)
                first = 1 if layout.patch_size is not None else 0
                candidates += [((base[0] << k, base[1] << k), exact) for k in range(first, 7)]
        for stride, prefixes in candidates:
            for grid in grids(stride):
                prefix = fits(grid, prefixes)
                if prefix is not None:
                    return grid, prefix
        stride = layout.strides[position] if layout.strides is not None else layout.patch_size
        if stride is None:
            described = f"no stride 2^k (k = 0..6) gives a grid of {count} tokens"
        else:
            floor = grids(stride)[0]
            expected = "?" if known is None else f"{known} + {floor[0]}*{floor[1]}"
            what = "stride" if layout.strides is not None else "patch size"
            described = (
                f"a {height}x{width} input with {what} {stride[0]}x{stride[1]} gives a {floor[0]}x{floor[1]} grid "
                f"({expected} tokens with the prefix)"
            )
            if staged and layout.strides is None:
                described += ", and no stride patch * 2^k (k = 1..6) fits either"
        raise GridError(
            f"block {position} output {count} tokens, but {described}; pass the right {hint('patch_size')} / "
            f"{hint('prefix_tokens')}, {hint('strides')} (one stride per block, for stages with grids of their "
            "own), or disable token dropping (patch dropout) for distillation"
        )
