"""NMRF's optimizer parameter groups, as upstream's trainer builds them (OpenStereo `nmrf/trainer.py`).

Upstream declares six groups: other parameters; deformable-attention `sampling_offsets` (lr ×0.1); norm layers;
the Swin backbone (lr ×0.1); the backbone's `relative_position_bias_table`s (lr ×0.1, no weight decay); NMRF's
`relative_position_enc_table`s (no weight decay). Its OneCycleLR is then built with one scalar `max_lr`, which
overwrites every group's learning rate, so in effect all groups share the schedule and only the weight decay
differs (0 for the two kinds of relative-position tables). We return the groups with that effective learning
rate (`lr`) and keep upstream's declared factor in `upstream_lr_scale` for whoever wants it.
"""
from __future__ import annotations

from torch import nn

NORMS = (nn.BatchNorm2d, nn.InstanceNorm2d, nn.LayerNorm)


def param_groups(model: nn.Module, lr: float, weight_decay: float) -> list[dict]:
    kinds = {"other": [], "offsets": [], "norm": [], "backbone": [], "backbone_tables": [], "tables": []}
    seen = set()
    for module_name, module in model.named_modules():
        for name, p in module.named_parameters(recurse=False):
            if not p.requires_grad or id(p) in seen:
                continue
            seen.add(id(p))
            full = f"{module_name}.{name}"
            if full.startswith("image_encoder.backbone"):
                kind = "backbone_tables" if "relative_position_bias_table" in name else "backbone"
            elif "sampling_offsets" in module_name:
                kind = "offsets"
            elif "relative_position_enc_table" in name:
                kind = "tables"
            elif isinstance(module, NORMS):
                kind = "norm"
            else:
                kind = "other"
            kinds[kind].append(p)
    scale = {"offsets": 0.1, "backbone": 0.1, "backbone_tables": 0.1}
    no_decay = {"backbone_tables", "tables"}
    return [{"params": ps, "lr": lr, "weight_decay": 0.0 if k in no_decay else weight_decay, "name": k,
             "upstream_lr_scale": scale.get(k, 1.0)} for k, ps in kinds.items() if ps]
