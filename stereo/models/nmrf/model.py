"""NMRF-Stereo (Guo et al., "Neural Markov Random Field for Stereo Matching", CVPR 2024) as configured in
OpenStereo's `cfgs/nmrf/nmrf_swint_sceneflow.yaml`: Swin-T + deformable neck, disparity proposal network, neural
MRF inference at 1/8 and refinement at 1/4 resolution. State-dict names, shapes and order are upstream's, so its
checkpoints load strictly.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from stereo.models import register_model
from stereo.models.nmrf.backbone import SwinAdaptor
from stereo.models.nmrf.imagenet import load_swin_imagenet
from stereo.models.nmrf.inference import Inference, InferenceLayer
from stereo.models.nmrf.layers import MLP, init_linear_and_norm
from stereo.models.nmrf.loss import nmrf_loss
from stereo.models.nmrf.optim import param_groups
from stereo.models.nmrf.proposal import DPN, correlation_volume
from stereo.models.nmrf.refinement import Refinement, RefinementLayer

RANDOM_START_WARNING = ("nmrf-swint is trained from random weights: upstream starts NMRF's SceneFlow pre-training "
                        "from an ImageNet Swin-T (swin_tiny_patch4_window7_224); give a local copy as the model "
                        "argument backbone_weights: FILE to follow it (docs/RECIPE.md)")


def _feature_head(feat_dim: int, out_dim: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(feat_dim, 128, 3, 1, 1, bias=False), nn.InstanceNorm2d(128),
                         nn.ReLU(inplace=True), nn.Conv2d(128, out_dim, 1, 1, 0, bias=False))


def _unfold_blocks(x: torch.Tensor, H: int, W: int, s: int) -> torch.Tensor:
    """[a, B·H·W, ..., s·s] (per-pixel s×s block, row-major) → [a, B, H·s, W·s, ...]."""
    a, _ = x.shape[:2]
    rest = x.shape[2:-1]
    x = x.view(a, -1, H, W, *rest, s, s)
    k = len(rest)
    order = (0, 1, 2, 4 + k, 3, 5 + k) + tuple(range(4, 4 + k))
    return x.permute(*order).reshape(a, -1, H * s, W * s, *rest)


class NMRF(nn.Module):
    """NMRF-Stereo with a Swin-T backbone (OpenStereo's NMRF-SwinT SceneFlow configuration)."""

    needs_superpixels = True  # the trainer passes `super_pixel_label` (LSC labels of the left crop) to `loss`
    uses_occlusion = True     # ... and `occluded` (the left view's occluded GT pixels) where the dataset has them
    random_init_warning: str | None = None   # what training from scratch deviates from (set without backbone_weights)

    def __init__(self, num_proposals: int = 4, max_disp: int = 320, num_infer_layers: int = 5,
                 num_refine_layers: int = 5, infer_embed_dim: int = 128, infer_n_heads: int = 4, mlp_ratio: float = 4,
                 window_size: int = 6, refine_window_size: int = 4, out_channels: int = 128, divis_by: int = 32,
                 backbone_drop_path: float = 0.4, drop_path: float = 0.0, dropout: float = 0.0,
                 loss_max_disp: float = 192, backbone_weights: str | None = None):
        super().__init__()
        self.register_buffer("device_indicator_tensor", torch.empty(0))
        backbone = SwinAdaptor(out_channels=out_channels, drop_path_rate=backbone_drop_path)
        self.num_proposals, self.max_disp, self.divis_by = num_proposals, max_disp, divis_by
        self.loss_max_disp = loss_max_disp
        feat_dim = backbone.output_dim
        self.concatconv = _feature_head(feat_dim, 64)
        self.gw = _feature_head(feat_dim, 256)

        rates = [r.item() for r in torch.linspace(0, drop_path, num_infer_layers)]
        layers = nn.ModuleList(
            InferenceLayer(infer_embed_dim, mlp_ratio, window_size, 0 if i % 2 == 0 else window_size // 2,
                           infer_n_heads, rates[i], dropout) for i in range(num_infer_layers))
        self.inference = Inference(32, infer_embed_dim, layers, nn.LayerNorm(infer_embed_dim))
        self.infer_head = MLP(infer_embed_dim, infer_embed_dim, 8 * 8, 3)
        self.infer_score_head = nn.Linear(infer_embed_dim, 8 * 8)
        self.apply(self._init_weights)

        rates = [r.item() for r in torch.linspace(0, drop_path, num_refine_layers)]
        layers = nn.ModuleList(
            RefinementLayer(infer_embed_dim, mlp_ratio, refine_window_size,
                            0 if i % 2 == 0 else refine_window_size // 2, infer_n_heads, rates[i], dropout)
            for i in range(num_refine_layers))
        self.refinement = Refinement(32, infer_embed_dim, layers, nn.LayerNorm(infer_embed_dim))
        self.refine_head = MLP(infer_embed_dim, infer_embed_dim, 4 * 4, 3)
        self.dpn = DPN(cost_group=4, num_proposals=num_proposals, feat_dim=out_channels, context_dim=64,
                       num_prop_layers=5, prop_embed_dim=128, mlp_ratio=4, split_size=1, prop_n_heads=4)
        self.image_encoder = backbone
        if backbone_weights:
            load_swin_imagenet(backbone.backbone, backbone_weights)
        else:   # upstream's SceneFlow pre-training starts from ImageNet Swin-T weights (docs/RECIPE.md)
            self.random_init_warning = RANDOM_START_WARNING

    @staticmethod
    def _init_weights(m):
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        else:
            init_linear_and_norm(m)

    def features(self, left, right):
        """Both images through the encoder as one batch → ([left 1/8, left 1/4], [right 1/8, right 1/4])."""
        maps = self.image_encoder(torch.cat((left, right), dim=0))[::-1]
        pairs = [m.chunk(2, dim=0) for m in maps]
        return [p[0] for p in pairs], [p[1] for p in pairs]

    def predict(self, left: torch.Tensor, right: torch.Tensor) -> dict:
        """Upstream's output dict: `disp` [B, H, W] (px), `disp_pred`, `proposal`, `initial_proposal`, `prob`
        and in training `aux_outputs`. Eval pads right/bottom (replicate) to a multiple of `divis_by`."""
        H0, W0 = left.shape[-2:]
        if not self.training:
            pad = (0, (-W0) % self.divis_by, 0, (-H0) % self.divis_by)
            if any(pad):
                left, right = F.pad(left, pad, mode="replicate"), F.pad(right, pad, mode="replicate")
        f1, f2 = self.features(left, right)
        cost = correlation_volume(f1[0], f2[0], self.max_disp // 8, self.dpn.cost_group)
        cost, prob, seeds, labels = self.dpn(cost, f1)

        # neural MRF inference at 1/8: every candidate label predicts an 8×8 block of disparities and scores
        labels_now = labels[-1].detach()
        B, _, h8, w8 = f1[0].shape
        emb = self.inference(labels_now, self.concatconv(f1[0]), self.concatconv(f2[0]), self.gw(f1[0]),
                             self.gw(f2[0]))
        coarse = F.relu(labels_now[None].unsqueeze(-1) + self.infer_head(emb))
        scores = 0.25 * self.infer_score_head(emb)
        coarse = _unfold_blocks(coarse, h8, w8, 8)     # [a, B, H, W, N] in 1/8 px
        scores = _unfold_blocks(scores, h8, w8, 8)

        # refinement at 1/4: the best-scored label per pixel, median per 4×4 block, refined per 4×4 block
        _, best = torch.max(scores[-1], dim=-1, keepdim=True)
        chosen = torch.gather(coarse[-1], dim=-1, index=best).squeeze(-1) * 2
        H, W = chosen.shape[-2:]
        blocks = chosen.view(B, H // 4, 4, W // 4, 4).permute(0, 1, 3, 2, 4).reshape(B, H // 4, W // 4, 16)
        # the lower median of the 16 (torch.median's), as the 8th smallest: ONNX has top-k but no median
        start = blocks.topk(8, dim=-1, largest=False).values[..., -1].detach()
        emb = self.refinement(start, self.concatconv(f1[1]), self.concatconv(f2[1]), self.gw(f1[1]),
                              self.gw(f2[1]))
        h4, w4 = f1[1].shape[-2:]
        delta = self.refine_head(emb).view(emb.shape[0], B, h4, w4, 16)
        refined = F.relu(start[None].unsqueeze(-1) + delta)
        refined = refined.view(-1, B, h4, w4, 4, 4).permute(0, 1, 2, 4, 3, 5).reshape(-1, B, h4 * 4, w4 * 4)

        disp = refined[-1] * 4
        if not self.training:
            disp = disp[:, :H0, :W0]
        out = {"proposal": labels[-1].reshape(B, -1, self.num_proposals), "prob": prob,
               "initial_proposal": seeds.reshape(B, -1, self.num_proposals), "disp": disp}
        if self.training:
            out["disp_pred"] = refined[-1]
            out["aux_outputs"] = ([{"disp_pred": c, "logits_pred": s} for c, s in zip(coarse, scores)]
                                  + [{"disp_pred": r} for r in refined[:-1]])
        else:
            out["disp_pred"] = disp
        return out

    def forward(self, left: torch.Tensor, right: torch.Tensor):
        """Our contract: eval → B×1×H×W disparity; train → upstream's dict (what `loss` needs)."""
        out = self.predict(left, right)
        return out if self.training else out["disp"].unsqueeze(1)

    def loss(self, output: dict, disp: torch.Tensor, valid: torch.Tensor,
             super_pixel_label: torch.Tensor | None = None, occluded: torch.Tensor | None = None) -> torch.Tensor:
        """Upstream's weighted loss (`stereo.models.nmrf.loss`); supervision 0 < gt < `loss_max_disp`; `occluded`
        (left view, None: none) leaves the initial-distribution term."""
        return nmrf_loss(output, disp, valid, super_pixel_label, max_disp=self.loss_max_disp, occluded=occluded)

    def param_groups(self, lr: float, weight_decay: float) -> list[dict]:
        """Upstream's optimizer groups (`stereo.models.nmrf.optim`): no weight decay on relative-position tables."""
        return param_groups(self, lr, weight_decay)


@register_model("nmrf-swint", description="NMRF-Stereo, Swin-T backbone (OpenStereo nmrf_swint_sceneflow), "
                                          "upstream's state-dict layout")
def nmrf_swint(**args) -> NMRF:
    return NMRF(**args)
