"""LightStereo's cost aggregation: a 2D encoder-decoder of MobileNetV2 inverted-residual blocks over the 1/4
correlation volume (disparities as channels), each encoder level re-weighted by an attention map computed from
the left image's features (large separable depth-wise kernels). Names follow OpenStereo's `Aggregation`."""
from __future__ import annotations

from torch import nn
import torch.nn.functional as F


class MobileV2Residual(nn.Module):
    """1×1 expand (ReLU6) → 3×3 depth-wise (ReLU6) → 1×1 project; identity shortcut when shapes allow."""

    def __init__(self, inp: int, oup: int, stride: int, expanse_ratio: int, dilation: int = 1):
        super().__init__()
        hidden = int(inp * expanse_ratio)
        self.use_res_connect = stride == 1 and inp == oup
        self.pwconv = nn.Sequential(nn.Conv2d(inp, hidden, 1, 1, 0, bias=False), nn.BatchNorm2d(hidden),
                                    nn.ReLU6(inplace=True))
        self.dwconv = nn.Sequential(nn.Conv2d(hidden, hidden, 3, stride, dilation, dilation=dilation, groups=hidden,
                                              bias=False), nn.BatchNorm2d(hidden), nn.ReLU6(inplace=True))
        self.pwliner = nn.Sequential(nn.Conv2d(hidden, oup, 1, 1, 0, bias=False), nn.BatchNorm2d(oup))

    def forward(self, x):
        out = self.pwliner(self.dwconv(self.pwconv(x)))
        return x + out if self.use_res_connect else out


class AttentionModule(nn.Module):
    """Multiplies the cost features by a map from the image features (1×1, then 7/11/21 strip convolutions)."""

    def __init__(self, dim: int, img_feat_dim: int):
        super().__init__()
        self.conv0 = nn.Conv2d(img_feat_dim, dim, 1)
        for i, k in enumerate((7, 11, 21)):
            setattr(self, f"conv{i}_1", nn.Conv2d(dim, dim, (1, k), padding=(0, k // 2), groups=dim))
            setattr(self, f"conv{i}_2", nn.Conv2d(dim, dim, (k, 1), padding=(k // 2, 0), groups=dim))
        self.conv3 = nn.Conv2d(dim, dim, 1)

    def forward(self, cost, image_features):
        attn = self.conv0(image_features)
        strip0 = self.conv0_2(self.conv0_1(attn))
        strip1 = self.conv1_2(self.conv1_1(attn))
        strip2 = self.conv2_2(self.conv2_1(attn))
        attn = attn + strip0 + strip1 + strip2
        return self.conv3(attn) * cost


def _blocks(n: int, channels: int, expanse_ratio: int) -> nn.Sequential:
    return nn.Sequential(*[MobileV2Residual(channels, channels, 1, expanse_ratio) for _ in range(n)])


class Aggregation(nn.Module):
    """Three levels (1/4, 1/8, 1/16 of the image; C, 2C, 4C channels), two transposed-conv decoder steps with
    residual redirections; `blocks` = inverted-residual blocks per level (upstream's AGGREGATION_BLOCKS)."""

    def __init__(self, in_channels: int, left_att: bool, blocks, expanse_ratio: int, backbone_channels):
        super().__init__()
        c, r = in_channels, expanse_ratio
        self.left_att = left_att
        self.expanse_ratio = r
        self.conv0 = _blocks(blocks[0], c, r)
        self.conv1 = MobileV2Residual(c, 2 * c, 2, r)
        self.conv2 = _blocks(blocks[1] - 1, 2 * c, r)
        self.conv3 = MobileV2Residual(2 * c, 4 * c, 2, r)
        self.conv4 = _blocks(blocks[2] - 1, 4 * c, r)
        self.conv5 = nn.Sequential(nn.ConvTranspose2d(4 * c, 2 * c, 3, padding=1, output_padding=1, stride=2,
                                                      bias=False), nn.BatchNorm2d(2 * c))
        self.conv6 = nn.Sequential(nn.ConvTranspose2d(2 * c, c, 3, padding=1, output_padding=1, stride=2,
                                                      bias=False), nn.BatchNorm2d(c))
        self.redir1 = MobileV2Residual(c, c, 1, r)
        self.redir2 = MobileV2Residual(2 * c, 2 * c, 1, r)
        if left_att:
            self.att0 = AttentionModule(c, backbone_channels[0])
            self.att2 = AttentionModule(2 * c, backbone_channels[1])
            self.att4 = AttentionModule(4 * c, backbone_channels[2])

    def forward(self, x, features_left):
        # encoder: level i is (stride-2 entry block, blocks at that level, attention by the image's level-i
        # features); level 0 has no entry block. Every level's output is kept as a skip for the decoder.
        levels = ((None, self.conv0, "att0"), (self.conv1, self.conv2, "att2"), (self.conv3, self.conv4, "att4"))
        skips = []
        for image_features, (entry, body, attention) in zip(features_left, levels):
            if entry is not None:
                x = entry(x)
            x = body(x)
            if self.left_att:
                x = getattr(self, attention)(x, image_features)
            skips.append(x)
        # decoder: up ×2, plus the redirected skip of the finer level, ReLU; the coarsest skip is where it starts
        y = skips.pop()
        for up, redirect in ((self.conv5, self.redir2), (self.conv6, self.redir1)):
            y = F.relu(up(y) + redirect(skips.pop()), inplace=True)
        return y
