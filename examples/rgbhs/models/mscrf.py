"""Reference MSCRF-style thermal depth models with a timm ViT encoder (monocular and stereo).

MSCRF (Shin & Park, CVPR 2023) is a NeWCRF decoder (Yuan et al., CVPR 2022) on a Swin encoder; RGB-HS replaces the
encoder by a DINOv3 ViT. This file builds that network from public descriptions (``shared/MS2.md``):

- **Encoder**: a plain timm ViT in ``model.encoder`` (default ``vit_base_patch16_dinov3``, random weights unless
  ``weights=`` or ``pretrained=True``), so that ``HierarchicalSupervision(teacher, model.encoder)`` can hook
  ``model.encoder.blocks``. One forward runs **every** block exactly once (``forward_intermediates`` without
  ``stop_early``), also those after the last block the decoder reads, so hooks see all L layers.
- **Features**: the patch tokens of four blocks (default ``[2, 5, 8, 11]`` for 12 blocks, ``[4, 11, 17, 23]``
  for 24, as the DINOv3 depth heads), after the encoder's final norm (as DINOv2/v3 ``get_intermediate_layers(...,
  norm=True)``), prefix tokens dropped, reshaped to ``(B, C, H/16, W/16)``; reassembled DPT-style: a 1x1 conv then
  ConvTranspose 4x, ConvTranspose 2x, identity, 3x3 stride-2 conv -> strides 4, 8, 16, 32.
- **Decoder**: a pyramid pooling module (scales 1, 2, 3, 6) on stride 32, then four NeWCRF stages from 1/32 to
  1/4 (embed dims 1024/512/256/128, heads 32/16/8/4, window 7): each a window block and a shifted-window block of
  window attention whose queries and keys come from the encoder feature and values from the coarser level
  (the PPM output, then ``PixelShuffle(2)`` of the previous stage, so value dims are 512/256/128/64).
  Feature maps whose size is not a multiple of the window are padded; padded positions are masked out as keys.
- **Mono head** (:class:`MSCRF`): 3x3 conv -> sigmoid -> bilinear to the input size (x4) -> times ``max_depth``.
  ``forward(x)`` returns the depth tensor ``(B, 1, H, W)`` in metres. Loss: :func:`silog_loss`.
- **Stereo** (:class:`MSCRFStereo`, MSCRF's stereo network): encoder and decoder shared by both views; one encoder
  call on ``torch.cat([left, right])`` (left first, so hooks capture both views); at each scale an L1 cost volume
  (:func:`build_cost_volume`) with ``max_disp / stride`` bins (6, 12, 24, 48 for 192) joins the CRF input: at 1/32
  concatenated to the values (as MSCRF), at 1/16, 1/8, 1/4 to the query/key input. A disparity head per scale
  (conv-norm-ReLU-conv) gives learned logits over the bins; softmax and expectation (:func:`soft_argmin`) give the
  disparity in that scale's pixels, upsampled bilinearly to the input size and multiplied by the upsampling
  factor. The mono path of the same network uses left-left volumes.
  **Deviation** (``matching_features="stem"``, the default): the volumes compare the maps of a small
  convolutional :class:`MatchingStem` on the thermal images (shared by both views) instead of the reassembled ViT
  features, and the finest head also reads a stride-2 volume (2-px steps) through three conv layers
  (``fine_volume_layers``). MSCRF's Swin features keep stride-4 detail natively; ViT features reassembled from a
  16-px token grid do not follow an image shift below a patch, where most disparities lie (``docs/ms2.md`` has
  the measurements). ``matching_features="encoder"`` is MSCRF's design literally (the 1/32 volume from the PPM
  outputs, the others from the reassembled encoder features). ``forward(left, right, baseline, fx)`` returns a
  dict (see :meth:`MSCRFStereo.forward`); the loss is :func:`mono_stereo_loss` (``0.5 * mono + 1.0 * stereo``,
  each :func:`stereo_loss`: smooth-L1 on disparity, weights 0.5/0.5/0.7/1.0).

Everything is configurable through :class:`MSCRFConfig`; presets: ``"vit_s"``, ``"vit_b"`` (the default),
``"vit_l"`` (DINOv3 ViT-S/B/L at 256 x 640, max_disp 192) and ``"tiny"`` (a 4-block 64-dim ViT and a small
decoder at 64 x 160, max_disp 64, for tests and CPU runs). Input: ``(B, 3, H, W)`` (a 1-channel input is
repeated to 3), H and W multiples of 16.

Example:
    >>> import torch
    >>> model = MSCRF("tiny").eval()
    >>> model(torch.randn(2, 3, 64, 160)).shape
    torch.Size([2, 1, 64, 160])
    >>> stereo = MSCRFStereo("tiny").eval()
    >>> out = stereo(torch.randn(1, 3, 64, 160), torch.randn(1, 3, 64, 160), baseline=0.3, fx=97.0)
    >>> sorted(out)
    ['depth', 'disparities', 'disparity', 'mono_depth', 'mono_disparities', 'mono_disparity']
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from rgbhs.models.config import MSCRFConfig, build_encoder, default_layers, resolve_config
from rgbhs.models.crf import CRFStage, MatchingStem, PyramidPooling, Reassemble, conv_norm_relu
from rgbhs.models.stereo import build_cost_volume, disparity_to_depth, soft_argmin
from thermo_distill.weights import EncoderLoadReport, load_encoder_weights

logger = logging.getLogger(__name__)


class _MSCRFBase(nn.Module):
    """Encoder, reassembly, PPM and the CRF stages shared by :class:`MSCRF` and :class:`MSCRFStereo`."""

    _stereo = False

    def __init__(
        self,
        config: MSCRFConfig | str | None = None,
        *,
        weights: str | Path | None = None,
        pretrained: bool = False,
        **overrides: Any,
    ) -> None:
        super().__init__()
        config = resolve_config(config, overrides)
        if config.stereo != self._stereo:
            kind = "MSCRFStereo" if config.stereo else "MSCRF"
            raise ValueError(f"config.stereo={config.stereo} builds {kind}; use {kind} or build_mscrf(config)")
        if weights is not None and pretrained:
            raise ValueError(
                "pass either weights=PATH (a local checkpoint) or pretrained=True (timm download), not both"
            )
        self.config = config

        self.encoder = build_encoder(
            config.encoder, img_size=config.img_size, pretrained=pretrained, **config.encoder_kwargs
        )
        self.encoder_load_report: EncoderLoadReport | None = None
        if weights is not None:
            self.encoder_load_report = load_encoder_weights(self.encoder, weights)
        depth = len(self.encoder.blocks)
        layers = default_layers(depth) if config.layers is None else tuple(config.layers)
        layers = tuple(i + depth if i < 0 else i for i in layers)
        if not all(0 <= i < depth for i in layers) or list(layers) != sorted(set(layers)):
            raise ValueError(
                f"layers must be 4 strictly increasing block indices of the {depth}-block encoder, got {config.layers}"
            )
        self.layers: tuple[int, ...] = layers
        embed_dim = int(self.encoder.embed_dim)
        self.patch_size = int(self.encoder.patch_embed.patch_size[0])
        if config.feature_dims is None:
            dims = (max(embed_dim // 8, 1), max(embed_dim // 4, 1), max(embed_dim // 2, 1), embed_dim)
        else:
            dims = tuple(config.feature_dims)
        self.feature_dims: tuple[int, ...] = dims
        self.reassemble = Reassemble(embed_dim, dims)
        self.ppm = PyramidPooling(dims[3], config.ppm_channels, config.pool_scales, config.norm)

        bins = config.disparity_bins if self._stereo else (0, 0, 0, 0)
        # Stereo, as MSCRF: the 1/32 volume joins the values (PPM output), the others the query/key features.
        in_dims = [dims[3], dims[2] + bins[1], dims[1] + bins[2], dims[0] + bins[3]]
        v_dims = list(config.value_dims)
        v_dims[0] += bins[0]
        self.crf = nn.ModuleList(
            CRFStage(
                in_dims[i], v_dims[i], config.crf_dims[i], config.crf_heads[i], config.window_size, config.mlp_ratio
            )
            for i in range(4)
        )
        self.shuffle = nn.PixelShuffle(2)
        for module in self.crf.modules():  # Swin's init of the attention/MLP layers; convs keep PyTorch's
            if isinstance(module, nn.Linear):
                nn.init.trunc_normal_(module.weight, std=0.02)
                nn.init.zeros_(module.bias)

    def _check_input(self, x: Tensor, name: str) -> Tensor:
        if not isinstance(x, Tensor) or x.dim() != 4:
            shape = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
            raise ValueError(f"{name} must be a (B, 3, H, W) tensor, got {shape}")
        if not x.is_floating_point():
            raise ValueError(f"{name} must be floating point, got {x.dtype}")
        if x.shape[1] == 1:
            x = x.expand(-1, 3, -1, -1)  # a thermal image repeated to 3 channels, as MSCRF
        elif x.shape[1] != 3:
            raise ValueError(f"{name} must have 3 channels (or 1, repeated), got {tuple(x.shape)}")
        h, w = x.shape[-2:]
        if h % self.patch_size or w % self.patch_size:
            raise ValueError(
                f"{name}: H and W must be multiples of the patch size {self.patch_size}, got {tuple(x.shape)}"
            )
        return x

    def encode(self, x: Tensor) -> list[Tensor]:
        """(B, 3, H, W) -> four maps at strides 4, 8, 16, 32 with :attr:`feature_dims` channels.

        Runs every encoder block once (hooks on ``encoder.blocks`` see all of them).
        """
        maps = self.encoder.forward_intermediates(
            x, indices=list(self.layers), norm=self.config.encoder_norm, output_fmt="NCHW", intermediates_only=True
        )
        return self.reassemble(maps)


class MSCRF(_MSCRFBase):
    """Monocular MSCRF-style depth network (NeWCRF decoder on a timm ViT); see the module docstring.

    Args:
        config: an :class:`MSCRFConfig`, a preset name (``"vit_s"``, ``"vit_b"``, ``"vit_l"``, ``"tiny"``) or
            ``None`` (``"vit_b"``).
        weights: a local encoder checkpoint loaded with :func:`load_encoder_weights` (report in
            ``model.encoder_load_report``).
        pretrained: let timm download the encoder's pretrained weights (needs a network).
        **overrides: :class:`MSCRFConfig` fields replacing those of ``config``.

    Shape:
        ``forward(x)``: x (B, 3, H, W) (or (B, 1, H, W)), H and W multiples of 16 -> depth (B, 1, H, W) in
        ``(0, max_depth)`` metres, float32 (also under autocast). With ``norm="batch"`` training needs B >= 2.

    Example:
        >>> net = MSCRF("tiny", max_depth=50.0)
        >>> d = net(torch.randn(2, 3, 64, 160))
        >>> d.shape, bool(d.min() > 0), bool(d.max() < 50)
        (torch.Size([2, 1, 64, 160]), True, True)
    """

    def __init__(
        self,
        config: MSCRFConfig | str | None = None,
        *,
        weights: str | Path | None = None,
        pretrained: bool = False,
        **overrides: Any,
    ) -> None:
        super().__init__(config, weights=weights, pretrained=pretrained, **overrides)
        self.depth_head = nn.Conv2d(self.config.crf_dims[3], 1, 3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        x = self._check_input(x, "x")
        if self.training and self.config.norm == "batch" and x.shape[0] == 1:
            # PyTorch's own error ("Expected more than 1 value per channel") would not say why.
            raise ValueError(
                "MSCRF with norm='batch' cannot train on a batch of 1 image (the PPM's 1x1 pooling branch has a "
                "single value per channel): use batches of >= 2 per process (drop_last=True) or norm='group'"
            )
        f4, f8, f16, f32 = self.encode(x)
        e = self.crf[0](f32, self.ppm(f32))
        for i, feat in ((1, f16), (2, f8), (3, f4)):
            e = self.crf[i](feat, self.shuffle(e))
        # The head runs in float32 even under autocast: sigmoid * 80 in bfloat16 would be quantized to ~0.3 m.
        with torch.autocast(device_type=e.device.type, enabled=False):
            depth = torch.sigmoid(self.depth_head(e.float()))
            depth = F.interpolate(depth, size=x.shape[-2:], mode="bilinear", align_corners=False)
            return depth * self.config.max_depth


class DisparityHead(nn.Module):
    """Learned logits over ``bins`` disparities (conv-norm-ReLU-conv), read out by :func:`soft_argmin`.

    With ``fine_layers > 0`` the head also reads a fine cost volume (``fine_in`` channels at this head's
    resolution) through ``fine_layers`` conv-norm-ReLU layers of ``fine_dim`` channels, concatenated with its
    input before the logits.
    """

    def __init__(
        self, in_dim: int, bins: int, norm: str, *, fine_in: int = 0, fine_layers: int = 0, fine_dim: int = 32
    ) -> None:
        super().__init__()
        self.fine: nn.Sequential | None = None
        if fine_layers > 0:
            layers = [*conv_norm_relu(fine_in, fine_dim, 3, norm)]
            for _ in range(fine_layers - 1):
                layers += [*conv_norm_relu(fine_dim, fine_dim, 3, norm)]
            self.fine = nn.Sequential(*layers)
            in_dim += fine_dim
        self.logits = nn.Sequential(*conv_norm_relu(in_dim, in_dim, 3, norm), nn.Conv2d(in_dim, bins, 3, padding=1))

    def forward(self, x: Tensor, size: Sequence[int], fine_volume: Tensor | None = None) -> Tensor:
        """(B, C, h, w) -> disparity (B, 1, H, W) in input pixels (bins in units of this scale's pixels)."""
        if self.fine is not None:
            if fine_volume is None:
                raise ValueError("this disparity head reads a fine cost volume: pass fine_volume")
            x = torch.cat([x, self.fine(fine_volume)], dim=1)
        disp = soft_argmin(self.logits(x), dim=1)
        factor = size[-1] / disp.shape[-1]
        return F.interpolate(disp, size=tuple(size), mode="bilinear", align_corners=False) * factor


class MSCRFStereo(_MSCRFBase):
    """Stereo MSCRF-style network: shared encoder and decoder, cost volumes, disparity heads; see the module docs.

    Args: as :class:`MSCRF` (``stereo`` is set to True).

    Shape:
        ``forward(left, right, baseline, fx, *, with_mono=True)``: left, right (B, 3, H, W); baseline (m) and fx
        (px, of the resized image) floats or (B,) tensors. Returns a dict:

        - ``"disparity"``: (B, 1, H, W) the finest (1/4) head's disparity in input pixels;
        - ``"disparities"``: the four heads' disparities, coarse (1/32) to fine (1/4), each (B, 1, H, W);
        - ``"depth"``: ``disparity_to_depth(disparity, baseline, fx)`` clamped to ``[min_depth, max_depth]``;
        - with ``with_mono`` (the left-left path, needed by :func:`mono_stereo_loss`): ``"mono_disparity"``,
          ``"mono_disparities"``, ``"mono_depth"``, the same for the mono path.

        :meth:`forward_mono` runs the encoder on the left view only and returns the ``mono_*`` keys.

        The encoder and the PPM see the 2B images ``cat([left, right])``; with ``with_mono`` the decoder runs the
        stereo and the mono path as one batch of 2B. In eval mode that equals separate calls; in training mode
        BatchNorm statistics are taken over the joint batch.

    Example:
        >>> net = MSCRFStereo("tiny")
        >>> left, right = torch.randn(2, 3, 64, 160), torch.randn(2, 3, 64, 160)
        >>> out = net(left, right, baseline=torch.tensor([0.3, 0.3]), fx=torch.tensor([97.0, 97.0]))
        >>> out["disparity"].shape, len(out["disparities"]), out["mono_depth"].shape
        (torch.Size([2, 1, 64, 160]), 4, torch.Size([2, 1, 64, 160]))
    """

    _stereo = True

    def __init__(
        self,
        config: MSCRFConfig | str | None = None,
        *,
        weights: str | Path | None = None,
        pretrained: bool = False,
        **overrides: Any,
    ) -> None:
        if overrides.get("stereo", True) is False:
            raise ValueError("MSCRFStereo is the stereo network: stereo=False builds MSCRF (see build_mscrf)")
        config = resolve_config(config, overrides)
        if not config.stereo:
            config = dataclasses.replace(config, stereo=True)
        super().__init__(config, weights=weights, pretrained=pretrained)
        cfg = self.config
        # "stem": the stem's stride-2 map feeds the fine volume, its coarser maps the four volumes.
        use_stem = cfg.matching_features == "stem"
        self.stem = MatchingStem(cfg.stem_dims, cfg.norm) if use_stem else None
        fine = {
            "fine_in": 2 * cfg.max_disp,  # max_disp / 2 bins at stride 2, space-to-depth 2x2 -> 4x the bins
            "fine_layers": cfg.fine_volume_layers if use_stem else 0,
            "fine_dim": cfg.fine_volume_dim,
        }
        self.disp_heads = nn.ModuleList(
            DisparityHead(cfg.crf_dims[i], cfg.disparity_bins[i], cfg.norm, **(fine if i == 3 else {}))
            for i in range(4)
        )

    def _matching(self, x: Tensor, feats: Sequence[Tensor], ppm: Tensor) -> tuple[list[Tensor], Tensor | None]:
        """The maps the four volumes compare (strides 4, 8, 16, 32) and the fine (stride-2) map or None."""
        if self.stem is None:
            return [feats[0], feats[1], feats[2], ppm], None  # MSCRF: the 1/32 volume is of the PPM outputs
        stem = self.stem(x)
        return stem[1:], (stem[0] if self.config.fine_volume_layers > 0 else None)

    def _decode(
        self,
        feats: Sequence[Tensor],
        ppm: Tensor,
        match: tuple[Sequence[Tensor], Sequence[Tensor]],
        fine: tuple[Tensor, Tensor] | None,
        size: Sequence[int],
    ) -> list[Tensor]:
        """Four full-resolution disparities, coarse to fine: CRF stages on the left view's features (``feats``,
        strides 4 to 32, and its PPM output), each with the cost volume of its scale from ``match`` (left maps,
        other-view maps; strides 4 to 32), the finest head also with the fine volume of ``fine`` (left, other)."""
        bins = self.config.disparity_bins
        f4, f8, f16, f32 = feats
        vols = [build_cost_volume(ml, mr, n) for ml, mr, n in zip(match[0][::-1], match[1][::-1], bins, strict=True)]
        e = self.crf[0](f32, torch.cat([ppm, vols[0]], dim=1))
        disps = [self.disp_heads[0](e, size)]
        for i, fl in enumerate((f16, f8, f4), start=1):
            e = self.crf[i](torch.cat([fl, vols[i]], dim=1), self.shuffle(e))
            fine_volume = None
            if i == 3 and fine is not None:
                fine_volume = F.pixel_unshuffle(build_cost_volume(fine[0], fine[1], self.config.max_disp // 2), 2)
            disps.append(self.disp_heads[i](e, size, fine_volume))
        return disps

    def _outputs(self, prefix: str, disps: list[Tensor], baseline: Any, fx: Any) -> dict[str, Any]:
        depth = disparity_to_depth(
            disps[-1], baseline, fx, min_depth=self.config.min_depth, max_depth=self.config.max_depth
        )
        return {f"{prefix}disparity": disps[-1], f"{prefix}disparities": disps, f"{prefix}depth": depth}

    def forward(
        self, left: Tensor, right: Tensor, baseline: float | Tensor, fx: float | Tensor, *, with_mono: bool = True
    ) -> dict[str, Any]:
        left = self._check_input(left, "left")
        right = self._check_input(right, "right")
        if left.shape != right.shape:
            raise ValueError(
                f"left and right must have the same shape, got {tuple(left.shape)} and {tuple(right.shape)}"
            )
        b = left.shape[0]
        size = left.shape[-2:]
        # One encoder call on both views (left first) so block hooks capture the pair; PPM and stem shared likewise.
        pair = torch.cat([left, right], dim=0)
        feats = self.encode(pair)
        ppm = self.ppm(feats[3])
        match, fine = self._matching(pair, feats, ppm)
        feats_l, ppm_l = [f[:b] for f in feats], ppm[:b]
        match_l, match_r = [m[:b] for m in match], [m[b:] for m in match]
        fine_l, fine_r = (fine[:b], fine[b:]) if fine is not None else (None, None)
        if with_mono:
            # The stereo and the left-left (mono) path share every weight: run them as one batch of 2B.
            def both(x: Tensor) -> Tensor:
                return torch.cat([x, x], dim=0)

            def other(left_map: Tensor, right_map: Tensor) -> Tensor:
                return torch.cat([right_map, left_map], dim=0)  # right for the stereo half, left for the mono half

            disps = self._decode(
                [both(f) for f in feats_l],
                both(ppm_l),
                ([both(m) for m in match_l], [other(ml, mr) for ml, mr in zip(match_l, match_r, strict=True)]),
                (both(fine_l), other(fine_l, fine_r)) if fine is not None else None,
                size,
            )
            out = self._outputs("", [d[:b] for d in disps], baseline, fx)
            out.update(self._outputs("mono_", [d[b:] for d in disps], baseline, fx))
            return out
        fine_pair = (fine_l, fine_r) if fine is not None else None
        disps = self._decode(feats_l, ppm_l, (match_l, match_r), fine_pair, size)
        return self._outputs("", disps, baseline, fx)

    def forward_mono(self, left: Tensor, baseline: float | Tensor, fx: float | Tensor) -> dict[str, Any]:
        """The mono (left-left volume) path alone; returns ``mono_disparity``, ``mono_disparities``, ``mono_depth``."""
        left = self._check_input(left, "left")
        feats = self.encode(left)
        ppm = self.ppm(feats[3])
        match, fine = self._matching(left, feats, ppm)
        fine_pair = (fine, fine) if fine is not None else None
        disps = self._decode(feats, ppm, (match, match), fine_pair, left.shape[-2:])
        return self._outputs("mono_", disps, baseline, fx)


def build_mscrf(
    config: MSCRFConfig | str | None = None,
    *,
    weights: str | Path | None = None,
    pretrained: bool = False,
    **overrides: Any,
) -> MSCRF | MSCRFStereo:
    """:class:`MSCRFStereo` when the (overridden) config has ``stereo=True``, else :class:`MSCRF`.

    Example:
        >>> type(build_mscrf("tiny", stereo=True)).__name__
        'MSCRFStereo'
        >>> net = build_mscrf("tiny")
        >>> type(build_mscrf(MSCRFConfig.from_dict(net.config.to_dict()))).__name__
        'MSCRF'
    """
    resolved = resolve_config(config, overrides)
    cls = MSCRFStereo if resolved.stereo else MSCRF
    return cls(resolved, weights=weights, pretrained=pretrained)
