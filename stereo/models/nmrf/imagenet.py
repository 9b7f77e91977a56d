"""NMRF-SwinT's ImageNet start: a local Swin-T classification state dict loaded into `image_encoder.backbone`.

Upstream builds its Swin adaptor and loads `swin_tiny_patch4_window7_224.pth` (the original Swin release) into
the backbone before SceneFlow pre-training. Two layouts of that network are accepted here:

- the original release (Microsoft's `swin_tiny_patch4_window7_224.pth`): the weights under a `model` key, patch
  merging at the *end* of each stage (`layers.{i}.downsample`), with the buffers `relative_position_index` and
  `attn_mask` saved alongside;
- timm's `swin_tiny_patch4_window7_224` (timm >= 0.9): patch merging at the *start* of the next stage
  (`layers.{i+1}.downsample`), no buffers, the head as `head.fc`.

Both are mapped onto our names (the original's). The classifier (`norm`, `head`) and the saved buffers are not
weights of the backbone and are dropped (our relative-position index is computed, the shifted-window mask is
built per input size). Every other key must match the backbone's own parameters by name and shape, else
ModelError naming the first mismatches (and, for a Swin of another size, which one the file seems to hold).
"""
from __future__ import annotations

import re
from pathlib import Path

import torch
from torch import nn

from stereo.errors import ModelError
from stereo.models.checkpoint import _is_state_dict, read_file, strict_mismatch, strip_ddp_prefix

# not weights of the backbone: the classifier, and buffers the original release saved with the weights
IGNORED_PREFIXES = ("norm.", "head.")
IGNORED_SUFFIXES = ("relative_position_index", "attn_mask")
SWIN_T_DEPTHS = (2, 2, 6, 2)
SWIN_T_EMBED = 96
KNOWN_SIZES = {(96, (2, 2, 6, 2)): "Swin-T", (96, (2, 2, 18, 2)): "Swin-S", (128, (2, 2, 18, 2)): "Swin-B",
               (192, (2, 2, 18, 2)): "Swin-L"}
_DOWNSAMPLE = re.compile(r"^layers\.(\d+)\.downsample\.")
_BLOCK = re.compile(r"^layers\.(\d+)\.blocks\.(\d+)\.")


def _unwrap(obj, path: Path) -> dict[str, torch.Tensor]:
    """The state dict inside a loaded file: plain, or under `model` / `state_dict` / `model_state`."""
    for key in ("model", "state_dict", "model_state"):
        if isinstance(obj, dict) and key in obj and isinstance(obj[key], dict):
            obj = obj[key]
            break
    if not _is_state_dict(obj):
        found = sorted(map(str, obj))[:8] if isinstance(obj, dict) else type(obj).__name__
        raise ModelError(f"backbone weights {path} hold no Swin state dict (a plain state dict, or one under "
                         f"'model'): found {found}")
    return strip_ddp_prefix(obj)


def swin_layout(state: dict[str, torch.Tensor]) -> str:
    """"timm" when patch merging sits at the start of a stage (no `layers.0.downsample`), else "original"."""
    stages = {int(m.group(1)) for k in state if (m := _DOWNSAMPLE.match(k))}
    return "timm" if stages and 0 not in stages else "original"


def to_original_names(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """timm's names → the original release's: `layers.{i}.downsample` → `layers.{i-1}.downsample`."""
    def rename(key: str) -> str:
        m = _DOWNSAMPLE.match(key)
        return key if m is None else f"layers.{int(m.group(1)) - 1}.downsample." + key[m.end():]
    return {rename(k): v for k, v in state.items()}


def describe_size(state: dict[str, torch.Tensor]) -> str:
    """"Swin-S (embed 96, depths 2-2-18-2)"-like description of the network a state dict holds."""
    depth: dict[int, int] = {}
    for k in state:
        if (m := _BLOCK.match(k)):
            stage, block = int(m.group(1)), int(m.group(2))
            depth[stage] = max(depth.get(stage, 0), block + 1)
    embed = state.get("patch_embed.proj.weight")
    dim = int(embed.shape[0]) if embed is not None and embed.dim() == 4 else None
    depths = tuple(depth[i] for i in sorted(depth))
    name = KNOWN_SIZES.get((dim, depths), "a Swin")
    return f"{name} (embed {dim}, depths {'-'.join(map(str, depths)) or '?'})"


def load_swin_imagenet(backbone: nn.Module, path: str | Path) -> str:
    """Load the Swin-T ImageNet weights of `path` into `backbone` (our `SwinTransformer`); returns the layout
    found ("original" or "timm"). Strict on the backbone's own parameters; ModelError otherwise."""
    path = Path(path)
    state = _unwrap(read_file(path), path)
    layout = swin_layout(state)
    if layout == "timm":
        state = to_original_names(state)
    state = {k: v for k, v in state.items()
             if not k.startswith(IGNORED_PREFIXES) and not k.endswith(IGNORED_SUFFIXES)}
    own = {k: v for k, v in backbone.state_dict().items() if not k.endswith(IGNORED_SUFFIXES)}
    problem = strict_mismatch(own, state)
    if problem:
        held = describe_size(state)
        raise ModelError(f"backbone weights {path} ({layout} Swin layout) do not fit NMRF's Swin-T (embed "
                         f"{SWIN_T_EMBED}, depths {'-'.join(map(str, SWIN_T_DEPTHS))}); the file holds {held}: "
                         f"{problem}")
    backbone.load_state_dict(state, strict=False)   # checked above: only our computed buffers are not loaded
    return layout
