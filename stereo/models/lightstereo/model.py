"""LightStereo (Guo et al., OpenStereo's `cfgs/lightstereo/lightstereo_*_sceneflow.yaml`): S, M, L, LX.

Shared-weight backbone (timm trunk + FPN) → correlation volume at 1/4 with max_disp/4 channels → MobileNetV2
aggregation with left attention → soft-argmin → context upsampling (softmax weights over the 3×3 neighbours of
the 1/4 estimate, predicted from the 1/4 features and a 1/2 image stem). State-dict names, shapes and order are
upstream's, so OpenStereo checkpoints load with strict=True.

Our contract differs from upstream's only at the edges: `forward(left, right)` takes the normalised tensors
(upstream: a dict), pads bottom/right (replicate) to a multiple of 32 and crops back (upstream needs /32
inputs), returns B×1×H×W in eval mode and [disp_4, disp_pred] in train mode (upstream: a dict), and
`model.loss` is upstream's loss.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from stereo.errors import ModelError
from stereo.models import register_model
from stereo.models.layers import correlation_volume, pad_to_multiple, soft_argmin
from stereo.models.lightstereo.aggregation import Aggregation
from stereo.models.lightstereo.backbone import Backbone, FPNLayer, conv_norm_act
from stereo.models.lightstereo.loss import lightstereo_loss

PAD_MULTIPLE = 32
COST_CHANNELS = 48      # upstream's fixed aggregation width (= max_disp/4 for the published 192)

# upstream's MODEL blocks: backbone, EXPANSE_RATIO, AGGREGATION_BLOCKS
VARIANTS = {"s": ("MobileNetv2", 4, (1, 2, 4)), "m": ("MobileNetv2", 4, (4, 8, 16)),
            "l": ("MobileNetv2", 8, (8, 16, 32)), "lx": ("EfficientNetv2", 8, (8, 16, 32))}


def context_upsample(disp_low: torch.Tensor, weights: torch.Tensor, scale: int = 4) -> torch.Tensor:
    """Each fine pixel = Σ weights · the 3×3 neighbourhood (zero-padded) of its coarse pixel; B×1×h×w → B×H×W."""
    b, _, h, w = disp_low.shape
    neighbours = F.unfold(disp_low, kernel_size=3, dilation=1, padding=1).reshape(b, -1, h, w)
    neighbours = F.interpolate(neighbours, (h * scale, w * scale), mode="nearest")
    return (neighbours * weights).sum(1)


class LightStereo(nn.Module):
    """LightStereo: timm backbone + FPN, 1/4 correlation, MobileNetV2 aggregation with left attention."""

    random_init_warning: str | None = None   # what training from scratch deviates from (without backbone_weights)

    def __init__(self, max_disp: int = 192, backbone: str = "MobileNetv2", expanse_ratio: int = 4,
                 aggregation_blocks=(1, 2, 4), left_att: bool = True, backbone_weights: str | None = None,
                 pretrained_backbone: str | None = None):
        super().__init__()
        if backbone_weights and pretrained_backbone:
            raise ModelError("LightStereo: give the ImageNet backbone file once, as backbone_weights "
                             "(pretrained_backbone is its old name)")
        if max_disp != 4 * COST_CHANNELS:
            raise ModelError(f"LightStereo: max_disp must be {4 * COST_CHANNELS} (its aggregation is built for "
                             f"{COST_CHANNELS} disparity channels at 1/4), got {max_disp}")
        if len(aggregation_blocks) != 3 or min(aggregation_blocks) < 1:
            raise ModelError(f"LightStereo: aggregation_blocks needs three counts >= 1, got {aggregation_blocks}")
        self.max_disp = max_disp
        self.left_att = left_att
        self.backbone = Backbone(backbone, backbone_weights or pretrained_backbone)
        if not (backbone_weights or pretrained_backbone):   # upstream's trunk starts from timm's ImageNet weights
            self.random_init_warning = (f"LightStereo is trained from random weights: upstream starts its "
                                        f"{self.backbone.timm_name} trunk from ImageNet; give a local timm file "
                                        f"as the model argument backbone_weights: FILE to follow it")
        channels = self.backbone.output_channels
        self.cost_agg = Aggregation(COST_CHANNELS, left_att, list(aggregation_blocks), expanse_ratio, channels)
        self.refine_1 = nn.Sequential(
            conv_norm_act(channels[0], 24, 3, 1, 1, nn.InstanceNorm2d, nn.LeakyReLU),
            conv_norm_act(24, 24, 3, 1, 1, nn.InstanceNorm2d, nn.ReLU))
        self.stem_2 = nn.Sequential(
            conv_norm_act(3, 16, 3, 2, 1, nn.BatchNorm2d, nn.LeakyReLU),
            conv_norm_act(16, 16, 3, 1, 1, nn.BatchNorm2d, nn.ReLU))
        self.refine_2 = FPNLayer(24, 16)
        self.refine_3 = conv_norm_act(16, 9, 4, 2, 1, transposed=True)

    def forward(self, left: torch.Tensor, right: torch.Tensor):
        left, (h, w) = pad_to_multiple(left, PAD_MULTIPLE)
        right, _ = pad_to_multiple(right, PAD_MULTIPLE)
        features_left = self.backbone(left)
        features_right = self.backbone(right)
        cost = correlation_volume(features_left[0], features_right[0], self.max_disp // 4)
        cost = self.cost_agg(cost, features_left)
        init_disp = soft_argmin(cost, 1)                                   # B×1×H/4×W/4, in 1/4 pixels
        spx = self.refine_3(self.refine_2(self.refine_1(features_left[0]), self.stem_2(left)))
        weights = F.softmax(spx, 1)
        disp_pred = context_upsample(init_disp * 4.0, weights.float()).unsqueeze(1)[..., :h, :w]
        if not self.training:
            return disp_pred
        disp_4 = F.interpolate(init_disp, left.shape[2:], mode="bilinear", align_corners=False) * 4
        return [disp_4[..., :h, :w], disp_pred]

    def loss(self, output, disp, valid):
        """Upstream's loss (see `stereo.models.lightstereo.loss`)."""
        return lightstereo_loss(output, disp, valid, self.max_disp)


def _variant(key: str, args: dict) -> LightStereo:
    backbone, ratio, blocks = VARIANTS[key]
    return LightStereo(**{"backbone": backbone, "expanse_ratio": ratio, "aggregation_blocks": blocks, **args})


@register_model("lightstereo-s")
def lightstereo_s(**args) -> LightStereo:
    """LightStereo-S (OpenStereo): MobileNetV2-100 + FPN, aggregation blocks 1/2/4, expansion 4; 3.44 M parameters."""
    return _variant("s", args)


@register_model("lightstereo-m")
def lightstereo_m(**args) -> LightStereo:
    """LightStereo-M (OpenStereo): MobileNetV2-100 + FPN, aggregation blocks 4/8/16, expansion 4; 7.64 M parameters."""
    return _variant("m", args)


@register_model("lightstereo-l")
def lightstereo_l(**args) -> LightStereo:
    """LightStereo-L (OpenStereo): MobileNetV2-100 + FPN, aggregation blocks 8/16/32, expansion 8; 24.3 M parameters."""
    return _variant("l", args)


@register_model("lightstereo-lx")
def lightstereo_lx(**args) -> LightStereo:
    """LightStereo-LX (OpenStereo): EfficientNetV2-RW-S + FPN, blocks 8/16/32, expansion 8; 45.6 M parameters."""
    return _variant("lx", args)
