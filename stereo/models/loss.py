"""The default training loss: smooth L1 over the supervised pixels, summed over intermediate predictions."""
from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F

from stereo.errors import TrainingError

DEFAULT_GAMMA = 0.9


def supervision_mask(disp: torch.Tensor, valid: torch.Tensor, max_disp: float) -> torch.Tensor:
    """Pixels that supervise training: GT exists and 0 < gt < max_disp (the paper's rule)."""
    return valid.bool() & (disp > 0) & (disp < max_disp)


def sequence_loss(preds: torch.Tensor | Sequence[torch.Tensor], disp: torch.Tensor, valid: torch.Tensor,
                  max_disp: float = 192, weights: Sequence[float] | None = None,
                  gamma: float = DEFAULT_GAMMA) -> torch.Tensor:
    """Σ_i w_i · smoothL1(pred_i, gt) averaged over the supervised pixels.

    `preds`: one B×1×H×W tensor or a list of them (coarse to fine, all at GT resolution). Weights default to
    gamma^(n-1-i), so the last (finest) prediction weighs 1. With no supervised pixel the loss is 0 (kept in the
    graph, so every rank of a DDP run still runs backward).
    """
    preds = [preds] if torch.is_tensor(preds) else list(preds)
    if weights is None:
        weights = [gamma ** (len(preds) - 1 - i) for i in range(len(preds))]
    if len(weights) != len(preds):
        raise TrainingError(f"loss: {len(preds)} predictions but {len(weights)} weights")
    mask = supervision_mask(disp, valid, max_disp)
    count = mask.sum()
    total = disp.new_zeros(())
    for w, pred in zip(weights, preds):
        if pred.shape != disp.shape:
            raise TrainingError(f"loss: prediction of shape {tuple(pred.shape)} for GT of shape {tuple(disp.shape)}")
        per_pixel = F.smooth_l1_loss(pred.float(), disp.float(), reduction="none")
        total = total + w * (per_pixel * mask).sum() / count.clamp(min=1)
    return total
