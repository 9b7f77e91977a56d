"""Small building blocks NMRF shares between its parts (our own versions of the few timm layers upstream uses,
plus the Fourier encodings of positions and disparities)."""
from __future__ import annotations


import torch
import torch.nn.functional as F
from torch import nn


def to_2tuple(x):
    return tuple(x) if isinstance(x, (tuple, list)) else (x, x)


@torch.no_grad()
def trunc_normal_(tensor: torch.Tensor, std: float = 0.02, a: float = -2.0, b: float = 2.0) -> torch.Tensor:
    """Normal(0, std) truncated to [a, b] (absolute bounds, as timm's); used for initialisation only."""
    return nn.init.trunc_normal_(tensor, mean=0.0, std=std, a=a, b=b)


class Mlp(nn.Module):
    """Linear → activation → dropout → linear → dropout (the transformer feed-forward)."""

    def __init__(self, in_features: int, hidden_features: int | None = None, out_features: int | None = None,
                 act_layer=nn.GELU, drop: float = 0.0):
        super().__init__()
        hidden_features = hidden_features or in_features
        self.fc1 = nn.Linear(in_features, hidden_features)
        self.act = act_layer()
        self.fc2 = nn.Linear(hidden_features, out_features or in_features)
        self.drop = nn.Dropout(drop)

    def forward(self, x):
        return self.drop(self.fc2(self.drop(self.act(self.fc1(x)))))


class DropPath(nn.Module):
    """Stochastic depth: drops the whole residual branch per sample with probability `p` in training."""

    def __init__(self, p: float = 0.0):
        super().__init__()
        self.p = p

    def forward(self, x):
        if self.p == 0.0 or not self.training:
            return x
        keep = 1.0 - self.p
        mask = x.new_empty((x.shape[0],) + (1,) * (x.ndim - 1)).bernoulli_(keep)
        return x * mask / keep


def drop_path_or_identity(p: float) -> nn.Module:
    return DropPath(p) if p > 0 else nn.Identity()


class MLP(nn.Module):
    """`num_layers` linear layers with ReLU between them (NMRF's prediction heads)."""

    def __init__(self, input_dim: int, hidden_dim: int, output_dim: int, num_layers: int):
        super().__init__()
        dims = [input_dim] + [hidden_dim] * (num_layers - 1) + [output_dim]
        self.layers = nn.ModuleList(nn.Linear(i, o) for i, o in zip(dims[:-1], dims[1:]))

    def forward(self, x):
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < last:
                x = F.relu(x)
        return x


def fourier_coord_embed(coord: torch.Tensor, n_freqs: int = 15, normalizer: float = 3.14 / 512) -> torch.Tensor:
    """[..., D] values → [..., D·(2·n_freqs+1)]: sin and cos at octave frequencies, then the scaled value."""
    freqs = 2 ** torch.linspace(0, n_freqs - 1, n_freqs, device=coord.device)
    scaled = coord.unsqueeze(-1) * normalizer                     # [..., D, 1]
    angles = scaled * freqs                                        # [..., D, F]
    embed = torch.cat([angles.sin(), angles.cos(), scaled], dim=-1)  # [..., D, 2F+1]
    return embed.flatten(-2)


def window_self_edge_mask(window: tuple[int, int, int], device=None) -> torch.Tensor:
    """Additive mask over the tokens of one window, ordered (row, col, candidate): −inf between different
    candidates of the same pixel (no message along self edges), 0 elsewhere and on the diagonal."""
    h, w, n = window
    token = torch.arange(h * w * n, device=device)
    pixel = token.div(n, rounding_mode="floor")
    other_candidate = (pixel[:, None] == pixel[None, :]) & (token[:, None] != token[None, :])
    # built out of place: an in-place diagonal fill becomes as_strided_scatter, which ONNX cannot express
    return torch.zeros(other_candidate.shape, device=device).masked_fill(other_candidate, float("-inf"))


def shifted_window_region_mask(size: tuple[int, int], window: tuple[int, int], shift: int, fill: float,
                               device=None) -> torch.Tensor:
    """Swin's mask for cyclically shifted windows: [num_windows, wh·ww, wh·ww], `fill` between tokens that came
    from different image regions, 0 within one."""
    H, W = size
    wh, ww = window
    regions = torch.zeros((H, W), device=device)
    label = 0
    for hs in (slice(0, -wh), slice(-wh, -shift), slice(-shift, None)):
        for ws in (slice(0, -ww), slice(-ww, -shift), slice(-shift, None)):
            regions[hs, ws] = label
            label += 1
    windows = regions.reshape(H // wh, wh, W // ww, ww).permute(0, 2, 1, 3).reshape(-1, wh * ww)
    diff = windows[:, None, :] - windows[:, :, None]
    return torch.zeros_like(diff).masked_fill(diff != 0, fill)


def relative_position_index(window: tuple[int, int]) -> torch.Tensor:
    """[wh·ww, wh·ww] int64 index into a (2wh−1)(2ww−1) table of relative offsets (Swin's layout)."""
    wh, ww = window
    coords = torch.stack(torch.meshgrid(torch.arange(wh), torch.arange(ww), indexing="ij")).flatten(1)
    rel = (coords[:, :, None] - coords[:, None, :]).permute(1, 2, 0)
    return (rel[..., 0] + wh - 1) * (2 * ww - 1) + (rel[..., 1] + ww - 1)


def init_linear_and_norm(m: nn.Module) -> None:
    """The transformer initialisation upstream applies module by module: linear weights N(0, 0.02) truncated,
    zero biases; LayerNorm/BatchNorm scale 1, shift 0."""
    is_norm = isinstance(m, (nn.LayerNorm, nn.BatchNorm2d)) and m.weight is not None
    if not (is_norm or isinstance(m, nn.Linear)):
        return
    if is_norm:
        nn.init.ones_(m.weight)
    else:
        trunc_normal_(m.weight, std=0.02)
    if m.bias is not None:
        nn.init.zeros_(m.bias)
