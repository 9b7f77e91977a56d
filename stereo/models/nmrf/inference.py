"""Neural MRF inference (NMP): message passing between the disparity candidates of neighbouring pixels.

Each 1/8-resolution pixel holds N candidate labels; a candidate's embedding starts from the left feature, the
right feature warped by its disparity and their group-wise correlation. Layers alternate self edges (attention
among one pixel's candidates) and neighbour edges (attention between candidates of different pixels inside
(shifted) windows, with relative-position encodings in queries, keys and values).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from stereo.models.nmrf.layers import (Mlp, drop_path_or_identity, fourier_coord_embed, relative_position_index,
                                       shifted_window_region_mask, to_2tuple, window_self_edge_mask)
from stereo.models.nmrf.proposal import from_windows, to_windows


class SelfEdgeAttention(nn.Module):
    """Pre-norm attention among one pixel's candidates (`self_nmp`); queries/keys see the disparity code."""

    def __init__(self, dim: int, qk_dim: int, num_heads: int = 8):
        super().__init__()
        self.num_heads = num_heads
        self.scale = (dim // num_heads) ** -0.5
        self.norm1 = nn.LayerNorm(dim)
        self.q, self.k, self.v = nn.Linear(qk_dim, dim), nn.Linear(qk_dim, dim), nn.Linear(dim, dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, labels: torch.Tensor, code: torch.Tensor) -> torch.Tensor:
        M, N, C = labels.shape
        h = self.num_heads
        x = self.norm1(labels)
        qk = torch.cat((x, code), dim=-1)
        q = self.q(qk).view(M, N, h, C // h).transpose(1, 2)
        k = self.k(qk).view(M, N, h, C // h).transpose(1, 2)
        v = self.v(x).view(M, N, h, C // h).transpose(1, 2)
        attn = F.softmax((q @ k.transpose(-2, -1)) * self.scale, dim=-1)
        out = (attn @ v).transpose(1, 2).reshape(M, N, C)
        return labels + self.proj(out)


class NeighbourWindowAttention(nn.Module):
    """Window attention between the candidates of different pixels with relative-position encodings added to
    query–key products (both ways) and to the values (`relative_position_enc_table`, 3·dim per offset)."""

    def __init__(self, dim: int, window: tuple[int, int], shift: int, num_heads: int):
        super().__init__()
        self.window, self.shift, self.num_heads = window, shift, num_heads
        self.scale = (dim // num_heads) ** -0.5
        self.relative_position_enc_table = nn.Parameter(
            torch.zeros((2 * window[0] - 1) * (2 * window[1] - 1), dim * 3))
        self.register_buffer("relative_position_index", relative_position_index(window))

    def forward(self, qkv: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        """qkv [B, H, W, N, 3C]; mask [1 or nW, T, T] additive (T = wh·ww·N) → [B, H, W, N, C]."""
        B, H, W, N, _ = qkv.shape
        wh, ww = self.window
        if self.shift:
            qkv = torch.roll(qkv, shifts=(-self.shift, -self.shift), dims=(1, 2))
        query, key, value = qkv.chunk(3, dim=-1)
        q = to_windows(query, wh, ww, self.num_heads)
        k = to_windows(key, wh, ww, self.num_heads)
        v = to_windows(value, wh, ww, self.num_heads)
        P = wh * ww
        rpe = self.relative_position_enc_table[self.relative_position_index.view(-1)].view(P, P, self.num_heads, -1)
        q_embed, k_embed, v_embed = rpe.chunk(3, dim=-1)                   # [P, P, heads, d] per position pair
        q = q * self.scale
        q_embed = q_embed * self.scale
        # The encodings depend on the two pixels, not on their candidates: the query-side term is computed per
        # (query token, key pixel) and the key-side term per (query pixel, key token), then spread over the other
        # side's N candidates by a one-hot matmul (N times fewer products than on the T×T token grid, and dense
        # tensors in backward, unlike broadcasting).
        Bw, h, T, d = q.shape
        q5, k5 = q.view(Bw, h, P, N, d), k.view(Bw, h, P, N, d)
        by_query = torch.einsum("bhpnc,pqhc->bhpnq", q5, k_embed).reshape(Bw, h, T, P)
        by_key = torch.einsum("bhqmc,pqhc->bhpqm", k5, q_embed).reshape(Bw, h, P, T)
        attn = q @ k.transpose(-2, -1)
        if N == 1:
            attn = attn + by_query + by_key
        else:
            spread = torch.eye(P, dtype=q.dtype, device=q.device).repeat_interleave(N, dim=0)   # [T, P] one-hot
            attn = attn + by_query @ spread.t() + spread @ by_key
        if mask is not None:
            attn = (attn.view(B, -1, self.num_heads, T, T) + mask[None, :, None]).view(-1, self.num_heads, T, T)
        attn = F.softmax(attn, dim=-1, dtype=attn.dtype)
        per_pixel = attn if N == 1 else attn @ spread          # attention summed over each key pixel's candidates
        x = attn @ v + torch.einsum("bhpnq,pqhc->bhpnc", per_pixel.view(Bw, h, P, N, P), v_embed).reshape(Bw, h, T, d)
        x = from_windows(x, B, H, W, wh, ww, N)
        if self.shift:
            x = torch.roll(x, shifts=(self.shift, self.shift), dims=(1, 2))
        return x


class WindowMessagePassing(nn.Module):
    """Pre-norm block (`nmp`): window attention over [embedding, disparity code], projection, MLP."""

    def __init__(self, dim: int, qkv_dim: int, num_heads: int, window: int, shift: int, mlp_ratio: float = 4.0,
                 drop_path: float = 0.0, drop: float = 0.0, act_layer=nn.GELU):
        super().__init__()
        self.window, self.shift = window, shift
        self.qkv = nn.Linear(qkv_dim, 3 * dim)
        self.norm1 = nn.LayerNorm(dim)
        self.attn = NeighbourWindowAttention(dim, to_2tuple(window), shift, num_heads)
        self.proj = nn.Linear(dim, dim)
        self.proj_drop = nn.Dropout(drop)
        self.drop_path = drop_path_or_identity(drop_path)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio), act_layer=act_layer, drop=drop)

    def forward(self, labels, code, mask, H, W):
        M, N, C = labels.shape
        x = torch.cat((self.norm1(labels), code), dim=-1).view(M // (H * W), H, W, N, -1)
        msg = self.proj_drop(self.proj(self.attn(self.qkv(x), mask))).reshape(M, N, C)
        out = labels + self.drop_path(msg)
        return out + self.drop_path(self.mlp(self.norm2(out)))


class InferenceLayer(nn.Module):
    def __init__(self, embed_dim: int, mlp_ratio: float, window_size: int, shift_size: int, n_heads: int,
                 drop_path: float = 0.0, dropout: float = 0.0):
        super().__init__()
        self.window_size, self.shift_size = window_size, shift_size
        self.self_nmp = SelfEdgeAttention(embed_dim, embed_dim + 31, n_heads)
        self.nmp = WindowMessagePassing(embed_dim, embed_dim + 31, n_heads, window_size, shift_size, mlp_ratio,
                                        drop_path, dropout)

    def forward(self, labels, code, mask, H, W):
        return self.nmp(self.self_nmp(labels, code), code, mask, H, W)


def warp_by_disparity(fmap: torch.Tensor, disp: torch.Tensor) -> torch.Tensor:
    """fmap [B, C, H, W] sampled at x − d (bilinear, align_corners=True, zeros outside) for the N disparities
    per pixel in disp [B·H·W, N] → [B, C, H, W, N]."""
    B, C, H, W = fmap.shape
    N = disp.shape[1]
    with torch.no_grad():
        xs = torch.arange(W, device=fmap.device, dtype=torch.float32).view(1, 1, W, 1)
        ys = torch.arange(H, device=fmap.device, dtype=torch.float32).view(1, H, 1, 1)
        gx = xs - disp.reshape(B, H, W, N)
        gy = ys.expand(B, H, W, N)
        grid = torch.stack((2 * gx / (W - 1) - 1, 2 * gy / (H - 1) - 1), dim=-1).reshape(B, H, W * N, 2)
    return F.grid_sample(fmap, grid, mode="bilinear", padding_mode="zeros", align_corners=True).view(B, C, H, W, N)


def pad_split(size: int, window: int) -> tuple[int, int]:
    """Padding (before, after) that makes `size` a multiple of `window`, split evenly."""
    total = (window - size % window) % window
    return total // 2, total - total // 2


class Inference(nn.Module):
    """Candidate embeddings → `layers` of message passing (padded to whole windows) → normalised embeddings
    [n_out, B·H·W, N, C] (every layer's in training, the last one's in eval)."""

    code_normalizer = 3.14 / 64

    def __init__(self, cost_group: int, dim: int, layers: nn.ModuleList, norm: nn.Module,
                 return_intermediate: bool = True):
        super().__init__()
        self.ffn = Mlp(dim + cost_group, dim, dim)
        self.layers, self.norm = layers, norm
        self.cost_group, self.return_intermediate = cost_group, return_intermediate

    def correlation(self, fmap1: torch.Tensor, warped: torch.Tensor) -> torch.Tensor:
        """fmap1 [B, C, H, W], warped [B, C, H, W, N] → group-wise correlation [B·H·W, N, G]."""
        B, C, H, W, N = warped.shape
        G = self.cost_group
        corr = (fmap1.view(B, G, C // G, H, W, 1) * warped.view(B, G, C // G, H, W, N)).mean(dim=2)
        return corr.permute(0, 2, 3, 4, 1).reshape(B * H * W, N, G)

    def embed(self, labels, fmap1, fmap2, fmap1_gw, fmap2_gw):
        B, C, H, W = fmap1.shape
        N = labels.shape[-1]
        corr = self.correlation(fmap1_gw, warp_by_disparity(fmap2_gw, labels))
        warped = warp_by_disparity(fmap2, labels)
        feat = torch.cat((fmap1.unsqueeze(-1).expand(B, C, H, W, N), warped), dim=1)
        feat = feat.permute(0, 2, 3, 4, 1).reshape(B * H * W, N, -1)
        return self.ffn(torch.cat((feat, corr), dim=-1))

    def masks(self, size, N, device):
        window = self.layers[0].window_size
        masks = [window_self_edge_mask((window, window, N), device)[None]]
        if len(self.layers) >= 2:
            region = shifted_window_region_mask(size, (window, window), self.layers[1].shift_size, float("-inf"),
                                                device)
            region = region.repeat_interleave(N, dim=1).repeat_interleave(N, dim=2)
            masks.append(region + masks[0])
        return masks

    def forward(self, labels: torch.Tensor, fmap1, fmap2, fmap1_gw, fmap2_gw) -> torch.Tensor:
        """labels [B·H·W, N] in this level's pixels; features [B, C, H, W]."""
        B, _, H, W = fmap1.shape
        N = labels.shape[-1]
        x = self.embed(labels, fmap1, fmap2, fmap1_gw, fmap2_gw)
        code = fourier_coord_embed(labels.unsqueeze(-1), 15, self.code_normalizer)
        window = self.layers[0].window_size
        (top, bottom), (left, right) = pad_split(H, window), pad_split(W, window)
        Hp, Wp = H + top + bottom, W + left + right
        if Hp != H or Wp != W:
            pad = (0, 0, 0, 0, left, right, top, bottom)
            x = F.pad(x.view(B, H, W, N, -1), pad).reshape(B * Hp * Wp, N, -1)
            code = F.pad(code.view(B, H, W, N, -1), pad).reshape(B * Hp * Wp, N, -1)
        masks = self.masks((Hp, Wp), N, labels.device)

        def crop(t):
            return t.view(B, Hp, Wp, N, -1)[:, top:top + H, left:left + W].reshape(B * H * W, N, -1)

        keep_all = self.return_intermediate and self.training
        outs = []
        for i, layer in enumerate(self.layers):
            x = layer(x, code, masks[i % 2], Hp, Wp)
            if keep_all and i < len(self.layers) - 1:
                outs.append(self.norm(crop(x)))
        outs.append(self.norm(crop(x)))
        return torch.stack(outs)
