"""LightStereo's feature extractor: a timm MobileNetV2-100 (S/M/L) or EfficientNetV2-RW-S (LX) trunk, cut into
upstream's five stages, and a three-level FPN back to 1/4 resolution.

State-dict names follow OpenStereo's `Backbone` (`conv_stem`, `bn1`, `block0`..`block4`, `fpn_layer4/3/2`,
`out_conv`) so its checkpoints load strictly. timm ≥ 0.6 folds the stem's activation into `bn1`
(BatchNormAct2d), so there is no separate `act1`: the keys and the computation are the same as upstream's
timm 0.4.12 build.
"""
from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from stereo.errors import ModelError
from stereo.models.checkpoint import read_state_dict, strict_mismatch
from stereo.models.timm_import import import_timm

# timm trunk and the channels of its 1/32, 1/16, 1/8, 1/4 stages (deepest first)
TRUNKS = {"MobileNetv2": ("mobilenetv2_100", (160, 96, 32, 24)),
          "EfficientNetv2": ("efficientnetv2_rw_s", (272, 160, 64, 48))}


def leaky_02() -> nn.Module:
    return nn.LeakyReLU(negative_slope=0.2, inplace=True)


def conv_norm_act(cin: int, cout: int, k: int, stride: int = 1, padding: int = 0, norm=None, act=None,
                  transposed: bool = False, **conv_args) -> nn.Sequential:
    """conv (bias-free) → optional norm → optional activation, wrapped as `block` (upstream's Basic(De)Conv2d)."""
    conv = (nn.ConvTranspose2d if transposed else nn.Conv2d)(cin, cout, k, stride, padding, bias=False, **conv_args)
    layers = [conv] + ([norm(cout)] if norm is not None else []) + ([act()] if act is not None else [])
    return _Block(nn.Sequential(*layers))


class _Block(nn.Module):
    """Holds one conv stack under the attribute name `block` (upstream's key spelling)."""

    def __init__(self, block: nn.Sequential):
        super().__init__()
        self.block = block

    def forward(self, x):
        return self.block(x)


class FPNLayer(nn.Module):
    """Upsample the coarser map ×2 (4×4 transposed conv), concatenate with the finer one, fuse with a 3×3 conv."""

    def __init__(self, chan_low: int, chan_high: int):
        super().__init__()
        self.deconv = conv_norm_act(chan_low, chan_high, 4, 2, 1, nn.BatchNorm2d, leaky_02, transposed=True)
        self.conv = conv_norm_act(chan_high * 2, chan_high, 3, 1, 1, nn.BatchNorm2d, leaky_02)

    def forward(self, low, high):
        return self.conv(torch.cat([high, self.deconv(low)], 1))


class Backbone(nn.Module):
    """Returns [1/4, 1/8, 1/16, 1/32] features of one image (channels `output_channels`)."""

    def __init__(self, backbone: str = "MobileNetv2", pretrained: str | Path | None = None):
        super().__init__()
        if backbone not in TRUNKS:
            raise ModelError(f"LightStereo backbone {backbone!r} unknown; choose {', '.join(TRUNKS)}")
        timm_name, channels = TRUNKS[backbone]
        self.timm_name = timm_name
        trunk = import_timm().create_model(timm_name, pretrained=False, features_only=True)
        if pretrained:
            load_imagenet_weights(trunk, pretrained, timm_name)
        self.conv_stem = trunk.conv_stem
        self.bn1 = trunk.bn1                 # BatchNormAct2d: the stem's norm and activation
        self.block0 = trunk.blocks[0]
        self.block1 = trunk.blocks[1]
        self.block2 = trunk.blocks[2]
        self.block3 = trunk.blocks[3:5]
        self.block4 = trunk.blocks[5]
        self.fpn_layer4 = FPNLayer(channels[0], channels[1])
        self.fpn_layer3 = FPNLayer(channels[1], channels[2])
        self.fpn_layer2 = FPNLayer(channels[2], channels[3])
        self.out_conv = conv_norm_act(channels[3], channels[3], 3, 1, 1, nn.InstanceNorm2d,
                                      padding_mode="replicate")
        self.output_channels = list(channels[::-1])

    def forward(self, images):
        # the trunk's five stages (strides 2, 4, 8, 16, 32); the 1/2 one feeds only the next stage
        x = self.bn1(self.conv_stem(images))
        trunk = []
        for stage in (self.block0, self.block1, self.block2, self.block3, self.block4):
            x = stage(x)
            trunk.append(x)
        # FPN top-down: from 1/32 fuse 1/16, then 1/8, then 1/4; the finest level gets the output conv
        pyramid = [trunk[-1]]
        for fpn, lateral in zip((self.fpn_layer4, self.fpn_layer3, self.fpn_layer2), trunk[-2:0:-1]):
            pyramid.insert(0, fpn(pyramid[0], lateral))
        pyramid[0] = self.out_conv(pyramid[0])
        return pyramid


def load_imagenet_weights(trunk: nn.Module, path: str | Path, timm_name: str) -> None:
    """Load a local timm ImageNet state dict (e.g. `mobilenetv2_100` weights) into the trunk.

    Classifier/head entries the features-only trunk lacks are ignored; every trunk entry must be present with its
    shape, otherwise ModelError naming the file and the first keys at fault.
    """
    path = Path(path)
    state = read_state_dict(path)
    own = trunk.state_dict()
    state = {k: v for k, v in state.items() if k in own or not k.startswith(("conv_head", "bn2", "classifier"))}
    problem = strict_mismatch(own, state)
    if problem:
        raise ModelError(f"ImageNet weights {path} do not fit timm {timm_name}: {problem}")
    trunk.load_state_dict(state, strict=True)
