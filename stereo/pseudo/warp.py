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

The kernel is a numba-compiled loop over each row (`cache=True`). The first call in a fresh environment
compiles it (measured here: about 1.6 s of wall time on an idle core, 5 s on a heavily shared one) and stores it
in `__pycache__`; the first call of every later process loads it (0.4-1.5 s, mostly numba's own lazy imports),
so each synth worker pays that once. Afterwards a 352×832 image costs about 5 ms of CPU time (benchmarks/warp.py:
~160× faster than the reference column loop, ~2× one backward cv2.remap).
"""
from __future__ import annotations

import numba
import numpy as np

from stereo.errors import StereoError

MIN_TAP_WEIGHT = 1e-4
DEFAULT_DEPTH_TOLERANCE = 1.0


# fast-math without the no-NaN/no-inf assumptions: NaN and inf disparities must still be recognised
_FASTMATH = {"arcp", "contract", "nsz", "reassoc", "afn"}


@numba.njit(cache=True, nogil=True, fastmath=_FASTMATH, error_model="numpy")
def _warp_rows(image, disp, tolerance, min_weight, out, holes):  # pragma: no cover - compiled
    height, width, _ = image.shape
    zmax = np.empty(width, np.float32)
    acc = np.empty((width, 4), np.float32)  # r, g, b, weight sum per target column
    taps = np.empty(width, np.int64)
    fracs = np.empty(width, np.float32)
    for y in range(height):
        zmax[:] = -np.inf
        acc[:] = 0.0
        # pass 1: nearest disparity reaching each target column (taps[x] = -2: pixel does not project)
        for x in range(width):
            d = disp[y, x]
            t = x - d
            if not (d >= 0.0) or not (t > -1.0):
                taps[x] = -2
                continue
            left = int(t + 1.0) - 1  # floor, for t > -1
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
            r = np.float32(image[y, x, 0])
            g = np.float32(image[y, x, 1])
            b = np.float32(image[y, x, 2])
            if w >= min_weight and left >= 0 and d >= zmax[left] - tolerance:
                acc[left, 0] += w * r
                acc[left, 1] += w * g
                acc[left, 2] += w * b
                acc[left, 3] += w
            right = left + 1
            if frac >= min_weight and right < width and d >= zmax[right] - tolerance:
                acc[right, 0] += frac * r
                acc[right, 1] += frac * g
                acc[right, 2] += frac * b
                acc[right, 3] += frac
        for x in range(width):
            ws = acc[x, 3]
            if ws > 0.0:
                holes[y, x] = False
                inv = 1.0 / ws
                for c in range(3):
                    v = acc[x, c] * inv + 0.5
                    out[y, x, c] = 255 if v >= 255.0 else (0 if v <= 0.0 else np.uint8(v))
            else:
                holes[y, x] = True
                out[y, x, 0] = 0
                out[y, x, 1] = 0
                out[y, x, 2] = 0


def forward_warp(image: np.ndarray, disp: np.ndarray, depth_tolerance: float = DEFAULT_DEPTH_TOLERANCE
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Warp a left image (H×W×3 uint8) by its left-view disparity (H×W, px) into the right view.

    Returns (right H×W×3 uint8 with holes set to 0, holes H×W bool). See the module docstring for the exact
    z-buffer / splatting rule.
    """
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise StereoError(f"forward_warp: image must be H×W×3 uint8, got {image.shape} {image.dtype}")
    if disp.shape != image.shape[:2]:
        raise StereoError(f"forward_warp: disparity is {disp.shape[1]}x{disp.shape[0]}, "
                          f"image is {image.shape[1]}x{image.shape[0]}")
    image = np.ascontiguousarray(image)
    disp = np.ascontiguousarray(disp, dtype=np.float32)
    out = np.empty_like(image)
    holes = np.empty(image.shape[:2], dtype=np.bool_)
    _warp_rows(image, disp, np.float32(depth_tolerance), np.float32(MIN_TAP_WEIGHT), out, holes)
    return out, holes
