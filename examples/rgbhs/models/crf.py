"""The NeWCRF decoder's parts: DPT-style reassembly, pyramid pooling, window attention CRF stages, and the
convolutional matching stem of the stereo model."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def _norm2d(kind: str, channels: int) -> nn.Module:
    if kind == "batch":
        return nn.BatchNorm2d(channels)
    if kind == "group":
        groups = math.gcd(32, channels)
        while groups > 1 and channels // groups < 2:  # >= 2 values per group even on the PPM's 1x1 map
            groups //= 2
        return nn.GroupNorm(groups, channels)
    return nn.Identity()


def conv_norm_relu(cin: int, cout: int, kernel: int, norm: str, stride: int = 1) -> nn.Sequential:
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
                *conv_norm_relu(in_channels, first, 3, norm),
                *conv_norm_relu(first, first, 3, norm, stride=2),
                *conv_norm_relu(first, first, 3, norm),
                nn.Conv2d(first, first, 3, padding=1),
            )
        ]
        for i in range(1, 5):
            stages.append(
                nn.Sequential(
                    nn.ReLU(),
                    *conv_norm_relu(dims[i - 1], dims[i], 3, norm, stride=2),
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
            nn.Sequential(nn.AdaptiveAvgPool2d(s), *conv_norm_relu(in_channels, channels, 1, norm)) for s in pool_scales
        )
        self.bottleneck = conv_norm_relu(in_channels + len(pool_scales) * channels, channels, 3, norm)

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
