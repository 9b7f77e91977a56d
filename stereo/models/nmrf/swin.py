"""Swin-T image backbone (Liu et al. 2021) with the state-dict layout NMRF's checkpoints use
(`image_encoder.backbone.*`): patch embedding, four stages of shifted-window attention blocks with patch merging
between them, outputs of every stage (strides 4, 8, 16, 32) as B×C×H×W."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from stereo.models.nmrf.layers import (Mlp, drop_path_or_identity, init_linear_and_norm, relative_position_index,
                                       shifted_window_region_mask, trunc_normal_)

SWIN_MASK_FILL = -100.0  # Swin's value between tokens of different regions in a shifted window


def window_partition(x: torch.Tensor, ws: int) -> torch.Tensor:
    """B×H×W×C → (B·nW)×ws×ws×C, windows in row-major order."""
    tiles = x.unflatten(1, (-1, ws)).unflatten(3, (-1, ws))           # B, H/ws, ws, W/ws, ws, C
    return tiles.transpose(2, 3).flatten(0, 2)


def window_merge(windows: torch.Tensor, ws: int, H: int, W: int) -> torch.Tensor:
    """Inverse of `window_partition`."""
    tiles = windows.unflatten(0, (-1, H // ws, W // ws))              # B, H/ws, W/ws, ws, ws, C
    return tiles.transpose(2, 3).reshape(tiles.shape[0], H, W, windows.shape[-1])


class WindowAttention(nn.Module):
    """Multi-head self-attention inside a window with a learned relative-position bias per head."""

    def __init__(self, dim: int, window: int, num_heads: int):
        super().__init__()
        self.window, self.num_heads = window, num_heads
        self.scale = (dim // num_heads) ** -0.5
        self.relative_position_bias_table = nn.Parameter(torch.zeros((2 * window - 1) ** 2, num_heads))
        self.register_buffer("relative_position_index", relative_position_index((window, window)))
        self.qkv = nn.Linear(dim, dim * 3)
        self.proj = nn.Linear(dim, dim)
        trunc_normal_(self.relative_position_bias_table, std=0.02)

    def position_bias(self, tokens: int) -> torch.Tensor:
        """[heads, tokens, tokens]: the learned bias of each (query, key) offset inside a window."""
        table = self.relative_position_bias_table[self.relative_position_index.flatten()]
        return table.view(tokens, tokens, self.num_heads).permute(2, 0, 1)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        """x [windows, tokens, C]; mask [window positions, tokens, tokens] for shifted windows, else None."""
        windows, tokens, channels = x.shape
        heads = self.num_heads
        q, k, v = self.qkv(x).view(windows, tokens, 3, heads, channels // heads).permute(2, 0, 3, 1, 4).unbind(0)
        logits = torch.matmul(q * self.scale, k.transpose(-2, -1)) + self.position_bias(tokens)[None]
        if mask is not None:
            # windows are ordered (image, window position): each position has its own region mask
            positions = mask.shape[0]
            logits = logits.view(-1, positions, heads, tokens, tokens) + mask[None, :, None]
            logits = logits.flatten(0, 1)
        mixed = torch.matmul(logits.softmax(dim=-1), v)                   # [windows, heads, tokens, C/heads]
        return self.proj(mixed.transpose(1, 2).reshape(windows, tokens, channels))


class SwinBlock(nn.Module):
    """Pre-norm window attention (shifted by `shift`) and MLP, each with a residual connection."""

    def __init__(self, dim: int, num_heads: int, window: int, shift: int, drop_path: float):
        super().__init__()
        self.window, self.shift = window, shift
        self.norm1 = nn.LayerNorm(dim)
        self.attn = WindowAttention(dim, window, num_heads)
        self.drop_path = drop_path_or_identity(drop_path)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = Mlp(dim, 4 * dim)

    def forward(self, x: torch.Tensor, H: int, W: int, mask: torch.Tensor) -> torch.Tensor:
        B, L, C = x.shape
        ws = self.window
        y = self.norm1(x).view(B, H, W, C)
        pad_r, pad_b = (ws - W % ws) % ws, (ws - H % ws) % ws
        y = F.pad(y, (0, 0, 0, pad_r, 0, pad_b))
        Hp, Wp = H + pad_b, W + pad_r
        if self.shift:
            y = torch.roll(y, shifts=(-self.shift, -self.shift), dims=(1, 2))
        windows = window_partition(y, ws).view(-1, ws * ws, C)
        windows = self.attn(windows, mask if self.shift else None)
        y = window_merge(windows.view(-1, ws, ws, C), ws, Hp, Wp)
        if self.shift:
            y = torch.roll(y, shifts=(self.shift, self.shift), dims=(1, 2))
        if pad_r or pad_b:
            y = y[:, :H, :W, :].contiguous()
        x = x + self.drop_path(y.view(B, H * W, C))
        return x + self.drop_path(self.mlp(self.norm2(x)))


class PatchMerging(nn.Module):
    """2×2 neighbourhoods concatenated (4C), normalised and projected to 2C: halves the resolution."""

    def __init__(self, dim: int):
        super().__init__()
        self.reduction = nn.Linear(4 * dim, 2 * dim, bias=False)
        self.norm = nn.LayerNorm(4 * dim)

    def forward(self, x: torch.Tensor, H: int, W: int) -> torch.Tensor:
        B, L, C = x.shape
        x = x.view(B, H, W, C)
        if H % 2 or W % 2:
            x = F.pad(x, (0, 0, 0, W % 2, 0, H % 2))
        x = torch.cat([x[:, 0::2, 0::2], x[:, 1::2, 0::2], x[:, 0::2, 1::2], x[:, 1::2, 1::2]], -1)
        return self.reduction(self.norm(x.view(B, -1, 4 * C)))


class SwinStage(nn.Module):
    """`depth` blocks alternating plain and shifted windows, then (except the last stage) patch merging."""

    def __init__(self, dim: int, depth: int, num_heads: int, window: int, drop_path: list[float], merge: bool):
        super().__init__()
        self.window, self.shift = window, window // 2
        self.blocks = nn.ModuleList(
            SwinBlock(dim, num_heads, window, 0 if i % 2 == 0 else window // 2, drop_path[i]) for i in range(depth))
        self.downsample = PatchMerging(dim) if merge else None

    def forward(self, x: torch.Tensor, H: int, W: int):
        ws = self.window
        # ceil to whole windows in non-negative integers: no symbolic math.ceil for torch.export, and no floor
        # division of a negative number, which ONNX's integer Div (truncating) would round the other way
        Hp, Wp = (H + ws - 1) // ws * ws, (W + ws - 1) // ws * ws
        mask = shifted_window_region_mask((Hp, Wp), (ws, ws), self.shift, SWIN_MASK_FILL, x.device)
        for block in self.blocks:
            x = block(x, H, W, mask)
        if self.downsample is None:
            return x, x, H, W
        return x, self.downsample(x, H, W), (H + 1) // 2, (W + 1) // 2


class PatchEmbed(nn.Module):
    """4×4 patches → `embed_dim` channels (strided conv), then LayerNorm."""

    def __init__(self, patch: int = 4, in_chans: int = 3, embed_dim: int = 96):
        super().__init__()
        self.patch = patch
        self.proj = nn.Conv2d(in_chans, embed_dim, kernel_size=patch, stride=patch)
        self.norm = nn.LayerNorm(embed_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        H, W = x.shape[-2:]
        p = self.patch
        if W % p or H % p:
            x = F.pad(x, (0, (p - W % p) % p, 0, (p - H % p) % p))
        x = self.proj(x)
        B, C, Wh, Ww = x.shape
        x = self.norm(x.flatten(2).transpose(1, 2))
        return x.transpose(1, 2).view(B, C, Wh, Ww)


class SwinTransformer(nn.Module):
    """Swin-T by default: embed 96, depths (2, 2, 6, 2), heads (3, 6, 12, 24), window 7."""

    def __init__(self, embed_dim: int = 96, depths=(2, 2, 6, 2), num_heads=(3, 6, 12, 24), window: int = 7,
                 drop_path_rate: float = 0.2):
        super().__init__()
        self.patch_embed = PatchEmbed(4, 3, embed_dim)
        rates = [r.item() for r in torch.linspace(0, drop_path_rate, sum(depths))]
        self.layers = nn.ModuleList()
        for i, depth in enumerate(depths):
            start = sum(depths[:i])
            self.layers.append(SwinStage(embed_dim * 2 ** i, depth, num_heads[i], window,
                                         rates[start:start + depth], merge=i < len(depths) - 1))
        self.num_features = [embed_dim * 2 ** i for i in range(len(depths))]
        self.apply(init_linear_and_norm)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = self.patch_embed(x)
        H, W = x.shape[-2:]
        x = x.flatten(2).transpose(1, 2)
        outs = []
        for stage, channels in zip(self.layers, self.num_features):
            out, x, H2, W2 = stage(x, H, W)
            outs.append(out.view(-1, H, W, channels).permute(0, 3, 1, 2).contiguous())
            H, W = H2, W2
        return outs
