"""Disparity error metrics: per-image error counts, and the two ways published code averages them.

Every metric is a count over the scored pixels (EPE is a sum), so one fused pass per image gives all of them and
both aggregations follow from the same integers: per image then mean over images (the Stereo Anything paper), or
pooled over every pixel of every image (IGEV / RAFT-Stereo on KITTI). Thresholds are strict (`>`), as in the
KITTI devkit: D1 is |e| > 3 px and |e| / gt > 5 %; Bad N is |e| > N px. A non-finite prediction at a scored pixel
counts as an error above every threshold (its EPE is inf), never as a hit.

An image with no scored pixel has no percentage: its rates are NaN (null in JSON), it is left out of the
per-image mean and counted in `Aggregate.empty_images` (the reference code silently scores such an image 0).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Iterable, Sequence

import numba
import numpy as np

METRICS = ("epe", "d1", "bad1", "bad2", "bad3")
"""Metric names, in report order; all but EPE are percentages in 0..100."""

AGGREGATIONS = ("per-image", "pooled")


@dataclass(frozen=True)
class ErrorCounts:
    """Scored pixels of one image (or several, summed) and how many exceed each threshold."""

    pixels: int = 0
    abs_error_sum: float = 0.0
    d1: int = 0
    bad1: int = 0
    bad2: int = 0
    bad3: int = 0

    def __add__(self, other: "ErrorCounts") -> "ErrorCounts":
        return ErrorCounts(*(getattr(self, f.name) + getattr(other, f.name) for f in fields(self)))

    def rates(self) -> dict[str, float]:
        """EPE in px and the four percentages; NaN for every metric when no pixel was scored."""
        if self.pixels == 0:
            return {m: math.nan for m in METRICS}
        n = self.pixels
        return {"epe": self.abs_error_sum / n, "d1": 100.0 * self.d1 / n, "bad1": 100.0 * self.bad1 / n,
                "bad2": 100.0 * self.bad2 / n, "bad3": 100.0 * self.bad3 / n}


@numba.njit(nogil=True, cache=True, error_model="numpy", fastmath={"reassoc", "nsz"})
def _count_errors(pred, gt, mask, lo, hi, w):
    """One pass over the first `w` columns (mask as uint8); rows without any masked pixel are skipped
    (KITTI's top third has no GT).

    Branch-free inner loop with per-row float32 counters (exact: a row has far fewer than 2**24 pixels) so that
    LLVM vectorises it 8 lanes wide (numba would widen integer counters to 64 bits); NaN errors become +inf.
    """
    h = gt.shape[0]
    n = 0
    total = 0.0
    d1 = 0
    b1 = 0
    b2 = 0
    b3 = 0
    inf = np.float32(np.inf)
    one, zero = np.float32(1.0), np.float32(0.0)
    for i in range(h):
        pr, gr, mr = pred[i], gt[i], mask[i]
        any_masked = np.uint8(0)
        for j in range(w):
            any_masked |= mr[j]
        if any_masked == 0:
            continue
        rn = zero
        r1 = zero
        r2 = zero
        r3 = zero
        rd = zero
        row_sum = zero
        for j in range(w):
            g = gr[j]
            e = abs(pr[j] - g)
            e = e if e == e else inf
            scored = mr[j] != 0 and g > lo and g < hi
            rn += one if scored else zero
            row_sum += e if scored else zero
            r1 += one if (scored and e > 1) else zero
            r2 += one if (scored and e > 2) else zero
            r3 += one if (scored and e > 3) else zero
            rd += one if (scored and e > 3 and e / g > np.float32(0.05)) else zero
        n += int(rn)
        total += row_sum
        d1 += int(rd)
        b1 += int(r1)
        b2 += int(r2)
        b3 += int(r3)
    return n, total, d1, b1, b2, b3


def _numpy(x, dtype) -> np.ndarray:
    """numpy view of a numpy array or torch tensor (squeezing a leading 1×1), in the kernel's dtype."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    x = np.asarray(x)
    while x.ndim > 2 and x.shape[0] == 1:
        x = x[0]
    return x.astype(dtype, copy=False)


def _full_rows(x: np.ndarray) -> np.ndarray:
    """A C-contiguous view for the kernel without copying a row-contiguous crop (a prediction cropped out of
    its padded output): the view spans whole rows of the parent buffer and the kernel reads only the first W
    columns of each. One compiled, vectorised kernel then serves every input and sums in the same order, so a
    cropped model output and the same disparities read back from a file score identically."""
    if x.flags.c_contiguous:
        return x
    item = x.itemsize
    if x.ndim == 2 and x.strides[1] == item and x.strides[0] % item == 0 and x.strides[0] >= x.shape[1] * item:
        return np.lib.stride_tricks.as_strided(x, shape=(x.shape[0], x.strides[0] // item), writeable=False)
    return np.ascontiguousarray(x)


def error_counts(pred, gt, mask, min_disp: float | None = 0.0, max_disp: float | None = None) -> ErrorCounts:
    """Counts over pixels where `mask` and min_disp < gt < max_disp (None: no bound). H×W numpy or torch."""
    p, g, m = _numpy(pred, np.float32), _numpy(gt, np.float32), _numpy(mask, np.bool_)
    if p.ndim != 2 or p.shape != g.shape or m.shape != g.shape:
        raise ValueError(f"prediction {p.shape}, ground truth {g.shape} and mask {m.shape} must be one H×W size")
    lo = np.float32(-np.inf if min_disp is None else min_disp)
    hi = np.float32(np.inf if max_disp is None else max_disp)
    n, total, d1, b1, b2, b3 = _count_errors(_full_rows(p), _full_rows(g), _full_rows(m.view(np.uint8)), lo, hi,
                                             g.shape[1])
    return ErrorCounts(int(n), float(total), int(d1), int(b1), int(b2), int(b3))


def image_metrics(pred, gt, mask, min_disp: float | None = 0.0, max_disp: float | None = None) -> dict:
    """`valid_pixels` and the five metrics of one image (NaN metrics when no pixel is scored)."""
    counts = error_counts(pred, gt, mask, min_disp, max_disp)
    return {"valid_pixels": counts.pixels, **counts.rates()}


def epe(pred, gt, mask) -> float:
    """Mean absolute disparity error (px) over `mask`."""
    return error_counts(pred, gt, mask, None, None).rates()["epe"]


def d1(pred, gt, mask) -> float:
    """% of masked pixels with |e| > 3 px and |e| / gt > 5 % (KITTI D1)."""
    return error_counts(pred, gt, mask, None, None).rates()["d1"]


def bad(pred, gt, mask, threshold: int) -> float:
    """% of masked pixels with |e| > threshold px, threshold in {1, 2, 3}."""
    if threshold not in (1, 2, 3):
        raise ValueError(f"bad-pixel threshold must be 1, 2 or 3, got {threshold}")
    return error_counts(pred, gt, mask, None, None).rates()[f"bad{threshold}"]


@dataclass(frozen=True)
class Aggregate:
    """Metrics over a set of images, and how many images had no scored pixel."""

    metrics: dict
    images: int
    empty_images: int


def aggregate(per_image: Sequence[ErrorCounts] | Iterable[ErrorCounts], how: str = "per-image") -> Aggregate:
    """`per-image`: each image's percentage, then the mean over images with scored pixels.
    `pooled`: every scored pixel of every image counted together (large images weigh more)."""
    per_image = list(per_image)
    scored = [c for c in per_image if c.pixels > 0]
    empty = len(per_image) - len(scored)
    if how == "pooled":
        total = sum(scored, ErrorCounts())
        return Aggregate(total.rates(), len(per_image), empty)
    if how != "per-image":
        raise ValueError(f"unknown aggregation {how!r}; known: {', '.join(AGGREGATIONS)}")
    if not scored:
        return Aggregate({m: math.nan for m in METRICS}, len(per_image), empty)
    rates = [c.rates() for c in scored]
    return Aggregate({m: float(np.mean([r[m] for r in rates])) for m in METRICS}, len(per_image), empty)
