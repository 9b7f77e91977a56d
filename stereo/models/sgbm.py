"""`sgbm`: OpenCV semi-global block matching as a model, the classical zero-shot baseline (no training).

It honours the model contract so the evaluator treats it like a network: normalised B×3×H×W in, B×1×H×W float
disparity out (on the input's device). Pixels SGBM leaves invalid (left border, occlusions, uniqueness or
left-right check failures, speckles) are filled per row from the nearest valid pixels on the left and on the
right, taking the smaller (farther) of the two: holes next to a depth edge are usually occluded background.
A row without any valid pixel stays 0.
"""
from __future__ import annotations

import cv2
import numpy as np
import torch
from torch import nn

from stereo.errors import ModelError
from stereo.models import register_model
from stereo.transforms import denormalize

MODES = {"sgbm": cv2.STEREO_SGBM_MODE_SGBM, "hh": cv2.STEREO_SGBM_MODE_HH,
         "3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY, "hh4": cv2.STEREO_SGBM_MODE_HH4}


def fill_invalid_rows(disp: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Fill invalid pixels with min(nearest valid on the left, nearest valid on the right) in the same row."""
    h, w = disp.shape
    cols = np.arange(w)[None, :].repeat(h, 0)
    left_idx = np.maximum.accumulate(np.where(valid, cols, -1), axis=1)            # last valid at or before x
    right_idx = np.minimum.accumulate(np.where(valid, cols, w)[:, ::-1], axis=1)[:, ::-1]  # first valid at/after x
    rows = np.arange(h)[:, None]
    inf = np.float32(np.inf)
    from_left = np.where(left_idx >= 0, disp[rows, np.clip(left_idx, 0, w - 1)], inf)
    from_right = np.where(right_idx < w, disp[rows, np.clip(right_idx, 0, w - 1)], inf)
    filled = np.minimum(from_left, from_right)
    filled = np.where(np.isfinite(filled), filled, 0.0).astype(np.float32)
    return np.where(valid, disp, filled).astype(np.float32)


@register_model("sgbm")
class SGBM(nn.Module):
    """OpenCV semi-global matching (classical baseline, no training); invalid pixels filled from row neighbours."""

    trainable = False

    def __init__(self, max_disp: int = 192, block_size: int = 5, mode: str = "3way", uniqueness: int = 10,
                 speckle_window: int = 100, speckle_range: int = 2, disp12_max_diff: int = 1,
                 fill: bool = True):
        super().__init__()
        if mode not in MODES:
            raise ModelError(f"sgbm: unknown mode {mode!r}; choose one of {', '.join(MODES)}")
        if block_size < 1 or block_size % 2 == 0:
            raise ModelError(f"sgbm: block_size must be odd and positive, got {block_size}")
        if max_disp < 1:
            raise ModelError(f"sgbm: max_disp must be positive, got {max_disp}")
        self.max_disp = int(max_disp)
        self.num_disp = 16 * ((self.max_disp + 15) // 16)  # OpenCV needs a multiple of 16
        self.block_size, self.mode, self.fill = block_size, mode, fill
        self.params = dict(uniquenessRatio=uniqueness, speckleWindowSize=speckle_window,
                           speckleRange=speckle_range, disp12MaxDiff=disp12_max_diff)

    def _matcher(self) -> "cv2.StereoSGBM":
        p = self.block_size * self.block_size * 3
        return cv2.StereoSGBM_create(minDisparity=0, numDisparities=self.num_disp, blockSize=self.block_size,
                                     P1=8 * p, P2=32 * p, mode=MODES[self.mode], **self.params)

    def match(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """One H×W×3 uint8 RGB pair → H×W float32 disparity (filled unless fill=False, then invalid = 0)."""
        raw = self._matcher().compute(cv2.cvtColor(left, cv2.COLOR_RGB2BGR), cv2.cvtColor(right, cv2.COLOR_RGB2BGR))
        disp = raw.astype(np.float32) / 16.0
        valid = raw > 0
        if not self.fill:
            return np.where(valid, disp, 0.0).astype(np.float32)
        return fill_invalid_rows(disp, valid)

    @torch.no_grad()
    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        lefts, rights = denormalize(left.float()), denormalize(right.float())
        out = np.stack([self.match(np.ascontiguousarray(a), np.ascontiguousarray(b)) for a, b in zip(lefts, rights)])
        return torch.from_numpy(out)[:, None].to(left.device)
