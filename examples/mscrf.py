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
import math
import sys
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    "PRESETS",
    "EncoderLoadReport",
    "MSCRF",
    "MSCRFConfig",
    "MSCRFStereo",
    "MatchingStem",
    "build_cost_volume",
    "build_encoder",
    "build_mscrf",
    "default_layers",
    "depth_to_disparity",
    "disparity_to_depth",
    "load_encoder_weights",
    "mono_stereo_loss",
    "silog_loss",
    "soft_argmin",
    "stereo_loss",
]

logger = logging.getLogger(__name__)

_EXAMPLES = str(Path(__file__).resolve().parent)
if _EXAMPLES not in sys.path:  # the sibling encoder_weights module, however this file is imported
    sys.path.insert(0, _EXAMPLES)
import encoder_weights as _encoder_weights  # noqa: E402

STRIDES: tuple[int, int, int, int] = (4, 8, 16, 32)
MATCHING_FEATURES = ("stem", "encoder")
_DINOV3_LAYERS = {12: (2, 5, 8, 11), 24: (4, 11, 17, 23)}


# ======================================================================================================================
# configuration
# ======================================================================================================================
@dataclass
class MSCRFConfig:
    """Architecture of an MSCRF model (what a checkpoint needs to rebuild it; no weights paths).

    Attributes:
        encoder: timm model name of the ViT encoder.
        img_size: ``(H, W)`` given to ``timm.create_model``; inputs of other sizes (multiples of the patch size)
            also work with the default ``dynamic_img_size=True``.
        encoder_kwargs: extra keyword arguments of ``timm.create_model`` (e.g. ``embed_dim``, ``depth``,
            ``num_heads`` for a small encoder); they override the defaults ``num_classes=0`` and
            ``dynamic_img_size=True``.
        layers: the four encoder blocks read by the decoder, strictly increasing (negative indices allowed);
            ``None``: :func:`default_layers` of the encoder depth.
        feature_dims: channels of the reassembled features at strides 4, 8, 16, 32; ``None``:
            ``(E/8, E/4, E/2, E)`` for encoder width E (96, 192, 384, 768 for ViT-B).
        ppm_channels: output channels of the pyramid pooling module (the first stage's values).
        pool_scales: PPM pooling sizes.
        crf_dims: embed dims of the four CRF stages, coarse (1/32) to fine (1/4); each a multiple of 4 (the
            ``PixelShuffle(2)`` to the next stage divides channels by 4) and of its number of heads.
        crf_heads: attention heads of the four stages, coarse to fine.
        window_size: attention window (7).
        mlp_ratio: hidden width of the CRF blocks' MLP relative to the stage dim.
        norm: normalization in the PPM and the disparity heads: ``"batch"`` (MSCRF; training needs more than one
            image per batch and process because of the 1x1 pooling branch), ``"group"`` or ``"none"``.
        encoder_norm: apply the encoder's final norm to the four intermediate outputs.
        max_depth: depth range in metres: the mono head's scale, and the clamp of depth from disparity.
        min_depth: lower clamp of depth from disparity.
        stereo: build :class:`MSCRFStereo` (through :func:`build_mscrf`).
        max_disp: largest disparity in input pixels (stereo), a multiple of 32; bins per scale ``max_disp / s``
            (6, 12, 24, 48 for 192). Scale it with the input width (192 at 640 px; the tiny preset: 64 at 160 px).
        matching_features: what the cost volumes compare (stereo): ``"stem"`` (default) the maps of a small
            convolutional :class:`MatchingStem` on the thermal images, plus a fine volume for the finest head;
            ``"encoder"`` MSCRF's design literally: the reassembled ViT features, the PPM output at 1/32, no stem
            and no fine volume. ViT features are reassembled from a 16-px token grid and do not follow a shift of
            the image by less than a patch, while most disparities are smaller than a patch (``docs/ms2.md``).
        stem_dims: channels of the matching stem's maps at strides 2, 4, 8, 16, 32 (``"stem"`` only).
        fine_volume_layers: 3x3 conv-norm-ReLU layers that turn the fine cost volume (the stem's stride-2 maps,
            2-px disparity steps, ``max_disp / 2`` bins, folded to 1/4 by space-to-depth) into features that the
            finest disparity head reads with the CRF output (``"stem"`` only); 0 = no fine volume.
        fine_volume_dim: channels of those layers.
    """

    encoder: str = "vit_base_patch16_dinov3"
    img_size: tuple[int, int] = (256, 640)
    encoder_kwargs: dict[str, Any] = field(default_factory=dict)
    layers: tuple[int, ...] | None = None
    feature_dims: tuple[int, int, int, int] | None = None
    ppm_channels: int = 512
    pool_scales: tuple[int, ...] = (1, 2, 3, 6)
    crf_dims: tuple[int, int, int, int] = (1024, 512, 256, 128)
    crf_heads: tuple[int, int, int, int] = (32, 16, 8, 4)
    window_size: int = 7
    mlp_ratio: float = 4.0
    norm: str = "batch"
    encoder_norm: bool = True
    max_depth: float = 80.0
    min_depth: float = 1e-3
    stereo: bool = False
    max_disp: int = 192
    matching_features: str = "stem"
    stem_dims: tuple[int, int, int, int, int] = (32, 32, 48, 64, 96)
    fine_volume_layers: int = 3
    fine_volume_dim: int = 32

    def __post_init__(self) -> None:
        for name in ("img_size", "layers", "feature_dims", "pool_scales", "crf_dims", "crf_heads", "stem_dims"):
            value = getattr(self, name)
            if value is not None and not isinstance(value, tuple):
                setattr(self, name, tuple(value))  # lists from JSON / checkpoints
        self.encoder_kwargs = dict(self.encoder_kwargs)
        self.validate()

    def validate(self) -> None:
        """Raise ``ValueError`` for inconsistent dimensions (called on construction)."""

        def need(ok: bool, message: str) -> None:
            if not ok:
                raise ValueError(message)

        need(
            len(self.img_size) == 2 and all(int(s) > 0 for s in self.img_size),
            f"img_size must be (H, W) > 0, got {self.img_size}",
        )
        need(self.layers is None or len(self.layers) == 4, f"layers must hold 4 block indices, got {self.layers}")
        need(
            self.feature_dims is None or (len(self.feature_dims) == 4 and min(self.feature_dims) > 0),
            f"feature_dims must be 4 positive ints, got {self.feature_dims}",
        )
        need(
            len(self.crf_dims) == 4 and len(self.crf_heads) == 4,
            f"crf_dims and crf_heads need 4 entries each, got {self.crf_dims}, {self.crf_heads}",
        )
        for dim, heads in zip(self.crf_dims, self.crf_heads, strict=True):
            need(
                dim > 0 and dim % 4 == 0,
                f"each crf dim must be a positive multiple of 4 (PixelShuffle(2)), got {self.crf_dims}",
            )
            need(
                heads > 0 and dim % heads == 0,
                f"each crf dim must be divisible by its heads, got dims {self.crf_dims}, heads {self.crf_heads}",
            )
        need(
            self.ppm_channels > 0 and len(self.pool_scales) > 0,
            f"ppm_channels/pool_scales invalid: {self.ppm_channels}, {self.pool_scales}",
        )
        need(self.window_size >= 1, f"window_size must be >= 1, got {self.window_size}")
        need(self.norm in ("batch", "group", "none"), f"norm must be 'batch', 'group' or 'none', got {self.norm!r}")
        need(
            0 < self.min_depth < self.max_depth,
            f"expected 0 < min_depth < max_depth, got {self.min_depth}, {self.max_depth}",
        )
        need(
            self.max_disp >= 32 and self.max_disp % 32 == 0,
            f"max_disp must be a positive multiple of 32, got {self.max_disp}",
        )
        need(
            self.matching_features in MATCHING_FEATURES,
            f"matching_features must be one of {MATCHING_FEATURES}, got {self.matching_features!r}",
        )
        need(
            len(self.stem_dims) == 5 and all(int(d) > 0 for d in self.stem_dims),
            f"stem_dims must be 5 positive ints (strides 2, 4, 8, 16, 32), got {self.stem_dims}",
        )
        need(
            self.fine_volume_layers >= 0 and self.fine_volume_dim > 0,
            f"fine_volume_layers must be >= 0 and fine_volume_dim > 0, got {self.fine_volume_layers}, "
            f"{self.fine_volume_dim}",
        )

    @property
    def value_dims(self) -> tuple[int, int, int, int]:
        """Channels of the values entering each CRF stage (coarse to fine), without cost volumes."""
        return (self.ppm_channels, *(d // 4 for d in self.crf_dims[:3]))  # type: ignore[return-value]

    @property
    def disparity_bins(self) -> tuple[int, int, int, int]:
        """Cost-volume / head bins per stage, coarse (1/32) to fine (1/4): ``max_disp / stride``."""
        return tuple(self.max_disp // s for s in reversed(STRIDES))  # type: ignore[return-value]

    def to_dict(self) -> dict[str, Any]:
        """Plain-Python form (JSON-able) for checkpoints; :meth:`from_dict` inverts it."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> MSCRFConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise ValueError(f"unknown MSCRFConfig field(s) {sorted(unknown)}; expected a subset of {sorted(names)}")
        return cls(**dict(data))

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> MSCRFConfig:
        """A named configuration (``PRESETS``) with fields overridden; ``encoder_kwargs`` are merged."""
        if name not in PRESETS:
            raise ValueError(f"unknown MSCRF preset {name!r}; expected one of {sorted(PRESETS)}")
        base = dataclasses.asdict(PRESETS[name])
        unknown = set(overrides) - set(base)
        if unknown:
            raise ValueError(f"unknown MSCRFConfig field(s) {sorted(unknown)}; expected a subset of {sorted(base)}")
        if "encoder_kwargs" in overrides:
            overrides = dict(overrides, encoder_kwargs={**base["encoder_kwargs"], **overrides["encoder_kwargs"]})
        base.update(overrides)
        return cls(**base)


PRESETS: dict[str, MSCRFConfig] = {
    "vit_s": MSCRFConfig(encoder="vit_small_patch16_dinov3"),
    "vit_b": MSCRFConfig(encoder="vit_base_patch16_dinov3"),
    "vit_l": MSCRFConfig(encoder="vit_large_patch16_dinov3"),
    # A CPU-sized network of the same structure: 4-block 64-wide ViT, decoder dims / 8 to / 16.
    "tiny": MSCRFConfig(
        encoder="vit_small_patch16_dinov3",
        img_size=(64, 160),
        encoder_kwargs={"embed_dim": 64, "depth": 4, "num_heads": 2},
        layers=(0, 1, 2, 3),
        feature_dims=(16, 32, 64, 64),
        ppm_channels=32,
        crf_dims=(64, 64, 32, 32),
        crf_heads=(4, 4, 2, 2),
        max_disp=64,  # 192 px at 640 wide is 48 at 160: the next multiple of 32; bins (2, 4, 8, 16)
        stem_dims=(16, 16, 24, 32, 48),
    ),
}


def default_layers(depth: int) -> tuple[int, int, int, int]:
    """Blocks read by the decoder: ``(2, 5, 8, 11)`` for 12 blocks and ``(4, 11, 17, 23)`` for 24 (DINOv3 depth
    heads); otherwise the last block of each quarter, ``ceil(depth * k / 4) - 1`` for k = 1..4.

    Example:
        >>> default_layers(12), default_layers(24), default_layers(4)
        ((2, 5, 8, 11), (4, 11, 17, 23), (0, 1, 2, 3))
    """
    if depth < 4:
        raise ValueError(f"an encoder needs at least 4 blocks for the default layers, got {depth}; pass layers=")
    if depth in _DINOV3_LAYERS:
        return _DINOV3_LAYERS[depth]
    return tuple(math.ceil(depth * k / 4) - 1 for k in range(1, 5))  # type: ignore[return-value]


# ======================================================================================================================
# encoder
# ======================================================================================================================
def build_encoder(name: str, *, img_size: Sequence[int], pretrained: bool = False, **kwargs: Any) -> nn.Module:
    """A timm ViT with no classifier, for ``(B, 3, H, W)`` inputs; ``kwargs`` override the defaults.

    ``timm.create_model(name, pretrained=pretrained, img_size=img_size, num_classes=0, dynamic_img_size=True,
    **kwargs)``. ``pretrained=True`` lets timm download weights (needs a network).

    Example:
        >>> enc = build_encoder("vit_small_patch16_dinov3", img_size=(64, 160), embed_dim=64, depth=4, num_heads=2)
        >>> len(enc.blocks), enc.embed_dim, enc.num_prefix_tokens
        (4, 64, 5)
    """
    try:
        import timm
    except ImportError as err:  # pragma: no cover - timm is an extra
        raise ImportError("examples/mscrf.py needs timm: pip install 'thermo-distill[examples]'") from err
    options: dict[str, Any] = {"num_classes": 0, "dynamic_img_size": True}
    options.update(kwargs)
    encoder = timm.create_model(name, pretrained=pretrained, img_size=tuple(img_size), **options)
    missing = [
        a for a in ("blocks", "patch_embed", "forward_intermediates", "num_prefix_tokens") if not hasattr(encoder, a)
    ]
    if missing:
        raise TypeError(
            f"encoder {name!r} ({type(encoder).__name__}) is not a timm ViT: it lacks {missing}; "
            "expected a VisionTransformer/Eva-style model"
        )
    return encoder


# The strict loader for every real weights format lives in encoder_weights.py (re-exported here).
EncoderLoadReport = _encoder_weights.EncoderLoadReport
load_encoder_weights = _encoder_weights.load_encoder_weights


# ======================================================================================================================
# building blocks
# ======================================================================================================================
def _norm2d(kind: str, channels: int) -> nn.Module:
    if kind == "batch":
        return nn.BatchNorm2d(channels)
    if kind == "group":
        groups = math.gcd(32, channels)
        while groups > 1 and channels // groups < 2:  # >= 2 values per group even on the PPM's 1x1 map
            groups //= 2
        return nn.GroupNorm(groups, channels)
    return nn.Identity()


def _conv_norm_relu(cin: int, cout: int, kernel: int, norm: str, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, kernel, stride=stride, padding=kernel // 2, bias=norm == "none"),
        _norm2d(norm, cout),
        nn.ReLU(inplace=True),
    )


class MatchingStem(nn.Module):
    """Convolutional maps at strides 2, 4, 8, 16, 32 for the stereo cost volumes, shared by both views.

    Level 0 (stride 2): 3x3 conv-norm-ReLU at full resolution, a stride-2 one, another one, and a plain 3x3 conv.
    Each further level: ReLU, a stride-2 3x3 conv-norm-ReLU and a plain 3x3 conv. A map depends on a small
    neighbourhood of its pixel (receptive field 13 px at stride 2) and follows a shift of the image by a multiple
    of its stride exactly; ViT tokens reassembled from a 16-px grid do neither below a patch. The maps end
    without a ReLU: an L1 cost of rectified features would find many equal zeros.

    Args:
        dims: channels at strides 2, 4, 8, 16, 32.
        norm: ``"batch"``, ``"group"`` or ``"none"`` (as the rest of the network).

    Shape:
        ``forward(x)``: (B, C, H, W) -> 5 maps ``(B, dims[i], ceil(H / 2^(i+1)), ceil(W / 2^(i+1)))``.

    Example:
        >>> stem = MatchingStem((8, 8, 16, 16, 32), "group").eval()
        >>> [tuple(f.shape[1:]) for f in stem(torch.randn(1, 3, 64, 160))]
        [(8, 32, 80), (8, 16, 40), (16, 8, 20), (16, 4, 10), (32, 2, 5)]
    """

    def __init__(self, dims: Sequence[int], norm: str, *, in_channels: int = 3) -> None:
        super().__init__()
        dims = [int(d) for d in dims]
        if len(dims) != 5 or min(dims) < 1:
            raise ValueError(f"MatchingStem needs 5 positive dims (strides 2, 4, 8, 16, 32), got {dims}")
        first = dims[0]
        stages = [
            nn.Sequential(
                *_conv_norm_relu(in_channels, first, 3, norm),
                *_conv_norm_relu(first, first, 3, norm, stride=2),
                *_conv_norm_relu(first, first, 3, norm),
                nn.Conv2d(first, first, 3, padding=1),
            )
        ]
        for i in range(1, 5):
            stages.append(
                nn.Sequential(
                    nn.ReLU(),
                    *_conv_norm_relu(dims[i - 1], dims[i], 3, norm, stride=2),
                    nn.Conv2d(dims[i], dims[i], 3, padding=1),
                )
            )
        self.levels = nn.ModuleList(stages)

    def forward(self, x: Tensor) -> list[Tensor]:
        maps = []
        for level in self.levels:
            x = level(x)
            maps.append(x)
        return maps


class Reassemble(nn.Module):
    """DPT reassembly of four stride-16 ViT maps ``(B, E, h, w)`` to strides 4, 8, 16, 32."""

    def __init__(self, embed_dim: int, dims: Sequence[int]) -> None:
        super().__init__()
        self.project = nn.ModuleList(nn.Conv2d(embed_dim, d, 1) for d in dims)
        self.resample = nn.ModuleList(
            [
                nn.ConvTranspose2d(dims[0], dims[0], kernel_size=4, stride=4),
                nn.ConvTranspose2d(dims[1], dims[1], kernel_size=2, stride=2),
                nn.Identity(),
                nn.Conv2d(dims[3], dims[3], kernel_size=3, stride=2, padding=1),
            ]
        )

    def forward(self, maps: Sequence[Tensor]) -> list[Tensor]:
        return [res(proj(x)) for x, proj, res in zip(maps, self.project, self.resample, strict=True)]


class PyramidPooling(nn.Module):
    """PSPNet pyramid pooling: average pools of several sizes, 1x1 conv each, upsampled, concatenated, 3x3 conv."""

    def __init__(self, in_channels: int, channels: int, pool_scales: Sequence[int], norm: str) -> None:
        super().__init__()
        self.branches = nn.ModuleList(
            nn.Sequential(nn.AdaptiveAvgPool2d(s), *_conv_norm_relu(in_channels, channels, 1, norm))
            for s in pool_scales
        )
        self.bottleneck = _conv_norm_relu(in_channels + len(pool_scales) * channels, channels, 3, norm)

    def forward(self, x: Tensor) -> Tensor:
        size = x.shape[-2:]
        pooled = [F.interpolate(b(x), size=size, mode="bilinear", align_corners=False) for b in self.branches]
        return self.bottleneck(torch.cat([x, *pooled], dim=1))


def _window_partition(x: Tensor, window: int) -> Tensor:
    """(B, Hp, Wp, C) -> (B * nW, window * window, C), windows in row-major order."""
    b, hp, wp, c = x.shape
    x = x.view(b, hp // window, window, wp // window, window, c).permute(0, 1, 3, 2, 4, 5)
    return x.reshape(-1, window * window, c)


def _window_merge(windows: Tensor, window: int, b: int, hp: int, wp: int) -> Tensor:
    """Inverse of :func:`_window_partition`."""
    c = windows.shape[-1]
    x = windows.view(b, hp // window, wp // window, window, window, c).permute(0, 1, 3, 2, 4, 5)
    return x.reshape(b, hp, wp, c)


def _window_groups(h: int, w: int, window: int, shift: int, device: torch.device) -> Tensor | None:
    """Which tokens of a window may attend to each other: ``(nW, N, N)`` bool, or ``None`` when all may.

    Works in the frame of the padded, cyclically shifted grid. A position gets a group label from whether its row
    and its column wrapped around in the roll (the last ``shift`` rows / columns; Swin's shifted-window regions,
    so a window never mixes opposite borders of the image) and whether it is padding. Tokens attend only within
    their group; every token is in its own group, so no attention row is fully masked.
    """
    hp, wp = -(-h // window) * window, -(-w // window) * window
    if shift == 0 and (hp, wp) == (h, w):
        return None
    rows = torch.arange(hp, device=device)
    cols = torch.arange(wp, device=device)
    pad = (rows[:, None] >= h) | (cols[None, :] >= w)
    if shift > 0:
        pad = torch.roll(pad, shifts=(-shift, -shift), dims=(0, 1))
    label = (rows >= hp - shift).long()[:, None] * 2 + (cols >= wp - shift).long()[None, :] if shift > 0 else 0
    label = label * 2 + pad.long()
    windows = _window_partition(label[None, :, :, None], window)[..., 0]  # (nW, N)
    return windows[:, :, None] == windows[:, None, :]


class WindowAttention(nn.Module):
    """Multi-head attention inside windows: queries/keys from ``x``, values given, relative position bias (Swin)."""

    def __init__(self, dim: int, num_heads: int, window: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.window = window
        self.scale = (dim // num_heads) ** -0.5
        self.qk = nn.Linear(dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)
        self.bias_table = nn.Parameter(torch.zeros((2 * window - 1) ** 2, num_heads))
        nn.init.trunc_normal_(self.bias_table, std=0.02)
        coords = torch.stack(torch.meshgrid(torch.arange(window), torch.arange(window), indexing="ij")).flatten(1)
        rel = (coords[:, :, None] - coords[:, None, :]) + (window - 1)  # (2, N, N) in [0, 2w-2]
        self.register_buffer("bias_index", rel[0] * (2 * window - 1) + rel[1], persistent=False)

    def forward(self, x: Tensor, v: Tensor, groups: Tensor | None) -> Tensor:
        """x, v: (B * nW, N, C); groups: (nW, N, N) bool or None -> (B * nW, N, C)."""
        bw, n, c = x.shape
        heads = self.num_heads
        q, k = self.qk(x).view(bw, n, 2, heads, c // heads).permute(2, 0, 3, 1, 4)
        v = v.reshape(bw, n, heads, c // heads).transpose(1, 2)
        attn = (q * self.scale) @ k.transpose(-2, -1)  # (B*nW, heads, N, N)
        attn = attn + self.bias_table[self.bias_index].permute(2, 0, 1)
        if groups is not None:
            nw = groups.shape[0]
            attn = attn.view(bw // nw, nw, heads, n, n).masked_fill(~groups[None, :, None], float("-inf"))
            attn = attn.view(bw, heads, n, n)
        out = attn.softmax(dim=-1) @ v
        return self.proj(out.transpose(1, 2).reshape(bw, n, c))


class CRFBlock(nn.Module):
    """One NeWCRF block: (shifted-)window attention with given values, then an MLP, both residual."""

    def __init__(self, dim: int, num_heads: int, window: int, shift: int, mlp_ratio: float) -> None:
        super().__init__()
        self.window, self.shift = window, shift
        self.norm1 = nn.LayerNorm(dim)
        self.attn = WindowAttention(dim, num_heads, window)
        self.norm2 = nn.LayerNorm(dim)
        hidden = int(dim * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))

    def forward(self, x: Tensor, v: Tensor) -> Tensor:
        """x, v: (B, H, W, C) -> (B, H, W, C)."""
        b, h, w, c = x.shape
        win, shift = self.window, self.shift
        pad_b, pad_r = (-h) % win, (-w) % win
        q = F.pad(self.norm1(x), (0, 0, 0, pad_r, 0, pad_b))
        v = F.pad(v, (0, 0, 0, pad_r, 0, pad_b))
        hp, wp = h + pad_b, w + pad_r
        if shift > 0:
            q = torch.roll(q, shifts=(-shift, -shift), dims=(1, 2))
            v = torch.roll(v, shifts=(-shift, -shift), dims=(1, 2))
        groups = _window_groups(h, w, win, shift, x.device)
        out = self.attn(_window_partition(q, win), _window_partition(v, win), groups)
        out = _window_merge(out, win, b, hp, wp)
        if shift > 0:
            out = torch.roll(out, shifts=(shift, shift), dims=(1, 2))
        x = x + out[:, :h, :w]
        return x + self.mlp(self.norm2(x))


class CRFStage(nn.Module):
    """A NeWCRF stage: project features and values to ``dim``, a window block and a shifted-window block, a norm.

    ``forward(feature (B, in_dim, H, W), value (B, v_dim, h, w)) -> (B, dim, H, W)``; values of another size are
    resized bilinearly to the feature's (odd stride-16 grids make the 2x upsampled coarse level one larger).
    """

    def __init__(self, in_dim: int, v_dim: int, dim: int, num_heads: int, window: int, mlp_ratio: float) -> None:
        super().__init__()
        self.proj_x = nn.Conv2d(in_dim, dim, 3, padding=1) if in_dim != dim else nn.Identity()
        self.proj_v = nn.Conv2d(v_dim, dim, 3, padding=1) if v_dim != dim else nn.Identity()
        self.blocks = nn.ModuleList(
            [CRFBlock(dim, num_heads, window, 0, mlp_ratio), CRFBlock(dim, num_heads, window, window // 2, mlp_ratio)]
        )
        self.norm = nn.LayerNorm(dim)

    def forward(self, feature: Tensor, value: Tensor) -> Tensor:
        if value.shape[-2:] != feature.shape[-2:]:
            value = F.interpolate(value, size=feature.shape[-2:], mode="bilinear", align_corners=False)
        x = self.proj_x(feature).permute(0, 2, 3, 1)
        v = self.proj_v(value).permute(0, 2, 3, 1)
        for block in self.blocks:
            x = block(x, v)
        return self.norm(x).permute(0, 3, 1, 2).contiguous()


# ======================================================================================================================
# models
# ======================================================================================================================
def _resolve_config(config: MSCRFConfig | str | None, overrides: Mapping[str, Any]) -> MSCRFConfig:
    if config is None or isinstance(config, str):
        return MSCRFConfig.preset(config or "vit_b", **overrides)
    if isinstance(config, MSCRFConfig):
        return dataclasses.replace(config, **overrides) if overrides else config
    raise TypeError(f"config must be an MSCRFConfig, a preset name or None, got {type(config).__name__}")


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
        config = _resolve_config(config, overrides)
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
            layers = [*_conv_norm_relu(fine_in, fine_dim, 3, norm)]
            for _ in range(fine_layers - 1):
                layers += [*_conv_norm_relu(fine_dim, fine_dim, 3, norm)]
            self.fine = nn.Sequential(*layers)
            in_dim += fine_dim
        self.logits = nn.Sequential(*_conv_norm_relu(in_dim, in_dim, 3, norm), nn.Conv2d(in_dim, bins, 3, padding=1))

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
        config = _resolve_config(config, overrides)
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
    resolved = _resolve_config(config, overrides)
    cls = MSCRFStereo if resolved.stereo else MSCRF
    return cls(resolved, weights=weights, pretrained=pretrained)


# ======================================================================================================================
# stereo functions
# ======================================================================================================================
def build_cost_volume(f_left: Tensor, f_right: Tensor, max_disp: int) -> Tensor:
    """L1 cost volume: ``cost[:, d, y, x] = mean_c |f_L[c, y, x] - f_R[c, y, x - d]|``, 0 where ``x - d < 0``.

    Args:
        f_left, f_right: (B, C, H, W) features of the left and right views.
        max_disp: number of disparities ``d = 0 .. max_disp - 1`` (in this map's pixels).

    Returns:
        (B, max_disp, H, W); a lower cost means a better match. When an input needs a gradient, backward
        recomputes one disparity plane at a time and keeps only the inputs (not one |difference| map per
        disparity): ``benchmarks/bench_cost_volume.py``.

    Example:
        >>> f = torch.randn(1, 4, 2, 8)
        >>> vol = build_cost_volume(f, torch.roll(f, -2, dims=-1), 4)  # right view shifted by 2 px
        >>> vol[0, :, :, 2:6].argmin(0).unique().tolist()
        [2]
    """
    if not isinstance(f_left, Tensor) or not isinstance(f_right, Tensor) or f_left.dim() != 4:
        raise ValueError("f_left and f_right must be (B, C, H, W) tensors")
    if f_left.shape != f_right.shape:
        raise ValueError(
            f"f_left and f_right must have the same shape, got {tuple(f_left.shape)} and {tuple(f_right.shape)}"
        )
    if int(max_disp) != max_disp or max_disp < 1:
        raise ValueError(f"max_disp must be a positive integer, got {max_disp}")
    if torch.is_grad_enabled() and (f_left.requires_grad or f_right.requires_grad):
        return _L1CostVolume.apply(f_left, f_right, int(max_disp))
    return _l1_cost_volume(f_left, f_right, int(max_disp))


class _L1CostVolume(torch.autograd.Function):
    """:func:`build_cost_volume` with a backward that recomputes one disparity plane at a time.

    Autograd through the plain loop keeps every plane's ``|difference|`` map, a (B, C, H, W) tensor per disparity
    (3.2 GiB for the stride-2 volume of a 256 x 640 stereo batch of 4, ``benchmarks/bench_cost_volume.py``); this
    keeps only the two inputs and holds one plane's difference at a time in backward.
    """

    @staticmethod
    def forward(ctx: Any, f_left: Tensor, f_right: Tensor, max_disp: int) -> Tensor:
        ctx.save_for_backward(f_left, f_right)
        ctx.max_disp = max_disp
        return _l1_cost_volume(f_left, f_right, max_disp)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor, Tensor, None]:
        f_left, f_right = ctx.saved_tensors
        width = f_left.shape[-1]
        grad = grad / f_left.shape[1]  # the mean over channels
        grad_left, grad_right = torch.zeros_like(f_left), torch.zeros_like(f_right)
        for d in range(min(ctx.max_disp, width)):
            # d |a - b| / da = sign(a - b) (0 at a = b, as torch's abs); planes with x - d < 0 are constant zeros.
            contribution = (f_left[..., d:] - f_right[..., : width - d]).sign_().mul_(grad[:, d : d + 1, :, d:])
            grad_left[..., d:] += contribution
            grad_right[..., : width - d] -= contribution
        return grad_left, grad_right, None


def _l1_cost_volume(f_left: Tensor, f_right: Tensor, max_disp: int) -> Tensor:
    """The straightforward L1 cost volume of :func:`build_cost_volume` (no checks, no recomputation)."""
    width = f_left.shape[-1]
    planes = [(f_left - f_right).abs().mean(dim=1)]
    for d in range(1, max_disp):
        if d >= width:
            planes.append(f_left.new_zeros(planes[0].shape))
            continue
        cost = (f_left[..., d:] - f_right[..., :-d]).abs().mean(dim=1)
        planes.append(F.pad(cost, (d, 0)))
    return torch.stack(planes, dim=1)


def soft_argmin(scores: Tensor, *, dim: int = 1, is_cost: bool = False) -> Tensor:
    """Expected bin index under a softmax: ``sum_d d * softmax(s)_d`` (``softmax(-s)`` when ``is_cost``).

    With ``is_cost=False`` the scores are logits (higher = more likely), which is how the MSCRF-style heads use
    it; ``is_cost=True`` reads a cost volume directly (lower cost = more likely). Computed in float32 or above.

    Args:
        scores: (..., D, ...) scores over D bins along ``dim``.

    Returns:
        the scores' shape with ``dim`` of size 1: sub-bin disparities in ``[0, D - 1]``.

    Example:
        >>> logits = torch.log(torch.tensor([0.0, 0.25, 0.75, 0.0]) + 1e-12).view(1, 4, 1, 1)
        >>> round(soft_argmin(logits).item(), 4)
        1.75
    """
    if not isinstance(scores, Tensor) or not scores.is_floating_point():
        raise ValueError(f"scores must be a floating-point tensor, got {getattr(scores, 'dtype', type(scores))}")
    x = scores.float() if scores.dtype in (torch.float16, torch.bfloat16) else scores
    prob = torch.softmax(-x if is_cost else x, dim=dim)
    shape = [1] * x.dim()
    shape[dim] = x.shape[dim]
    values = torch.arange(x.shape[dim], dtype=x.dtype, device=x.device).view(shape)
    return (prob * values).sum(dim=dim, keepdim=True)


def _per_sample(value: float | Tensor, like: Tensor, name: str) -> Tensor | float:
    if isinstance(value, Tensor):
        if value.dim() == 0:
            return value.to(like)
        if value.dim() != 1 or value.shape[0] != like.shape[0]:
            raise ValueError(f"{name} must be a float or a ({like.shape[0]},) tensor, got shape {tuple(value.shape)}")
        return value.to(like).view(-1, *([1] * (like.dim() - 1)))
    if isinstance(value, (int, float)):
        return float(value)
    raise TypeError(f"{name} must be a float or a tensor, got {type(value).__name__}")


def disparity_to_depth(
    disp: Tensor,
    baseline: float | Tensor,
    fx: float | Tensor,
    *,
    min_depth: float | None = 1e-3,
    max_depth: float | None = 80.0,
    eps: float = 1e-6,
) -> Tensor:
    """``depth = baseline * fx / disparity``, clamped to ``[min_depth, max_depth]`` (None: that side unclamped).

    Args:
        disp: (B, ...) disparity in pixels of the image ``fx`` belongs to (fx scaled with any resize).
        baseline: metres; a float or a (B,) tensor. fx: pixels; a float or a (B,) tensor. Both positive.
        eps: disparities below it count as ``eps`` (so 0 gives the far clamp, not inf).

    Example:
        >>> disparity_to_depth(torch.tensor([[10.0, 0.0]]), 0.3, 100.0).tolist()
        [[3.0, 80.0]]
    """
    depth = _per_sample(baseline, disp, "baseline") * _per_sample(fx, disp, "fx") / disp.clamp_min(eps)
    if min_depth is not None or max_depth is not None:
        depth = depth.clamp(min=min_depth, max=max_depth)
    return depth


def depth_to_disparity(depth: Tensor, baseline: float | Tensor, fx: float | Tensor) -> Tensor:
    """``disparity = baseline * fx / depth`` where the depth is valid (finite, > 0), else 0 (= no ground truth).

    Example:
        >>> depth_to_disparity(torch.tensor([[3.0, 0.0]]), 0.3, 100.0).tolist()
        [[10.0, 0.0]]
    """
    valid = torch.isfinite(depth) & (depth > 0)
    bf = _per_sample(baseline, depth, "baseline") * _per_sample(fx, depth, "fx")
    return torch.where(valid, bf / torch.where(valid, depth, torch.ones_like(depth)), torch.zeros_like(depth))


# ======================================================================================================================
# losses
# ======================================================================================================================
def _zero_loss(pred: Tensor, what: str) -> Tensor:
    warnings.warn(f"{what}: no valid ground-truth pixel in the batch; the loss is 0 for this batch", stacklevel=3)
    return pred.sum() * 0.0  # keeps the graph (and DDP's gradient hooks) connected


def silog_loss(
    pred: Tensor,
    gt: Tensor,
    *,
    min_depth: float = 1e-3,
    max_depth: float | None = None,
    variance_focus: float = 0.85,
    eps: float = 1e-6,
) -> Tensor:
    """Scale-invariant log loss of NeWCRF/MSCRF: ``10 * sqrt(mean(d^2) - variance_focus * mean(d)^2)``.

    ``d = log(pred) - log(gt)`` over the batch's valid pixels (``gt > min_depth``, and ``gt < max_depth`` when
    given), in float32 (under autocast too); ``pred`` is floored at ``eps`` before the log, and the square root
    of a rounding-negative variance is taken as 0. A batch without a valid pixel gives a graph-connected 0 and a
    warning.

    Shape:
        pred, gt: (B, 1, H, W) or (B, H, W), the same shape -> scalar.

    Example:
        >>> gt = torch.full((1, 1, 2, 2), 10.0)
        >>> round(silog_loss(gt * 2.0, gt).item(), 5)  # d = log 2 everywhere: 10 * sqrt(0.15) * log 2
        2.68455
    """
    if not isinstance(pred, Tensor) or not isinstance(gt, Tensor) or pred.shape != gt.shape:
        raise ValueError(
            f"pred and gt must be tensors of the same shape, got {getattr(pred, 'shape', type(pred))} "
            f"and {getattr(gt, 'shape', type(gt))}"
        )
    if not pred.is_floating_point() or not gt.is_floating_point():
        raise ValueError(f"pred and gt must be floating point, got {pred.dtype} and {gt.dtype}")
    pred32, gt32 = pred.float(), gt.float()
    valid = gt32 > min_depth
    if max_depth is not None:
        valid &= gt32 < max_depth
    if not bool(valid.any()):
        return _zero_loss(pred32, "silog_loss")
    d = torch.log(pred32[valid].clamp_min(eps)) - torch.log(gt32[valid])
    variance = (d.square().mean() - variance_focus * d.mean().square()).clamp_min(0.0)
    # sqrt'(0) is infinite: where the variance is exactly 0 the prediction is optimal, so give no gradient.
    return 10.0 * torch.sqrt(torch.where(variance > 0, variance, torch.ones_like(variance))) * (variance > 0)


def stereo_loss(
    disp_preds: Sequence[Tensor],
    gt_disp: Tensor,
    *,
    weights: Sequence[float] = (0.5, 0.5, 0.7, 1.0),
    max_disp: float = 192.0,
) -> Tensor:
    """MSCRF multi-scale disparity loss ``sum_i w_i * smooth_l1(pred_i[valid], gt[valid])``, ``0 < gt < max_disp``.

    Each prediction of another size is resized bilinearly to the ground truth and multiplied by the width ratio.
    The smooth-L1 (beta 1) is averaged over all valid pixels of the batch, in float32. A batch without a valid
    pixel gives a graph-connected 0 and a warning.

    Args:
        disp_preds: one disparity per weight, coarse to fine (``out["disparities"]``), (B, 1, h, w) or (B, h, w).
        gt_disp: (B, 1, H, W) or (B, H, W) ground-truth disparity, 0 where unknown (:func:`depth_to_disparity`).

    Example:
        >>> gt = torch.full((1, 1, 4, 4), 10.0)
        >>> round(stereo_loss([gt + 2.0] * 4, gt).item(), 4)  # (2 - 0.5) * (0.5 + 0.5 + 0.7 + 1.0)
        4.05
    """
    if len(disp_preds) != len(weights):
        raise ValueError(f"expected {len(weights)} disparity maps (one per weight), got {len(disp_preds)}")
    if not isinstance(gt_disp, Tensor) or gt_disp.dim() not in (3, 4):
        raise ValueError(f"gt_disp must be (B, 1, H, W) or (B, H, W), got {getattr(gt_disp, 'shape', gt_disp)}")
    gt = (gt_disp if gt_disp.dim() == 4 else gt_disp.unsqueeze(1)).float()
    valid = (gt > 0) & (gt < max_disp)
    if not bool(valid.any()):
        return _zero_loss(torch.stack([p.float().sum() for p in disp_preds]), "stereo_loss")
    total = gt.new_zeros(())
    for pred, weight in zip(disp_preds, weights, strict=True):
        pred = (pred if pred.dim() == 4 else pred.unsqueeze(1)).float()
        if pred.shape[0] != gt.shape[0] or pred.shape[1] != 1:
            raise ValueError(f"each disparity must be (B, 1, h, w) with B={gt.shape[0]}, got {tuple(pred.shape)}")
        if pred.shape[-2:] != gt.shape[-2:]:
            factor = gt.shape[-1] / pred.shape[-1]
            pred = F.interpolate(pred, size=gt.shape[-2:], mode="bilinear", align_corners=False) * factor
        total = total + weight * F.smooth_l1_loss(pred[valid], gt[valid], beta=1.0)
    return total


def mono_stereo_loss(
    outputs: Mapping[str, Any],
    gt_disp: Tensor,
    *,
    mono_weight: float = 0.5,
    stereo_weight: float = 1.0,
    weights: Sequence[float] = (0.5, 0.5, 0.7, 1.0),
    max_disp: float = 192.0,
) -> dict[str, Tensor]:
    """MSCRF's stereo training loss ``mono_weight * mono + stereo_weight * stereo`` (0.5 and 1.0).

    Both terms are :func:`stereo_loss` on disparity: ``outputs["disparities"]`` (stereo path) and
    ``outputs["mono_disparities"]`` (left-left path, so the forward needs ``with_mono=True``).

    Returns:
        ``{"loss": total, "stereo": stereo term, "mono": mono term}`` (tensors; ``loss`` is differentiable).

    Example:
        >>> gt = torch.full((1, 1, 4, 4), 10.0)
        >>> out = {"disparities": [gt] * 4, "mono_disparities": [gt + 2.0] * 4}
        >>> round(mono_stereo_loss(out, gt)["loss"].item(), 4)  # 0.5 * 4.05 + 0
        2.025
    """
    if "disparities" not in outputs:
        raise ValueError(f"outputs must hold 'disparities' (an MSCRFStereo forward), got keys {sorted(outputs)}")
    stereo = stereo_loss(outputs["disparities"], gt_disp, weights=weights, max_disp=max_disp)
    if mono_weight == 0:
        mono = stereo.new_zeros(())
    elif "mono_disparities" not in outputs:
        raise ValueError(
            "outputs lack 'mono_disparities': run the stereo forward with with_mono=True, or mono_weight=0"
        )
    else:
        mono = stereo_loss(outputs["mono_disparities"], gt_disp, weights=weights, max_disp=max_disp)
    return {"loss": mono_weight * mono + stereo_weight * stereo, "stereo": stereo, "mono": mono}
