"""Training augmentation and tensor conversion.

Every random transform takes the sample and a `np.random.Generator` (see `StereoDataset`), so a run's
augmentation depends only on (seed, iteration, sample index). `normalize` and `collate` are shared by the
trainer and the evaluator: models always receive ImageNet-normalised B×3×H×W float tensors.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def normalize(images: np.ndarray | torch.Tensor) -> torch.Tensor:
    """uint8 RGB, H×W×3 or B×H×W×3 (numpy or tensor) → float32 B×3×H×W, ImageNet-normalised."""
    t = torch.as_tensor(images)
    if t.ndim == 3:
        t = t[None]
    t = t.permute(0, 3, 1, 2).float().div_(255.0)
    mean = torch.tensor(IMAGENET_MEAN, dtype=t.dtype, device=t.device).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=t.dtype, device=t.device).view(1, 3, 1, 1)
    return t.sub_(mean).div_(std)


def denormalize(t: torch.Tensor) -> np.ndarray:
    """Inverse of `normalize`: B×3×H×W float → B×H×W×3 uint8 (for classical methods and figures)."""
    mean = torch.tensor(IMAGENET_MEAN, dtype=t.dtype, device=t.device).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=t.dtype, device=t.device).view(1, 3, 1, 1)
    x = (t * std + mean).mul(255.0).round_().clamp_(0, 255).to(torch.uint8)
    return x.permute(0, 2, 3, 1).cpu().numpy()


def collate(samples: Sequence[dict]) -> dict:
    """Stack same-sized samples into a batch: left/right normalised B×3×H×W, disp B×1×H×W float32,
    valid/nocc B×1×H×W bool, name list."""
    return {
        "left": normalize(np.stack([s["left"] for s in samples])),
        "right": normalize(np.stack([s["right"] for s in samples])),
        "disp": torch.from_numpy(np.stack([s["disp"] for s in samples]))[:, None],
        "valid": torch.from_numpy(np.stack([s["valid"] for s in samples]))[:, None],
        "nocc": torch.from_numpy(np.stack([s["nocc"] for s in samples]))[:, None],
        "name": [s["name"] for s in samples],
    }
