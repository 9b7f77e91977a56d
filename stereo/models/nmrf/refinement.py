"""Refinement: one disparity per 1/4-resolution pixel (the median of the chosen coarse labels), re-embedded and
improved by window message passing (no self edges: one candidate per pixel)."""
from __future__ import annotations

from torch import nn

from stereo.models.nmrf.inference import Inference, WindowMessagePassing
from stereo.models.nmrf.layers import shifted_window_region_mask


class RefinementLayer(nn.Module):
    def __init__(self, dim: int, mlp_ratio: float, window_size: int, shift_size: int, n_heads: int,
                 drop_path: float = 0.0, dropout: float = 0.0):
        super().__init__()
        self.window_size, self.shift_size = window_size, shift_size
        self.nmp = WindowMessagePassing(dim, dim + 31, n_heads, window_size, shift_size, mlp_ratio, drop_path,
                                        dropout)

    def forward(self, labels, code, mask, H, W):
        return self.nmp(labels, code, mask, H, W)


class Refinement(Inference):
    """disp [B, H, W] → embeddings [n_out, B·H·W, C]."""

    code_normalizer = 3.14 / 128

    def masks(self, size, N, device):
        window = self.layers[0].window_size
        masks = [None]
        if len(self.layers) >= 2:
            masks.append(shifted_window_region_mask(size, (window, window), self.layers[1].shift_size,
                                                    float("-inf"), device))
        return masks

    def forward(self, disp, fmap1, fmap2, fmap1_gw, fmap2_gw):
        return super().forward(disp.reshape(-1, 1), fmap1, fmap2, fmap1_gw, fmap2_gw).squeeze(-2)
