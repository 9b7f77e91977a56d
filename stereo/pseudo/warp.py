"""Forward warping of a left image by its disparity into a synthetic right view (Stereo-from-Mono style).

Each left pixel x of a row moves to t = x − disp(x) and is *splatted* into the two integer columns around t:
column floor(t) with weight 1 − frac(t) and column floor(t) + 1 with weight frac(t). A tap whose weight is below
`MIN_TAP_WEIGHT` is skipped (so an integer t lands on exactly one column) and a tap outside [0, W) falls off.

Z-buffer with the splat, per target column c of a row (order-independent, two passes):
  1. zmax[c] = the largest disparity among all taps that reach c (larger disparity = nearer);
  2. only taps with disparity ≥ zmax[c] − depth_tolerance (the nearest depth layer) contribute; the colour of c
     is the weighted mean of their colours (weights = the linear tap weights, normalised by their sum).
A column no tap reaches is a hole (disocclusion right of a foreground object, or the right border band).
Left pixels with a non-finite or negative disparity do not project.

The kernel is a numba-compiled loop over each row (`cache=True`: the first call in a fresh environment compiles
it in about 1–2 s and stores it in `__pycache__`; later processes load it in tens of milliseconds).
"""
from __future__ import annotations

import numba
import numpy as np

from stereo.errors import StereoError

MIN_TAP_WEIGHT = 1e-4
DEFAULT_DEPTH_TOLERANCE = 1.0


@numba.njit(cache=True, nogil=True)
def _warp_rows(image, disp, tolerance, min_weight, out, holes):  # pragma: no cover - compiled
    height, width, channels = image.shape
    zmax = np.empty(width, np.float32)
    acc = np.empty((width, channels), np.float32)
    wsum = np.empty(width, np.float32)
    taps = np.empty(width, np.int64)
    fracs = np.empty(width, np.float32)
    for y in range(height):
        zmax[:] = -np.inf
        acc[:] = 0.0
        wsum[:] = 0.0
        # pass 1: nearest disparity reaching each target column (taps[x] = -2: pixel does not project)
        for x in range(width):
            d = disp[y, x]
            t = x - d
            if not (d >= 0.0) or not (t > -1.0):
                taps[x] = -2
                continue
            left = int(t + 1.0) - 1  # floor for t > -1
            frac = np.float32(t - left)
            taps[x] = left
            fracs[x] = frac
            if 1.0 - frac >= min_weight and left >= 0 and d > zmax[left]:
                zmax[left] = d
            if frac >= min_weight and left + 1 < width and d > zmax[left + 1]:
                zmax[left + 1] = d
        # pass 2: accumulate the taps of the nearest layer
        for x in range(width):
            left = taps[x]
            if left == -2:
                continue
            d = disp[y, x]
            frac = fracs[x]
            w = 1.0 - frac
            if w >= min_weight and left >= 0 and d >= zmax[left] - tolerance:
                wsum[left] += w
                for c in range(channels):
                    acc[left, c] += w * image[y, x, c]
            right = left + 1
            if frac >= min_weight and right < width and d >= zmax[right] - tolerance:
                wsum[right] += frac
                for c in range(channels):
                    acc[right, c] += frac * image[y, x, c]
        for x in range(width):
            if wsum[x] > 0.0:
                holes[y, x] = False
                for c in range(channels):
                    v = acc[x, c] / wsum[x] + 0.5
                    out[y, x, c] = 255 if v >= 255.0 else (0 if v <= 0.0 else np.uint8(v))
            else:
                holes[y, x] = True
                for c in range(channels):
                    out[y, x, c] = 0


def forward_warp(image: np.ndarray, disp: np.ndarray, depth_tolerance: float = DEFAULT_DEPTH_TOLERANCE
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Warp a left image (H×W×C uint8) by its left-view disparity (H×W, px) into the right view.

    Returns (right H×W×C uint8 with holes set to 0, holes H×W bool). See the module docstring for the exact
    z-buffer / splatting rule.
    """
    if image.ndim != 3 or image.dtype != np.uint8:
        raise StereoError(f"forward_warp: image must be H×W×C uint8, got {image.shape} {image.dtype}")
    if disp.shape != image.shape[:2]:
        raise StereoError(f"forward_warp: disparity is {disp.shape[1]}x{disp.shape[0]}, "
                          f"image is {image.shape[1]}x{image.shape[0]}")
    image = np.ascontiguousarray(image)
    disp = np.ascontiguousarray(disp, dtype=np.float32)
    out = np.empty_like(image)
    holes = np.empty(image.shape[:2], dtype=np.bool_)
    _warp_rows(image, disp, np.float32(depth_tolerance), np.float32(MIN_TAP_WEIGHT), out, holes)
    return out, holes
