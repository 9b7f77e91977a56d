"""`gwcnet`: the accuracy-focused 3D network (GwcNet family): group-wise correlation volume at 1/4 resolution,
stacked 3D hourglasses, cost upsampled trilinearly to full resolution and regressed by soft-argmin.

Inputs of any size: padded (replicate, bottom/right) to a multiple of 32 inside, outputs cropped back.
Training output: one full-resolution prediction per hourglass stage (plus the pre-hourglass one), weighted as
in GwcNet (0.5, 0.5, 0.7, 1.0).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from stereo.errors import ModelError
from stereo.models import register_model
from stereo.models.layers import ConvBlock, ResBlock, groupwise_correlation_volume, norm3d, pad_to_multiple, soft_argmin

PAD_MULTIPLE = 32


class GwcFeatures(nn.Module):
    """ResNet-like extractor to 1/4; the concatenation of three stages is the matching feature."""

    def __init__(self, base: int, norm: str):
        super().__init__()
        self.stem = nn.Sequential(ConvBlock(3, base, 3, 2, norm), ConvBlock(base, base, 3, 1, norm),
                                  ResBlock(base, base, norm=norm))
        self.layer2 = nn.Sequential(ResBlock(base, 2 * base, 2, norm), ResBlock(2 * base, 2 * base, norm=norm))
        self.layer3 = nn.Sequential(ResBlock(2 * base, 4 * base, 1, norm), ResBlock(4 * base, 4 * base, norm=norm))
        self.layer4 = nn.Sequential(ResBlock(4 * base, 4 * base, 1, norm), ResBlock(4 * base, 4 * base, norm=norm))
        self.channels = 10 * base

    def forward(self, x):
        l2 = self.layer2(self.stem(x))
        l3 = self.layer3(l2)
        l4 = self.layer4(l3)
        return torch.cat([l2, l3, l4], 1)


class Hourglass3d(nn.Module):
    """Encoder-decoder over (D, H, W) with skip connections (two stride-2 levels)."""

    def __init__(self, c: int, norm: str):
        super().__init__()
        self.down1 = nn.Sequential(ConvBlock(c, 2 * c, 3, 2, norm, dims=3), ConvBlock(2 * c, 2 * c, 3, 1, norm, dims=3))
        self.down2 = nn.Sequential(ConvBlock(2 * c, 4 * c, 3, 2, norm, dims=3), ConvBlock(4 * c, 4 * c, 3, 1, norm, dims=3))
        self.up2 = nn.Sequential(nn.ConvTranspose3d(4 * c, 2 * c, 3, 2, 1, output_padding=1, bias=False), norm3d(norm, 2 * c))
        self.up1 = nn.Sequential(nn.ConvTranspose3d(2 * c, c, 3, 2, 1, output_padding=1, bias=False), norm3d(norm, c))
        self.skip1 = ConvBlock(c, c, 1, 1, norm, dims=3, act=False)
        self.skip2 = ConvBlock(2 * c, 2 * c, 1, 1, norm, dims=3, act=False)

    def forward(self, x):
        d1 = self.down1(x)
        d2 = self.down2(d1)
        u2 = F.leaky_relu(self.up2(d2) + self.skip2(d1), 0.1)
        return F.leaky_relu(self.up1(u2) + self.skip1(x), 0.1)


class GwcNet(nn.Module):
    """Group-wise correlation + 3D hourglass aggregation (accuracy-focused, GPU-sized)."""

    def __init__(self, max_disp: int = 192, base: int = 32, groups: int = 40, volume_channels: int = 32,
                 hourglasses: int = 3, norm: str = "batch"):
        super().__init__()
        if max_disp < 16 or max_disp % 16:
            raise ModelError(f"gwcnet: max_disp must be a multiple of 16, got {max_disp}")
        self.max_disp, self.groups = max_disp, groups
        self.num_disp = max_disp // 4
        self.features = GwcFeatures(base, norm)
        if self.features.channels % groups:
            raise ModelError(f"gwcnet: {self.features.channels} feature channels are not divisible by groups={groups}")
        c = volume_channels
        self.dres0 = nn.Sequential(ConvBlock(groups, c, 3, 1, norm, dims=3), ConvBlock(c, c, 3, 1, norm, dims=3))
        self.dres1 = nn.Sequential(ConvBlock(c, c, 3, 1, norm, dims=3), ConvBlock(c, c, 3, 1, norm, dims=3, act=False))
        self.hourglasses = nn.ModuleList(Hourglass3d(c, norm) for _ in range(hourglasses))
        self.classifiers = nn.ModuleList(
            nn.Sequential(ConvBlock(c, c, 3, 1, norm, dims=3), nn.Conv3d(c, 1, 3, padding=1))
            for _ in range(hourglasses + 1))
        # one weight per stage, GwcNet's (0.5, 0.5, 0.7, 1.0) for three hourglasses
        self.loss_weights = (1.0,) if hourglasses == 0 else (0.5,) * (hourglasses - 1) + (0.7, 1.0)

    def regress(self, cost: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        """B×1×D/4×h×w cost → trilinear to (D, H, W) → soft-argmin → B×1×H×W disparity."""
        cost = F.interpolate(cost.float(), size=(self.max_disp, *size), mode="trilinear", align_corners=False)
        return soft_argmin(cost[:, 0], 1)

    def forward(self, left: torch.Tensor, right: torch.Tensor):
        left, (h, w) = pad_to_multiple(left, PAD_MULTIPLE)
        right, _ = pad_to_multiple(right, PAD_MULTIPLE)
        size = left.shape[-2:]
        volume = groupwise_correlation_volume(self.features(left), self.features(right), self.num_disp, self.groups)
        x = self.dres0(volume)
        x = self.dres1(x) + x
        stages = [x]
        for hourglass in self.hourglasses:
            x = hourglass(x)
            stages.append(x)
        if not self.training:
            return self.regress(self.classifiers[-1](stages[-1]), size)[..., :h, :w]
        return [self.regress(cls(s), size)[..., :h, :w] for cls, s in zip(self.classifiers, stages)]


@register_model("gwcnet")
def gwcnet(**args) -> GwcNet:
    """GwcNet-style: group-wise correlation 3D volume, stacked 3D hourglasses, full-res soft-argmin (accuracy)."""
    return GwcNet(**args)
