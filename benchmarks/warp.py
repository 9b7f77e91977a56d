"""Forward-warp speed on one 352×832 RGB image, one core: the reference column loop vs stereo.pseudo.warp vs
one backward cv2.remap (a single memory pass, the practical floor).

The reference is a re-implementation of Stereo-from-Mono's `project_image` + `get_occlusion_mask` as described
in ../shared/reference/pseudo-stereo.md: a Python loop over columns, each column's occlusion tested against
every column to its right (O(W²)), then a column-by-column two-tap splat. Input: the SceneFlow sample of
../shared/data (real image, real disparity, cropped to 352×832) when present, else a synthetic scene.

    python benchmarks/warp.py [--repeat 20]
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from stereo.io import read_image, read_pfm  # noqa: E402
from stereo.pseudo.warp import forward_warp  # noqa: E402

SHARED = Path(os.environ.get("STEREO_SHARED_DATA", REPO.parent / "shared" / "data"))
H, W = 352, 832


def load_scene() -> tuple[np.ndarray, np.ndarray, str]:
    root = SHARED / "SceneFlow" / "FlyingThings3D"
    left = root / "frames_cleanpass" / "TEST" / "A" / "0032" / "left" / "0006.png"
    disp = root / "disparity" / "TEST" / "A" / "0032" / "left" / "0006.pfm"
    if left.is_file() and disp.is_file():
        return read_image(left)[:H, :W].copy(), read_pfm(disp)[:H, :W].copy(), "SceneFlow 0032/0006 (crop)"
    rng = np.random.default_rng(0)
    image = cv2.GaussianBlur(rng.integers(0, 256, (H, W, 3), dtype=np.uint8), (0, 0), 2)
    d = np.tile(np.linspace(20, 120, H, dtype=np.float32)[:, None], (1, W))
    d[80:200, 300:450] = 150
    return image, d, "synthetic plane + box"


def reference_project(image: np.ndarray, disp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The reference's column loops (slow by design: this is the baseline being measured)."""
    h, w = disp.shape
    loc = np.arange(w, dtype=np.float64)[None, :] - disp
    lo, hi = np.floor(loc), np.ceil(loc)
    keep_lo, keep_hi = loc >= 0, loc >= 0
    # occlusion: a pixel whose target column is also hit by a pixel further right (moving further: nearer)
    for col in range(w - 2):
        lo_c, hi_c = lo[:, col:col + 1], hi[:, col:col + 1]
        keep_lo[:, col] &= ((lo[:, col + 2:] != lo_c) & (hi[:, col + 2:] != lo_c)).all(axis=1)
        keep_hi[:, col] &= ((lo[:, col + 2:] != hi_c) & (hi[:, col + 2:] != hi_c)).all(axis=1)
    acc = np.zeros((h, w, 3))
    wsum = np.zeros((h, w))
    rows = np.arange(h)
    for col in range(w):
        frac = loc[:, col] - lo[:, col]
        for target, weight, keep in ((lo[:, col], 1 - frac, keep_lo[:, col]), (hi[:, col], frac, keep_hi[:, col])):
            ok = keep & (target >= 0) & (target < w) & (weight > 0)
            t = target[ok].astype(int)
            acc[rows[ok], t] += weight[ok, None] * image[rows[ok], col]
            wsum[rows[ok], t] += weight[ok]
    holes = wsum == 0
    out = np.where(holes[..., None], 0, acc / np.maximum(wsum, 1e-7)[..., None])
    return np.clip(out + 0.5, 0, 255).astype(np.uint8), holes


def timed(fn, repeat: int) -> float:
    """Median CPU seconds of this process per call (on a shared machine, wall time measures the neighbours:
    CPU time is what one core spends; all three contenders run single-threaded)."""
    runs = []
    for _ in range(repeat):
        start = time.process_time()
        fn()
        runs.append(time.process_time() - start)
    return statistics.median(runs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeat", type=int, default=20)
    args = parser.parse_args()
    cv2.setNumThreads(1)
    image, disp, what = load_scene()
    print(f"input: {what}, {W}x{H}, disparity {disp.min():.1f}..{disp.max():.1f} px", flush=True)

    start = time.perf_counter()
    forward_warp(image, disp)
    print(f"first call (JIT compile or cache load), wall: {1000 * (time.perf_counter() - start):.0f} ms")
    ours = timed(lambda: forward_warp(image, disp), args.repeat)
    xs = np.tile(np.arange(W, dtype=np.float32), (H, 1))
    ys = np.tile(np.arange(H, dtype=np.float32)[:, None], (1, W))
    map_x = xs + disp
    remap = timed(lambda: cv2.remap(image, map_x, ys, cv2.INTER_LINEAR), max(args.repeat, 50))
    ref = timed(lambda: reference_project(image, disp), max(1, args.repeat // 10))

    right, holes = forward_warp(image, disp)
    ref_right, ref_holes = reference_project(image, disp)
    both = ~holes & ~ref_holes
    agree = np.abs(right[both].astype(int) - ref_right[both]).max(axis=1) <= 2
    print(f"CPU time per call on one core (load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores):")
    print(f"reference column loop : {1000 * ref:8.1f} ms")
    print(f"stereo.pseudo.warp    : {1000 * ours:8.2f} ms   {ref / ours:6.0f}x faster than the reference "
          f"(target >= 50x)")
    print(f"cv2.remap (backward)  : {1000 * remap:8.2f} ms   warp / remap = {ours / remap:.2f} (target <= 5)")
    print(f"agreement with the reference: {agree.mean():.1%} of pixels within 2 levels; "
          f"holes {holes.mean():.2%} (reference {ref_holes.mean():.2%})")


if __name__ == "__main__":
    main()
