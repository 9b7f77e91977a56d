"""NMRF's training loss (upstream's Criterion, weights of the SceneFlow configuration).

Terms: the proposal loss (the DPN's candidates matched one-to-one to the block's super-pixel disparity modes,
smooth L1), the cross-entropy of the initial disparity distribution against the linearly split 1/8 target, and
L1 losses of every inference layer (score-weighted over candidates) and every refinement layer.
"""
from __future__ import annotations

import itertools

import torch
import torch.nn.functional as F

from stereo.errors import TrainingError
from stereo.models.nmrf.downsample import downsample_disp

# weight of each term (upstream's weight_dict): inference layers 0–4, refinement layers 5–8, final refinement
WEIGHTS = {"proposal_disp": 1.0, "init": 1.0,
           "loss_coarse_disp_0": 1.0, "loss_coarse_disp_1": 1.0, "loss_coarse_disp_2": 1.0,
           "loss_coarse_disp_3": 1.4, "loss_coarse_disp_4": 1.4,
           "loss_disp_5": 1.4, "loss_disp_6": 1.4, "loss_disp_7": 1.6, "loss_disp_8": 2.0, "loss_disp": 2.0}
PROPOSAL_MAX_DISP = 320   # modes and initial-distribution targets at or beyond this are ignored
UNSUPERVISED_FROM = 512   # upstream's SceneFlow validity (disp < 512): larger values are not ground truth
MODE_NMS = 8              # a mode within this many px of a closer (better matched) mode is dropped


def best_assignment(proposals: torch.Tensor, targets: torch.Tensor, num: int = 4):
    """One-to-one matching of `num` targets (0 = none) to proposals [M, P ≥ num] by the least total L1 cost
    over all permutations → (index [M, num] of the proposal for each target, smallest single cost [M])."""
    cost = (targets.reshape(-1, num, 1) - proposals.unsqueeze(1)).abs()      # [M, num, P]
    cost[targets.reshape(-1, num) == 0, :] = 1e5
    smallest = cost.flatten(1).min(dim=1)[0]
    perms = torch.tensor(list(itertools.permutations(range(proposals.shape[1]), num)), device=proposals.device)
    rows = torch.arange(num, device=proposals.device)
    total = cost[:, rows[None, :], perms].sum(dim=-1)                         # [M, n_perms]
    return perms[total.argmin(dim=-1)], smallest


def proposal_loss(proposals: torch.Tensor, modes: torch.Tensor, max_disp: float) -> torch.Tensor:
    """proposals [M, N] px, modes [M, 4] px (0 = none)."""
    target = modes.clone()
    target[target >= PROPOSAL_MAX_DISP] = 0
    dist = (target[:, :, None] - proposals[:, None, :]).abs()
    dist[target == 0, :] = 1e6
    order = dist.min(dim=-1)[0].argsort(dim=-1)
    target = torch.gather(target, dim=-1, index=order)                        # closest to a proposal first
    for i in range(target.shape[1] - 1):
        near = (target[:, i:i + 1] > 0) & ((target[:, i + 1:] - target[:, i:i + 1]).abs() < MODE_NMS)
        target[:, i + 1:][near] = 0
    if proposals.shape[1] < 4:
        padded = target.clone()
        padded[:, :proposals.shape[1]] = proposals
        proposals = padded
    index, _ = best_assignment(proposals, target)
    matched = torch.gather(proposals, dim=1, index=index)
    mask = (target > 0) & (target < max_disp)
    return F.smooth_l1_loss(matched[mask], target[mask], reduction="sum") / (mask.sum() + 1e-6)


def initial_distribution_loss(prob: torch.Tensor, disp: torch.Tensor, occluded: torch.Tensor,
                              occluded_right: torch.Tensor) -> torch.Tensor:
    """prob [B·h·w, D] over 1/8 disparities; disp [B, H, W] px: −Σ label·log prob per supervised block, where
    every valid pixel of the 8×8 block spreads its d/8 linearly over the two nearest bins."""
    D = prob.shape[-1]
    B, H, W = disp.shape
    disp = disp.clamp(min=0)
    valid = (disp > 0) & (disp < PROPOSAL_MAX_DISP) & ~occluded
    x = torch.arange(W, dtype=torch.int64, device=prob.device).view(1, 1, W).expand(B, H, W)
    coord = x - disp
    valid &= coord >= 0
    coord = coord.floor().clamp(min=0).to(torch.int64)
    valid &= torch.gather(~occluded_right, dim=-1, index=coord)

    def blocks(t):
        return t.reshape(B, H // 8, 8, W // 8, 8).permute(0, 1, 3, 2, 4).reshape(-1, 64)
    target, weight, valid = blocks(disp / 8), blocks(valid.float()), blocks(valid)
    low = target.floor().to(torch.int64)
    high_share = target - low
    high = (low + 1).clamp(max=D - 1)
    low = low.clamp(max=D - 1)
    label = torch.zeros_like(prob)
    label.scatter_reduce_(-1, low, (1 - high_share) * weight, reduce="sum")
    label.scatter_reduce_(-1, high, high_share * weight, reduce="sum")
    label = label / label.sum(dim=-1, keepdim=True).clamp(min=1e-3)
    mask = label > 0
    nll = -(torch.log(prob[mask].clamp(min=1e-6)) * label[mask]).sum()
    return nll / ((valid.float().sum(dim=-1) > 0).sum() + 1e-6)


def coarse_loss(disp_pred: torch.Tensor, logits: torch.Tensor, gt: torch.Tensor, max_disp: float) -> torch.Tensor:
    """Candidates [B, H, W, N] px with scores: the expected L1 error under softmax(scores)."""
    mask = (gt > 0) & (gt < max_disp)
    if not torch.any(mask):  # keep every parameter in the graph
        return F.smooth_l1_loss(disp_pred, disp_pred.detach()) + F.smooth_l1_loss(logits, logits.detach())
    error = F.l1_loss(disp_pred, gt.unsqueeze(-1).expand_as(disp_pred), reduction="none")
    return (F.softmax(logits, dim=-1) * error).sum(dim=-1)[mask].mean()


def disparity_loss(disp_pred: torch.Tensor, gt: torch.Tensor, max_disp: float) -> torch.Tensor:
    mask = (gt > 0) & (gt < max_disp)
    if not torch.any(mask):
        return F.smooth_l1_loss(disp_pred, disp_pred.detach())
    return F.l1_loss(disp_pred[mask], gt[mask])


def loss_terms(output: dict, disp: torch.Tensor, valid: torch.Tensor, super_pixel_label: torch.Tensor,
               max_disp: float = 192, occluded: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Every weighted term by upstream's name. disp/valid/labels/occluded [B, H, W] or [B, 1, H, W].

    `occluded`: the left view's occluded pixels where the dataset gives them (upstream: Sintel's occlusion maps,
    Middlebury's and ETH3D's non-occlusion masks), else none; the right view's map is always empty, as upstream's
    pipeline makes it."""
    def plane(t):
        return t[:, 0] if t.dim() == 4 else t
    gt = plane(disp).float().clone()
    gt[~plane(valid).bool() | (gt >= UNSUPERVISED_FROM)] = 0
    labels = plane(super_pixel_label)
    modes = downsample_disp(gt, labels).reshape(-1, 4)
    proposals = (output["proposal"] * 8).reshape(-1, output["proposal"].shape[-1])
    no_occlusion = torch.zeros_like(gt, dtype=torch.bool)
    left_occluded = no_occlusion if occluded is None else plane(occluded).bool()
    terms = {"proposal_disp": proposal_loss(proposals, modes, max_disp),
             "init": initial_distribution_loss(output["prob"], gt, left_occluded, no_occlusion),
             "loss_disp": disparity_loss(output["disp_pred"] * 4, gt, max_disp)}
    for i, aux in enumerate(output.get("aux_outputs", [])):
        if "logits_pred" in aux:
            terms[f"loss_coarse_disp_{i}"] = coarse_loss(aux["disp_pred"] * 8, aux["logits_pred"], gt, max_disp)
        else:
            terms[f"loss_disp_{i}"] = disparity_loss(aux["disp_pred"] * 4, gt, max_disp)
    return terms


def nmrf_loss(output: dict, disp: torch.Tensor, valid: torch.Tensor, super_pixel_label: torch.Tensor | None,
              max_disp: float = 192, occluded: torch.Tensor | None = None) -> torch.Tensor:
    """The weighted sum of `loss_terms`; needs the left image's super-pixel labels (cropped with the sample)."""
    if super_pixel_label is None:
        raise TrainingError("NMRF's loss needs super_pixel_label (LSC super pixels of the left image); the trainer "
                            "supplies them for models with needs_superpixels = True")
    terms = loss_terms(output, disp, valid, super_pixel_label, max_disp, occluded)
    return sum(terms[k] * WEIGHTS[k] for k in terms)
