""":class:`MSCRFConfig`: the architecture of an MSCRF model (what a checkpoint needs to rebuild it), its presets
and the ViT encoder it builds (timm)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from torch import nn

STRIDES: tuple[int, int, int, int] = (4, 8, 16, 32)


MATCHING_FEATURES = ("stem", "encoder")


_DINOV3_LAYERS = {12: (2, 5, 8, 11), 24: (4, 11, 17, 23)}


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
        raise ImportError("the MSCRF model (rgbhs.models) needs timm: pip install 'thermo-distill[examples]'") from err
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


def resolve_config(config: MSCRFConfig | str | None, overrides: Mapping[str, Any]) -> MSCRFConfig:
    if config is None or isinstance(config, str):
        return MSCRFConfig.preset(config or "vit_b", **overrides)
    if isinstance(config, MSCRFConfig):
        return dataclasses.replace(config, **overrides) if overrides else config
    raise TypeError(f"config must be an MSCRFConfig, a preset name or None, got {type(config).__name__}")
