"""Disparity proposal network (DPN): a few disparity candidates per 1/8-resolution pixel.

A group-wise correlation volume is filtered along disparity into a distribution; its local maxima (top 4) are the
label seeds. Each seed becomes an embedding (sampled costs around it + a Fourier code of its value) that is
propagated by attention along image columns and rows (cross-shaped windows of width 1); a head predicts a
residual, giving the candidate labels NMRF's inference then chooses from.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from stereo.models.nmrf.layers import (MLP, Mlp, drop_path_or_identity, fourier_coord_embed, init_linear_and_norm,
                                       window_self_edge_mask)


def correlation_volume(left: torch.Tensor, right: torch.Tensor, max_disp: int, groups: int) -> torch.Tensor:
    """[B, G, D, H, W]: channel-group means of left·right shifted by d, 0 where the match leaves the image."""
    B, C, H, W = left.shape
    volume = left.new_zeros([B, groups, max_disp, H, W])
    for d in range(min(max_disp, W)):
        prod = left[..., d:] * right[..., :W - d]
        volume[:, :, d, :, d:] = prod.view(B, groups, C // groups, H, W - d).mean(dim=2)
    return volume.contiguous()


def to_windows(x: torch.Tensor, wh: int, ww: int, heads: int) -> torch.Tensor:
    """[B, H, W, N, heads·d] → [B·nW, heads, wh·ww·N, d], tokens ordered (row, col, candidate)."""
    B, H, W, N, C = x.shape
    x = x.view(B, H // wh, wh, W // ww, ww, N, heads, C // heads)
    return x.permute(0, 1, 3, 6, 2, 4, 5, 7).reshape(-1, heads, wh * ww * N, C // heads)


def from_windows(x: torch.Tensor, B: int, H: int, W: int, wh: int, ww: int, N: int) -> torch.Tensor:
    """Inverse of `to_windows`: [B·nW, heads, wh·ww·N, d] → [B, H, W, N, heads·d]."""
    heads, d = x.shape[1], x.shape[-1]
    x = x.view(B, H // wh, W // ww, heads, wh, ww, N, d).permute(0, 1, 4, 2, 5, 6, 3, 7)
    return x.reshape(B, H, W, N, heads * d)


class StripeAttention(nn.Module):
    """Attention inside full-height columns (`axis` 0) or full-width rows (`axis` 1) `split_size` wide, between
    all candidates of different pixels; values get a depth-wise-conv positional term (`get_v`) that leaves out a
    token's own other candidates."""

    def __init__(self, dim: int, axis: int, split_size: int = 1, num_heads: int = 8):
        super().__init__()
        self.axis, self.split_size, self.num_heads = axis, split_size, num_heads
        self.scale = (dim // num_heads) ** -0.5
        self.get_v = nn.Conv2d(dim, dim, kernel_size=3, stride=1, padding=1, groups=dim, bias=False)

    def positional_values(self, v: torch.Tensor, wh: int, ww: int):
        """v [B, H, W, N, C] → (values, positional term), both [B·nW, heads, wh·ww·N, d]."""
        B, H, W, N, C = v.shape
        win = v.view(B, H // wh, wh, W // ww, ww, N, C).permute(0, 1, 3, 5, 6, 2, 4).reshape(-1, N, C, wh, ww)
        conv = self.get_v(win.reshape(-1, C, wh, ww)).view(-1, N, C, wh, ww).sum(dim=1, keepdim=True)
        others = (~torch.eye(N, dtype=torch.bool, device=v.device)).float() * -1
        centre = win * self.get_v.weight[:, 0, 1, 1][None, None, :, None, None]
        rpe = conv + torch.einsum("jk,bkdhw->bjdhw", others, centre)
        heads, d = self.num_heads, C // self.num_heads

        def tokens(t):
            return t.view(-1, N, heads, d, wh, ww).permute(0, 2, 4, 5, 1, 3).reshape(-1, heads, wh * ww * N, d)
        return tokens(win), tokens(rpe)

    def forward(self, query, key, value):
        B, H, W, N, _ = query.shape
        wh, ww = (H, self.split_size) if self.axis == 0 else (self.split_size, W)
        pad_h, pad_w = (wh - H % wh) % wh, (ww - W % ww) % ww
        top, left = pad_h // 2, pad_w // 2
        pad = (0, 0, 0, 0, left, pad_w - left, top, pad_h - top)
        if pad_h or pad_w:
            query, key, value = (F.pad(t, pad) for t in (query, key, value))
        Hp, Wp = H + pad_h, W + pad_w
        q = to_windows(query, wh, ww, self.num_heads)
        k = to_windows(key, wh, ww, self.num_heads)
        v, rpe = self.positional_values(value, wh, ww)
        attn = (q * self.scale) @ k.transpose(-2, -1)
        attn = attn + window_self_edge_mask((wh, ww, N), attn.device)[None, None]
        attn = F.softmax(attn, dim=-1, dtype=attn.dtype)
        x = from_windows(attn @ v + rpe, B, Hp, Wp, wh, ww, N)
        return x[:, top:top + H, left:left + W]


class StripeMessagePassing(nn.Module):
    """Pre-norm block: half the heads attend along columns, half along rows; then an MLP (residuals)."""

    def __init__(self, dim: int, qk_dim: int, num_heads: int, split_size: int = 1, mlp_ratio: float = 4.0,
                 drop_path: float = 0.0, dropout: float = 0.0, act_layer=nn.GELU):
        super().__init__()
        self.dim = dim
        self.q, self.k, self.v = nn.Linear(qk_dim, dim), nn.Linear(qk_dim, dim), nn.Linear(dim, dim)
        self.norm1 = nn.LayerNorm(dim)
        self.proj = nn.Linear(dim, dim)
        self.attns = nn.ModuleList(StripeAttention(dim // 2, axis, split_size, num_heads // 2) for axis in (0, 1))
        self.drop_path = drop_path_or_identity(drop_path)
        self.mlp = Mlp(dim, int(dim * mlp_ratio), dim, act_layer=act_layer, drop=dropout)
        self.norm2 = nn.LayerNorm(dim)

    def forward(self, seeds: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        """seeds [B·H·W, N, C]; context [B, H, W, N, C']."""
        B, H, W = context.shape[:3]
        x = self.norm1(seeds).view(B, H, W, *seeds.shape[1:])
        qk = torch.cat((x, context), dim=-1)
        query, key, value = self.q(qk), self.k(qk), self.v(x)
        half = self.dim // 2
        msg = torch.cat([self.attns[0](query[..., :half], key[..., :half], value[..., :half]),
                         self.attns[1](query[..., half:], key[..., half:], value[..., half:])], dim=-1)
        out = seeds + self.drop_path(self.proj(msg.reshape(seeds.shape)))
        return out + self.drop_path(self.mlp(self.norm2(out)))


class PropagationLayer(nn.Module):
    def __init__(self, embed_dim: int, mlp_ratio: float, context_dim: int, split_size: int, n_heads: int,
                 drop_path: float = 0.0, dropout: float = 0.0):
        super().__init__()
        self.nmp = StripeMessagePassing(embed_dim, embed_dim + context_dim, n_heads, split_size, mlp_ratio,
                                        drop_path, dropout)

    def forward(self, seeds, context):
        return self.nmp(seeds, context)


class Propagation(nn.Module):
    """Seed embeddings from the costs around each seed and its disparity code, refined by propagation layers."""

    def __init__(self, embed_dim: int, cost_group: int, layers: nn.ModuleList, norm: nn.Module):
        super().__init__()
        self.cost_encoder = nn.Sequential(nn.Linear(cost_group * 9, embed_dim), nn.GELU(),
                                          nn.Linear(embed_dim, embed_dim))
        self.proj = nn.Linear(embed_dim + 31, embed_dim, bias=False)
        self.layers = layers
        self.norm = norm

    @staticmethod
    def sample_cost(cost_volume: torch.Tensor, seeds: torch.Tensor) -> torch.Tensor:
        """cost_volume [M, G, D], seeds [M, N] int → [M, N, G·9]: costs at seed−4 … seed+4 (clamped)."""
        M, G, D = cost_volume.shape
        N = seeds.shape[1]
        offset = torch.arange(-4, 5, device=cost_volume.device, dtype=seeds.dtype)
        idx = (seeds[..., None] + offset).clamp(0, D - 1).reshape(M, 1, 9 * N).expand(M, G, 9 * N)
        cost = torch.gather(cost_volume, dim=-1, index=idx)
        return cost.view(M, G, N, 9).permute(0, 2, 1, 3).reshape(M, N, G * 9)

    def forward(self, cost_volume, seeds, context):
        N = seeds.shape[-1]
        cost_feat = self.cost_encoder(self.sample_cost(cost_volume, seeds))
        seeds = seeds.float()
        code = fourier_coord_embed(seeds.unsqueeze(-1), 15, 3.14 / 64)
        embed = self.proj(torch.cat((cost_feat, code), dim=-1))
        context = context.unsqueeze(3).expand(*context.shape[:3], N, context.shape[-1])
        for layer in self.layers:
            embed = layer(embed, context)
        return self.norm(embed).unsqueeze(0), seeds


class DPN(nn.Module):
    """cost volume [B, G, D, H, W] + left features → (cost [BHW, G, D], prob [BHW, D], seeds [BHW, N],
    labels [1, BHW, N]) in 1/8-resolution disparity units."""

    def __init__(self, cost_group: int = 4, num_proposals: int = 4, feat_dim: int = 128, context_dim: int = 64,
                 num_prop_layers: int = 5, prop_embed_dim: int = 128, mlp_ratio: float = 4, split_size: int = 1,
                 prop_n_heads: int = 4, drop_path: float = 0.0, dropout: float = 0.0):
        super().__init__()
        self.mlp = nn.Sequential(nn.Conv1d(cost_group, 8, 5, 1, 2), nn.ReLU(inplace=True),
                                 nn.Conv1d(8, 16, 5, 1, 2), nn.ReLU(inplace=True), nn.Conv1d(16, 1, 5, 1, 2))
        self.eps = 1e-3
        self.num_proposals, self.cost_group = num_proposals, cost_group
        self.proj = nn.Sequential(nn.Conv2d(feat_dim, 128, 3, 1, 1, bias=False), nn.InstanceNorm2d(128),
                                  nn.ReLU(inplace=True), nn.Conv2d(128, context_dim, 1, 1, 0, bias=False))
        rates = [r.item() for r in torch.linspace(0, drop_path, num_prop_layers)]
        layers = nn.ModuleList(PropagationLayer(prop_embed_dim, mlp_ratio, context_dim, split_size, prop_n_heads,
                                                rates[i], dropout) for i in range(num_prop_layers))
        self.propagation = Propagation(prop_embed_dim, cost_group, layers, nn.LayerNorm(prop_embed_dim))
        self.prop_head = MLP(prop_embed_dim, prop_embed_dim, 1, 3)
        self.apply(self._init_weights)
        nn.init.zeros_(self.prop_head.layers[-1].weight)
        nn.init.zeros_(self.prop_head.layers[-1].bias)

    @staticmethod
    def _init_weights(m):
        if isinstance(m, (nn.Conv1d, nn.Conv2d)):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            if isinstance(m, nn.Conv1d) and m.bias is not None:
                nn.init.zeros_(m.bias)
        else:
            init_linear_and_norm(m)

    def local_maxima(self, prob: torch.Tensor, k: int) -> torch.Tensor:
        """The k most probable bins among the local maxima of each distribution [M, D] → [M, k] (long).

        A bin that is not a maximum of its 3-neighbourhood is lowered to `eps` (bins already at or below `eps`
        keep their value), so maxima always rank first; the ranking needs no gradient."""
        neighbourhood_max = F.max_pool1d(prob[:, None], kernel_size=3, stride=1, padding=1)[:, 0]
        lowered = torch.where((prob != neighbourhood_max) & (prob > self.eps), self.eps, prob.detach())
        return lowered.topk(k, dim=-1).indices

    def forward(self, cost_volume: torch.Tensor, left_features: list[torch.Tensor]):
        B, G, D, H, W = cost_volume.shape
        # one cost profile per 1/8-resolution pixel, pixels in (batch, row, column) order
        profiles = cost_volume.permute(0, 3, 4, 1, 2).reshape(B * H * W, G, D)
        prob = self.mlp(profiles)[:, 0].softmax(dim=-1)
        context = self.proj(left_features[0]).permute(0, 2, 3, 1)        # [B, H, W, context_dim]
        memory, seeds = self.propagation(profiles, self.local_maxima(prob, self.num_proposals), context)
        # each seed moves by its predicted residual; disparities stay non-negative
        labels = F.relu(seeds[None] + self.prop_head(memory).view(1, *seeds.shape))
        return profiles, prob, seeds, labels
