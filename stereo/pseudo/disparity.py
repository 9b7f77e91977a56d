"""Depth → disparity as the released Stereo Anything / Stereo-from-Mono code does it, and edge sharpening.

Inverse depth D (Depth Anything, MiDaS): shift D to be ≥ 0 if needed, D /= D.max(), disp = s·D with
s ~ U[50, 192]; with probability 0.01 s ~ U[1.05·192, 1.15·192] instead (disparities beyond a network's usual
range). Metric depth Z: disp = s·Z.min()/Z. Randomness comes only from the `np.random.Generator` passed in.
Non-finite depth values (and Z ≤ 0 for metric depth) carry no information: their disparity is NaN, and
`sharpen` refills them from the nearest valid pixel. A disparity of 0 (inverse depth 0: sky) is kept as it is.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from stereo.errors import StereoError

SCALE_RANGE = (50.0, 192.0)
WIDE_PROB = 0.01
WIDE_RANGE = (1.05 * 192.0, 1.15 * 192.0)
SHARPEN_THRESHOLD = 3.0


@dataclass(frozen=True)
class ScaleRule:
    """How the disparity scale s is drawn: U[range] usually, U[wide_range] with probability wide_prob."""

    range: tuple[float, float] = SCALE_RANGE
    wide_prob: float = WIDE_PROB
    wide_range: tuple[float, float] = WIDE_RANGE

    def draw(self, rng: np.random.Generator) -> tuple[float, bool]:
        """(s, wide): one uniform for the branch, one for the value (always two draws: stable streams)."""
        wide = bool(rng.random() < self.wide_prob)
        low, high = self.wide_range if wide else self.range
        return float(rng.uniform(low, high)), wide


def disparity_from_inverse(depth: np.ndarray, rng: np.random.Generator, rule: ScaleRule = ScaleRule()
                           ) -> tuple[np.ndarray, float]:
    """(disp float32, s) from relative inverse depth; the largest inverse depth maps to disparity s."""
    d = np.asarray(depth, dtype=np.float32)
    finite = np.isfinite(d)
    if not finite.any():
        raise StereoError("inverse depth map has no finite value")
    d = np.where(finite, d, np.float32(0.0)) if not finite.all() else d.copy()
    low = d[finite].min()
    if low < 0:
        d[finite] -= low
    peak = d.max()
    if not peak > 0:
        raise StereoError("inverse depth map is constant zero: no disparity can be derived")
    s, _ = rule.draw(rng)
    d *= np.float32(s / peak)
    d[~finite] = np.nan
    return d, s


def disparity_from_metric(depth: np.ndarray, rng: np.random.Generator, rule: ScaleRule = ScaleRule()
                          ) -> tuple[np.ndarray, float]:
    """(disp float32, s) from metric depth Z: disp = s·Z.min()/Z over the pixels with finite Z > 0."""
    z = np.asarray(depth, dtype=np.float32)
    good = np.isfinite(z) & (z > 0)
    if not good.any():
        raise StereoError("metric depth map has no finite positive value")
    s, _ = rule.draw(rng)
    disp = np.full(z.shape, np.nan, dtype=np.float32)
    disp[good] = np.float32(s * z[good].min()) / z[good]
    return disp, s


def depth_to_disparity(depth: np.ndarray, kind: str, rng: np.random.Generator, rule: ScaleRule = ScaleRule()
                       ) -> tuple[np.ndarray, float]:
    """Dispatch on the declared depth kind ("inverse" or "metric")."""
    if kind == "inverse":
        return disparity_from_inverse(depth, rng, rule)
    if kind == "metric":
        return disparity_from_metric(depth, rng, rule)
    raise StereoError(f"unknown depth kind {kind!r} (expected 'inverse' or 'metric')")


def edge_mask(disp: np.ndarray, threshold: float = SHARPEN_THRESHOLD) -> np.ndarray:
    """Pixels whose disparity gradient magnitude, in px per pixel, exceeds `threshold`.

    The gradient is the 3×3 Sobel response scaled by 1/8 (so a linear ramp of slope g reads g): a jump of more
    than ~3 px between neighbours is a depth edge, while a steep but continuous surface (a ground plane at
    s = 192 changes by about 1 px per row) is kept. The unscaled Sobel (8× larger) would flatten such planes.
    """
    gx = cv2.Sobel(disp, cv2.CV_32F, 1, 0, ksize=3, scale=0.125, borderType=cv2.BORDER_REPLICATE)
    gy = cv2.Sobel(disp, cv2.CV_32F, 0, 1, ksize=3, scale=0.125, borderType=cv2.BORDER_REPLICATE)
    return gx * gx + gy * gy > np.float32(threshold) ** 2


def fill_nearest(disp: np.ndarray, invalid: np.ndarray) -> np.ndarray:
    """Replace the `invalid` pixels by the value of the nearest valid pixel (exact Euclidean distance).

    OpenCV's distance transform with per-pixel labels numbers the valid pixels in raster order, so label k is
    the k-th valid pixel of `disp.ravel()` (about 10× faster than scipy's distance_transform_edt indices).
    """
    if not invalid.any():
        return disp
    if invalid.all():
        raise StereoError("no valid disparity left to fill from")
    _, labels = cv2.distanceTransformWithLabels(invalid.astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE,
                                                labelType=cv2.DIST_LABEL_PIXEL)
    flat = disp.ravel()
    sources = flat[~invalid.ravel()]
    out = flat.copy()
    holes = invalid.ravel()
    out[holes] = sources[labels.ravel()[holes] - 1]
    return out.reshape(disp.shape)


def sharpen(disp: np.ndarray, threshold: float = SHARPEN_THRESHOLD) -> np.ndarray:
    """Remove flying pixels at depth edges: gradient > threshold (`edge_mask`) → the nearest kept pixel's value.

    NaN pixels (no depth) are refilled the same way; threshold ≤ 0 disables the edge test.
    """
    invalid = np.isnan(disp)
    if threshold > 0:
        invalid |= edge_mask(disp, threshold)
    return fill_nearest(disp, invalid)
