"""`corr2d-s` / `corr2d-l`: small 2D-aggregation networks of our own design (not LightStereo: see
`stereo.models.lightstereo` for the published model).

Correlation cost volume at 1/4 resolution (max_disp/4 disparity channels), aggregated by a 2D encoder-decoder
that treats disparities as channels and is guided by the left features, soft-argmin regression, and learned
context-guided (convex) upsampling to full resolution. Small enough to train on a CPU.
Inputs of any size: padded (replicate, bottom/right) to a multiple of 32 inside, outputs cropped back.
Training output: [bilinear ×4 of the 1/4 estimate, convex-upsampled estimate], both at input resolution.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from stereo.errors import ModelError
from stereo.models import register_model
from stereo.models.layers import (ConvBlock, ResBlock, convex_upsample, correlation_volume, pad_to_multiple,
                                  soft_argmin)

PAD_MULTIPLE = 32


class FeatureNet(nn.Module):
    """Left/right feature extractor (shared weights): 1/2 stem, then 1/4 features for matching."""

    def __init__(self, stem: int, feat: int, blocks: int, norm: str):
        super().__init__()
        self.stem = nn.Sequential(ConvBlock(3, stem, 3, 2, norm), ResBlock(stem, stem, norm=norm))
        self.down = nn.Sequential(ResBlock(stem, feat, 2, norm), *[ResBlock(feat, feat, norm=norm) for _ in range(blocks)])
        self.proj = nn.Conv2d(feat, feat, 1)

    def forward(self, x):
        f4 = self.down(self.stem(x))
        return f4, self.proj(f4)


class Aggregation(nn.Module):
    """2D hourglass over the cost volume (disparities as channels), guided by left features."""

    def __init__(self, num_disp: int, guide: int, width: int, blocks: int, norm: str):
        super().__init__()
        self.inp = ConvBlock(num_disp + guide, width, 3, 1, norm)
        self.enc1 = nn.Sequential(ResBlock(width, 2 * width, 2, norm), *[ResBlock(2 * width, 2 * width, norm=norm) for _ in range(blocks - 1)])
        self.enc2 = nn.Sequential(ResBlock(2 * width, 4 * width, 2, norm), *[ResBlock(4 * width, 4 * width, norm=norm) for _ in range(blocks - 1)])
        self.dec2 = ConvBlock(4 * width, 2 * width, 3, 1, norm)
        self.dec1 = ConvBlock(2 * width, width, 3, 1, norm)
        self.out = nn.Conv2d(width, num_disp, 3, padding=1)

    def forward(self, cost, guide):
        x0 = self.inp(torch.cat([cost, guide], 1))
        x1 = self.enc1(x0)
        x2 = self.enc2(x1)
        y1 = x1 + self.dec2(F.interpolate(x2, size=x1.shape[-2:], mode="bilinear", align_corners=False))
        y0 = x0 + self.dec1(F.interpolate(y1, size=x0.shape[-2:], mode="bilinear", align_corners=False))
        return cost + self.out(y0)


class Corr2dNet(nn.Module):
    """Correlation volume at 1/4, 2D aggregation, soft-argmin, convex upsampling."""

    loss_weights = (0.3, 1.0)

    def __init__(self, max_disp: int = 192, stem: int = 16, feat: int = 48, width: int = 32, blocks: int = 1,
                 norm: str = "batch"):
        super().__init__()
        if max_disp < 8 or max_disp % 4:
            raise ModelError(f"corr2d: max_disp must be a multiple of 4 (>= 8), got {max_disp}")
        self.max_disp = max_disp
        self.num_disp = max_disp // 4
        self.features = FeatureNet(stem, feat, blocks, norm)
        self.aggregation = Aggregation(self.num_disp, feat, width, blocks, norm)
        self.upsample_mask = nn.Sequential(ConvBlock(feat + 1, width, 3, 1, norm), nn.Conv2d(width, 9 * 16, 1))

    def forward(self, left: torch.Tensor, right: torch.Tensor):
        left, (h, w) = pad_to_multiple(left, PAD_MULTIPLE)
        right, _ = pad_to_multiple(right, PAD_MULTIPLE)
        fl, ml = self.features(left)
        _, mr = self.features(right)
        cost = correlation_volume(ml, mr, self.num_disp)
        cost = self.aggregation(cost, fl)
        disp4 = soft_argmin(cost, 1) * 4.0                       # full-resolution pixels, at 1/4 size
        mask = self.upsample_mask(torch.cat([fl, disp4.to(fl.dtype) / self.max_disp], 1))
        full = convex_upsample(disp4, mask, 4)[..., :h, :w]
        if not self.training:
            return full
        coarse = F.interpolate(disp4, scale_factor=4, mode="bilinear", align_corners=False)[..., :h, :w]
        return [coarse, full]


@register_model("corr2d-s")
def corr2d_s(**args) -> Corr2dNet:
    """Our small net: 1/4 correlation volume, light 2D aggregation, convex upsampling (CPU-trainable, 0.5 M)."""
    return Corr2dNet(**{"stem": 16, "feat": 48, "width": 32, "blocks": 1, **args})


@register_model("corr2d-l")
def corr2d_l(**args) -> Corr2dNet:
    """Our small net, wider: as corr2d-s with wider features and a deeper 2D aggregation (5.3 M)."""
    return Corr2dNet(**{"stem": 32, "feat": 96, "width": 64, "blocks": 3, **args})
