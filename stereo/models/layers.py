"""Building blocks shared by the built-in networks: conv blocks, padding, cost volumes, disparity regression,
convex upsampling."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from stereo.errors import ModelError


def norm2d(kind: str, channels: int) -> nn.Module:
    """`batch` (the papers), `group` (batch-size independent: DDP-exact, tiny batches), `instance`, `none`."""
    if kind == "batch":
        return nn.BatchNorm2d(channels)
    if kind == "group":
        return nn.GroupNorm(min(8, channels), channels)
    if kind == "instance":
        return nn.InstanceNorm2d(channels, affine=True)
    if kind == "none":
        return nn.Identity()
    raise ModelError(f"unknown norm {kind!r}; choose batch, group, instance or none")


def norm3d(kind: str, channels: int) -> nn.Module:
    if kind == "batch":
        return nn.BatchNorm3d(channels)
    if kind == "group":
        return nn.GroupNorm(min(8, channels), channels)
    if kind == "instance":
        return nn.InstanceNorm3d(channels, affine=True)
    if kind == "none":
        return nn.Identity()
    raise ModelError(f"unknown norm {kind!r}; choose batch, group, instance or none")


class ConvBlock(nn.Sequential):
    """conv → norm → (leaky) ReLU, 2D or 3D."""

    def __init__(self, cin: int, cout: int, k: int = 3, stride: int = 1, norm: str = "batch", dims: int = 2,
                 act: bool = True, dilation: int = 1):
        conv = nn.Conv2d if dims == 2 else nn.Conv3d
        layers = [conv(cin, cout, k, stride, padding=dilation * (k // 2), dilation=dilation, bias=norm == "none"),
                  (norm2d if dims == 2 else norm3d)(norm, cout)]
        if act:
            layers.append(nn.LeakyReLU(0.1, inplace=True))
        super().__init__(*layers)


class ResBlock(nn.Module):
    """Two 3×3 convs with a residual connection (projection when the shape changes)."""

    def __init__(self, cin: int, cout: int, stride: int = 1, norm: str = "batch"):
        super().__init__()
        self.body = nn.Sequential(ConvBlock(cin, cout, 3, stride, norm), ConvBlock(cout, cout, 3, 1, norm, act=False))
        self.skip = (nn.Identity() if cin == cout and stride == 1
                     else ConvBlock(cin, cout, 1, stride, norm, act=False))
        self.act = nn.LeakyReLU(0.1, inplace=True)

    def forward(self, x):
        return self.act(self.body(x) + self.skip(x))


def pad_to_multiple(x: torch.Tensor, multiple: int) -> tuple[torch.Tensor, tuple[int, int]]:
    """Replicate-pad bottom/right to a multiple; returns the padded tensor and the original (H, W)."""
    h, w = x.shape[-2:]
    ph, pw = (-h) % multiple, (-w) % multiple
    if ph or pw:
        x = F.pad(x, (0, pw, 0, ph), mode="replicate")
    return x, (h, w)


def correlation_volume(left: torch.Tensor, right: torch.Tensor, num_disp: int) -> torch.Tensor:
    """B×D×H×W: mean over channels of left(x) · right(x − d), 0 where x − d falls outside the image."""
    b, c, h, w = left.shape
    volume = left.new_zeros(b, num_disp, h, w)
    for d in range(num_disp):
        if d == 0:
            volume[:, d] = (left * right).mean(1)
        else:
            volume[:, d, :, d:] = (left[..., d:] * right[..., :-d]).mean(1)
    return volume


def groupwise_correlation_volume(left: torch.Tensor, right: torch.Tensor, num_disp: int,
                                 groups: int) -> torch.Tensor:
    """B×G×D×H×W group-wise correlation (GwcNet): channels split into G groups, mean product per group."""
    b, c, h, w = left.shape
    if c % groups:
        raise ModelError(f"feature channels {c} are not divisible by {groups} groups")
    lg, rg = left.view(b, groups, c // groups, h, w), right.view(b, groups, c // groups, h, w)
    volume = left.new_zeros(b, groups, num_disp, h, w)
    for d in range(num_disp):
        if d == 0:
            volume[:, :, d] = (lg * rg).mean(2)
        else:
            volume[:, :, d, :, d:] = (lg[..., d:] * rg[..., :-d]).mean(2)
    return volume


def soft_argmin(cost: torch.Tensor, dim: int = 1) -> torch.Tensor:
    """Expected disparity index under softmax(cost) along `dim` (cost: higher = more likely), keepdim."""
    prob = F.softmax(cost.float(), dim=dim)
    shape = [1] * cost.ndim
    shape[dim] = cost.shape[dim]
    values = torch.arange(cost.shape[dim], device=cost.device, dtype=prob.dtype).view(shape)
    return (prob * values).sum(dim, keepdim=True)


def convex_upsample(disp: torch.Tensor, mask: torch.Tensor, factor: int) -> torch.Tensor:
    """RAFT-style learned upsampling: each fine pixel is a softmax-weighted mix of the 3×3 coarse neighbours.

    disp: B×1×h×w (already in fine-resolution pixels); mask: B×(9·factor²)×h×w logits → B×1×(h·f)×(w·f).
    """
    b, _, h, w = disp.shape
    mask = F.softmax(mask.float().view(b, 1, 9, factor, factor, h, w), dim=2)
    patches = F.unfold(F.pad(disp.float(), (1, 1, 1, 1), mode="replicate"), 3).view(b, 1, 9, 1, 1, h, w)
    up = (mask * patches).sum(2)                                 # B×1×f×f×h×w
    return up.permute(0, 1, 4, 2, 5, 3).reshape(b, 1, h * factor, w * factor)
