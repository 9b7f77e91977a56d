"""Per-block disparity modes from super-pixel segments: the targets of NMRF's proposal loss.

Upstream computes them in a CUDA-only op; this is the same selection on the CPU (numba), exactly (README §5 of
the OpenStereo reference): the disparity map is cut into 8×8 blocks; inside a block, pixels sharing a super-pixel
label form a segment (non-positive values dropped, empty segments gone) with its median (the ⌊n/2⌋+1-th
smallest). Up to 4 modes are taken greedily: the unused segment with the most values (first such in label
order) opens a mode, every other unused segment whose median is within `thresh` (|a − b| < thresh) of the opening
segment's median joins it, and the mode's value is the median of the pooled values. Unused slots are 0.
"""
from __future__ import annotations

import numba
import numpy as np
import torch
import torch.nn.functional as F

MAX_MODES = 4


@numba.njit(cache=True, nogil=True)
def _median(values: np.ndarray) -> np.float32:
    """The ⌊n/2⌋+1-th smallest (upper median for even n)."""
    s = np.sort(values)
    return s[s.shape[0] // 2]


@numba.njit(cache=True, nogil=True)
def _block_modes(disp: np.ndarray, labels: np.ndarray, thresh: np.float32, out: np.ndarray) -> None:
    """One block: disp/labels [K] in any order (sorted by label here), out [MAX_MODES] (zeros on entry)."""
    order = np.argsort(labels, kind="mergesort")
    K = disp.shape[0]
    pooled = np.empty(K, np.float32)          # positive values, segment after segment, in label order
    start = np.empty(K, np.int64)
    size = np.zeros(K, np.int64)
    median = np.zeros(K, np.float32)
    n_seg, n_val = 0, 0
    for i in range(K):
        j = order[i]
        if i == 0 or labels[j] != labels[order[i - 1]]:
            if n_seg > 0 and size[n_seg - 1] == 0:
                n_seg -= 1                    # the previous segment had no positive value: it disappears
            start[n_seg] = n_val
            size[n_seg] = 0
            n_seg += 1
        v = disp[j]
        if v > 0:
            pooled[n_val] = v
            n_val += 1
            size[n_seg - 1] += 1
    if n_seg > 0 and size[n_seg - 1] == 0:
        n_seg -= 1
    for s in range(n_seg):
        median[s] = _median(pooled[start[s]:start[s] + size[s]])
    used = np.zeros(n_seg, np.bool_)
    gathered = np.empty(K, np.float32)
    for m in range(MAX_MODES):
        best = -1
        for s in range(n_seg):
            if not used[s] and (best < 0 or size[s] > size[best]):
                best = s
        if best < 0:
            break
        used[best] = True
        count = 0
        for s in range(n_seg):
            if s == best or (not used[s] and abs(median[s] - median[best]) < thresh):
                used[s] = True
                gathered[count:count + size[s]] = pooled[start[s]:start[s] + size[s]]
                count += size[s]
        out[m] = _median(gathered[:count])


@numba.njit(cache=True, nogil=True)
def block_modes(disp: np.ndarray, labels: np.ndarray, thresh: float) -> np.ndarray:
    """disp [N, K] float32, labels [N, K] int32 (one block per row) → [N, 4] float32 modes."""
    N = disp.shape[0]
    out = np.zeros((N, MAX_MODES), np.float32)
    t = np.float32(thresh)
    for n in range(N):
        _block_modes(disp[n], labels[n], t, out[n])
    return out


def downsample_disp(disp: torch.Tensor, labels: torch.Tensor, stride: int = 8, thresh: float = 0.5) -> torch.Tensor:
    """disp [B, H, W] (0 where invalid), super-pixel labels [B, H, W] → modes [B, ⌈H/8⌉, ⌈W/8⌉, 4] on disp's
    device. Right/bottom padding: disparity 0, label −1."""
    B, H, W = disp.shape
    pad = (0, (-W) % stride, 0, (-H) % stride)
    d = F.pad(disp.detach().float(), pad, value=0.0).cpu().numpy()
    lab = F.pad(labels.detach().to(torch.int32), pad, value=-1).cpu().numpy()
    Hb, Wb = d.shape[1] // stride, d.shape[2] // stride

    def blocks(a):
        return np.ascontiguousarray(a.reshape(B, Hb, stride, Wb, stride).transpose(0, 1, 3, 2, 4)
                                    .reshape(B * Hb * Wb, stride * stride))
    modes = block_modes(blocks(d), blocks(lab), thresh)
    return torch.from_numpy(modes).view(B, Hb, Wb, MAX_MODES).to(disp.device)
