"""Multi-scale deformable attention (Zhu et al., Deformable DETR) on `grid_sample`.

Each query attends to `n_points` locations per head and level, placed at learned offsets around its reference
point, and mixes the bilinearly sampled values with softmax weights. Sampling is `grid_sample` (bilinear, zero
padding, align_corners=False) on every device: the semantics of the CUDA kernel upstream compiles, which we do not
need.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


def deformable_sample(value: torch.Tensor, shapes: list[tuple[int, int]], locations: torch.Tensor,
                      weights: torch.Tensor) -> torch.Tensor:
    """value [N, ΣHW, M, D]; locations [N, Lq, M, L, P, 2] in [0, 1] (x, y); weights [N, Lq, M, L, P]
    → [N, Lq, M·D]."""
    batch, _, heads, channels = value.shape
    queries, levels, points = locations.shape[1], locations.shape[3], locations.shape[4]
    # every (image, head) pair is one grid_sample batch entry; grid_sample wants coordinates in [-1, 1]
    grid = (locations * 2 - 1).permute(0, 2, 1, 3, 4, 5).flatten(0, 1)      # [N·M, Lq, L, P, 2]
    samples, start = [], 0
    for level, (h, w) in enumerate(shapes):
        maps = value[:, start:start + h * w].permute(0, 2, 3, 1).reshape(batch * heads, channels, h, w)
        samples.append(F.grid_sample(maps, grid[:, :, level], mode="bilinear", padding_mode="zeros",
                                     align_corners=False))                     # [N·M, D, Lq, P]
        start += h * w
    # the weighted sum over every level's points at once: [N·M, D, Lq]
    mix = weights.permute(0, 2, 1, 3, 4).reshape(batch * heads, 1, queries, levels * points)
    out = (torch.cat(samples, dim=-1) * mix).sum(-1)
    return out.view(batch, heads * channels, queries).permute(0, 2, 1).contiguous()


class MSDeformAttn(nn.Module):
    """Deformable attention over `n_levels` feature maps; `ratio` shrinks the value width (d_model·ratio)."""

    def __init__(self, d_model: int = 256, n_levels: int = 4, n_heads: int = 8, n_points: int = 4,
                 ratio: float = 1.0):
        super().__init__()
        if d_model % n_heads:
            raise ValueError(f"d_model {d_model} must be divisible by n_heads {n_heads}")
        self.d_model, self.n_levels, self.n_heads, self.n_points, self.ratio = d_model, n_levels, n_heads, n_points, ratio
        self.value_dim = int(d_model * ratio)
        self.sampling_offsets = nn.Linear(d_model, n_heads * n_levels * n_points * 2)
        self.attention_weights = nn.Linear(d_model, n_heads * n_levels * n_points)
        self.value_proj = nn.Linear(d_model, self.value_dim)
        self.output_proj = nn.Linear(self.value_dim, d_model)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Offsets start as a fixed pattern: head h looks along the angle 2πh/heads (direction scaled onto the
        unit square's border), its point i at i+1 times that step, the same on every level; their weights are
        zero. Attention starts uniform (zero weight and bias); value/output projections are Xavier, bias 0."""
        heads, levels, points = self.n_heads, self.n_levels, self.n_points
        theta = torch.arange(heads, dtype=torch.float32) * (2.0 * math.pi / heads)
        step = torch.stack((theta.cos(), theta.sin()), dim=1)
        step = step / step.abs().max(dim=1, keepdim=True).values
        reach = torch.arange(1, points + 1, dtype=torch.float32)
        pattern = (step[:, None, None, :] * reach[None, None, :, None]).expand(heads, levels, points, 2)
        for layer, init_weight in ((self.sampling_offsets, nn.init.zeros_), (self.attention_weights, nn.init.zeros_),
                                   (self.value_proj, nn.init.xavier_uniform_),
                                   (self.output_proj, nn.init.xavier_uniform_)):
            init_weight(layer.weight)
            nn.init.zeros_(layer.bias)
        with torch.no_grad():
            self.sampling_offsets.bias.copy_(pattern.reshape(-1))

    def forward(self, query: torch.Tensor, reference_points: torch.Tensor, value_in: torch.Tensor,
                shapes: list[tuple[int, int]]) -> torch.Tensor:
        """query [N, Lq, C]; reference_points [N or 1, Lq, L, 2] (x, y in [0, 1]); value_in [N, ΣHW, C];
        shapes: (H, W) per level."""
        N, Lq, _ = query.shape
        value = self.value_proj(value_in).view(N, value_in.shape[1], self.n_heads, self.value_dim // self.n_heads)
        offsets = self.sampling_offsets(query).view(N, Lq, self.n_heads, self.n_levels, self.n_points, 2)
        weights = self.attention_weights(query).view(N, Lq, self.n_heads, self.n_levels * self.n_points)
        weights = F.softmax(weights, -1).view(N, Lq, self.n_heads, self.n_levels, self.n_points)
        normalizer = torch.tensor([[w, h] for h, w in shapes], dtype=query.dtype, device=query.device)
        locations = reference_points[:, :, None, :, None, :] + offsets / normalizer[None, None, None, :, None, :]
        return self.output_proj(deformable_sample(value, shapes, locations, weights))
