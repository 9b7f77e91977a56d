"""NMRF's image encoder for the Swin-T variant: Swin-T features at strides 4..32, fused by a deformable-attention
neck into one 1/4-resolution map (`image_encoder.backbone.*`, `image_encoder.neck.*`), returned with its 2×
average-pooled 1/8 copy."""
from __future__ import annotations

import math
from functools import partial

import torch
import torch.nn.functional as F
from torch import nn

from stereo.models.nmrf.deform_attn import MSDeformAttn
from stereo.models.nmrf.layers import drop_path_or_identity, init_linear_and_norm
from stereo.models.nmrf.swin import SwinTransformer

NeckNorm = partial(nn.LayerNorm, eps=1e-6)


def reference_points(h: int, w: int, device) -> torch.Tensor:
    """Pixel centres of an h×w grid normalised to [0, 1], as [1, h·w, 1, 2] (x, y)."""
    ys, xs = torch.meshgrid(torch.linspace(0.5, h - 0.5, h, dtype=torch.float32, device=device),
                            torch.linspace(0.5, w - 0.5, w, dtype=torch.float32, device=device), indexing="ij")
    return torch.stack((xs.reshape(-1)[None] / w, ys.reshape(-1)[None] / h), -1)[:, :, None]


class DWConv(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.dwconv = nn.Conv2d(dim, dim, 3, 1, 1, bias=True, groups=dim)

    def forward(self, x, H, W):
        B, N, C = x.shape
        return self.dwconv(x.transpose(1, 2).reshape(B, C, H, W)).flatten(2).transpose(1, 2)


class ConvFFN(nn.Module):
    """Feed-forward with a depth-wise 3×3 convolution between the two projections."""

    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.dwconv = DWConv(hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x, H, W):
        return self.fc2(self.act(self.dwconv(self.fc1(x), H, W)))


class Extractor(nn.Module):
    """The 1/4-resolution query map gathers from one backbone level by deformable attention, then a ConvFFN."""

    def __init__(self, dim: int, num_heads: int = 8, n_points: int = 4, deform_ratio: float = 1.0,
                 cffn_ratio: float = 0.25, drop_path: float = 0.0):
        super().__init__()
        self.query_norm = NeckNorm(dim)
        self.feat_norm = NeckNorm(dim)
        self.attn = MSDeformAttn(d_model=dim, n_levels=1, n_heads=num_heads, n_points=n_points, ratio=deform_ratio)
        self.ffn = ConvFFN(dim, int(dim * cffn_ratio))
        self.ffn_norm = NeckNorm(dim)
        self.drop_path = drop_path_or_identity(drop_path)

    def forward(self, query, ref, feat, shape, H, W):
        query = query + self.attn(self.query_norm(query), ref, self.feat_norm(feat), [shape])
        return query + self.drop_path(self.ffn(self.ffn_norm(query), H, W))


class ConvStem(nn.Module):
    """Three 3×3 convolutions with instance norm and a max-pool: the image at 1/4 resolution as query tokens."""

    def __init__(self, inplanes: int = 64, out_channels: int = 256):
        super().__init__()
        layers = []
        for i in range(3):
            layers += [nn.Conv2d(3 if i == 0 else inplanes, inplanes, 3, stride=2 if i == 0 else 1, padding=1,
                                 bias=False), nn.InstanceNorm2d(inplanes), nn.ReLU(inplace=True)]
        self.stem = nn.Sequential(*layers, nn.MaxPool2d(kernel_size=3, stride=2, padding=1))
        self.fc = nn.Conv2d(inplanes, out_channels, 1)

    def forward(self, x):
        c = self.fc(self.stem(x))
        return c.flatten(2).transpose(1, 2).contiguous()  # token-major: the residual adds stay sequential


class DeformNeck(nn.Module):
    """Fuses the four backbone levels (coarsening) into the stem's 1/4-resolution tokens."""

    def __init__(self, dim: int, in_channels: list[int], num_heads: int = 8, n_points: int = 4,
                 deform_ratio: float = 1.0, cffn_ratio: float = 0.25, drop_path: float = 0.0):
        super().__init__()
        self.stem = ConvStem(64, dim)
        self.dim = dim
        self.extractors = nn.ModuleList(
            Extractor(dim, num_heads, n_points, deform_ratio, cffn_ratio, drop_path) for _ in in_channels)
        self.fcs = nn.ModuleList(nn.Sequential(NeckNorm(c), nn.Linear(c, dim)) for c in in_channels)

    def forward(self, image: torch.Tensor, features: list[torch.Tensor]) -> torch.Tensor:
        h, w = image.shape[-2:]
        H, W = h // 4, w // 4
        ref = reference_points(H, W, image.device)
        query = self.stem(image)
        for level, (feat, fc, extractor) in enumerate(zip(features, self.fcs, self.extractors)):
            scale = 4 * 2 ** level
            tokens = fc(feat.flatten(2).transpose(1, 2).contiguous())
            query = extractor(query, ref, tokens, (h // scale, w // scale), H, W)
        B, _, C = query.shape
        return query.transpose(1, 2).reshape(B, C, H, W)


class SwinAdaptor(nn.Module):
    """Swin-T + deformable neck → [1/4 map, 1/8 map] with `out_channels` channels.

    `mean`/`std` (0–255 ImageNet statistics) are kept as buffers for checkpoint compatibility; like upstream, the
    forward does not apply them (inputs come normalised).
    """

    def __init__(self, out_channels: int = 128, drop_path_rate: float = 0.0):
        super().__init__()
        self.register_buffer("mean", torch.tensor([123.675, 116.28, 103.53], dtype=torch.float32)[None, :, None, None])
        self.register_buffer("std", torch.tensor([58.395, 57.12, 57.375], dtype=torch.float32)[None, :, None, None])
        self.backbone = SwinTransformer(96, (2, 2, 6, 2), (3, 6, 12, 24), 7, drop_path_rate)
        self.neck = DeformNeck(out_channels, [96, 192, 384, 768], deform_ratio=0.5)
        self.output_dim = out_channels
        self.neck.apply(self._init_neck)
        for m in self.modules():
            if isinstance(m, MSDeformAttn):
                m.reset_parameters()

    @staticmethod
    def _init_neck(m):
        init_linear_and_norm(m)
        if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
            fan_out = m.kernel_size[0] * m.kernel_size[1] * m.out_channels // m.groups
            nn.init.normal_(m.weight, 0.0, math.sqrt(2.0 / fan_out))
            if m.bias is not None:
                nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        out = self.neck(x, self.backbone(x))
        return [out, F.avg_pool2d(out, kernel_size=2, stride=2)]
