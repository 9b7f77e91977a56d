"""LightStereo's training loss (upstream `get_loss`): smooth L1 of the full-resolution prediction plus 0.3 × that
of the bilinearly upsampled 1/4 estimate, each averaged over the supervised pixels (GT exists, 0 < gt < max_disp).

Upstream returns NaN for a batch without a supervised pixel; here the loss is then 0, kept in the graph (every
DDP rank still runs backward), like the project's default loss.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from stereo.models.loss import supervision_mask

FULL_WEIGHT, QUARTER_WEIGHT = 1.0, 0.3


def masked_smooth_l1(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    if not bool(mask.any()):
        return pred.sum() * 0.0
    return F.smooth_l1_loss(pred[mask].float(), gt[mask].float(), reduction="mean")


def lightstereo_loss(output, disp: torch.Tensor, valid: torch.Tensor, max_disp: float) -> torch.Tensor:
    """`output` is the train-mode list [disp_4, disp_pred] (B×1×H×W each); disp/valid are B×1×H×W."""
    disp_4, disp_pred = output
    mask = supervision_mask(disp, valid, max_disp)
    loss = FULL_WEIGHT * masked_smooth_l1(disp_pred, disp, mask)
    return loss + QUARTER_WEIGHT * masked_smooth_l1(disp_4, disp, mask)
