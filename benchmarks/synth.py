"""End-to-end `synthesize` speed (read, disparity, sharpen, warp, fill, write) in images/s on one core, at
352×832 with `random` fill, plus a per-stage breakdown of one image.

Inputs: N distinct 352×832 crops of the real images in ../shared/data (KITTI 2015, SceneFlow, Middlebury,
upscaled where smaller) with a smooth inverse-depth map per image (a ground plane and a few boxes: real depth
statistics matter less than real image content, which decides PNG coding costs); synthetic images without it.

    python benchmarks/synth.py [--images 40] [--workers 1]
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from stereo.io import read_image, read_png16  # noqa: E402
from stereo.pseudo.disparity import disparity_from_inverse, sharpen  # noqa: E402
from stereo.pseudo.fill import fill_holes  # noqa: E402
from stereo.pseudo.layout import encode_png  # noqa: E402
from stereo.pseudo.synth import synthesize  # noqa: E402
from stereo.pseudo.warp import forward_warp  # noqa: E402

SHARED = Path(os.environ.get("STEREO_SHARED_DATA", REPO.parent / "shared" / "data"))
H, W = 352, 832
SOURCES = ["KITTI2015/training/image_2/000046_10.png",
           "SceneFlow/FlyingThings3D/frames_cleanpass/TEST/A/0032/left/0006.png",
           "MiddEval3/trainingQ/Motorcycle/im0.png", "Middlebury2003/teddy/im2.png"]


def real_images() -> list[np.ndarray]:
    found = []
    for rel in SOURCES:
        if (SHARED / rel).is_file():
            img = read_image(SHARED / rel)
            scale = max(W / img.shape[1], H / img.shape[0], 1.0)
            if scale > 1:
                img = cv2.resize(img, (int(np.ceil(img.shape[1] * scale)), int(np.ceil(img.shape[0] * scale))))
            found.append(img)
    return found


def make_collection(root: Path, n: int) -> tuple[Path, Path, str]:
    images, depths = root / "images", root / "depth"
    images.mkdir()
    depths.mkdir()
    rng = np.random.default_rng(0)
    pool = real_images()
    for i in range(n):
        if pool:
            src = pool[i % len(pool)]
            y, x = rng.integers(0, src.shape[0] - H + 1), rng.integers(0, src.shape[1] - W + 1)
            img = src[y:y + H, x:x + W]
        else:
            img = cv2.GaussianBlur(rng.integers(0, 256, (H, W, 3), dtype=np.uint8), (0, 0), 3)
        depth = np.tile(np.linspace(0.1, 1.0, H, dtype=np.float32)[:, None] ** 2, (1, W))
        for _ in range(3):
            y0, x0 = rng.integers(0, H - 80), rng.integers(0, W - 120)
            depth[y0:y0 + 80, x0:x0 + 120] = rng.uniform(0.3, 1.2)
        cv2.imwrite(str(images / f"{i:05d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR),
                    [cv2.IMWRITE_PNG_COMPRESSION, 3])
        cv2.imwrite(str(depths / f"{i:05d}.png"), np.round(depth * 100 * 100).astype(np.uint16))
    return images, depths, "real image crops" if pool else "synthetic images"


def stage_breakdown(images: Path, depths: Path, repeat: int = 10) -> dict[str, float]:
    """Median CPU milliseconds of each stage on image 0 (background: image 1)."""
    def t(fn):
        runs = []
        for _ in range(repeat):
            start = time.process_time()
            out = fn()
            runs.append(time.process_time() - start)
        return 1000 * float(np.median(runs)), out

    times = {}
    times["read image"], image = t(lambda: read_image(images / "00000.png"))
    times["read depth"], depth = t(lambda: read_png16(depths / "00000.png").astype(np.float32) / 100)
    times["disparity"], (disp, _) = t(lambda: disparity_from_inverse(depth, np.random.default_rng(0)))
    times["sharpen"], disp = t(lambda: sharpen(disp))
    times["warp"], (right, holes) = t(lambda: forward_warp(image, disp))
    times["read background"], background = t(lambda: read_image(images / "00001.png"))
    times["random fill"], right = t(lambda: fill_holes(right, holes, "random", background=background))
    times["encode right PNG"], _ = t(lambda: encode_png(right, 1))
    times["encode holes PNG"], _ = t(lambda: encode_png(holes.astype(np.uint8) * 255, 1))
    return times


def _cpu_seconds() -> float:
    """CPU time of this process and its finished children (pool workers): the work, whatever the load."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--images", type=int, default=40)
    parser.add_argument("--workers", type=int, default=1)
    args = parser.parse_args()
    cv2.setNumThreads(1)
    forward_warp(np.zeros((2, 2, 3), np.uint8), np.zeros((2, 2), np.float32))  # load the compiled kernel
    with tempfile.TemporaryDirectory(prefix="synth-bench-") as tmp:
        images, depths, what = make_collection(Path(tmp), args.images)
        start, cpu_start = time.perf_counter(), _cpu_seconds()
        synthesize(images, depths, Path(tmp) / "out", fill="random", workers=args.workers)
        seconds, cpu = time.perf_counter() - start, _cpu_seconds() - cpu_start
        print(f"synthesize: {args.images} images {W}x{H} ({what}), fill=random, workers={args.workers}, "
              f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
        print(f"  wall {seconds:.2f} s = {args.images / seconds:.1f} images/s; CPU {cpu:.2f} s = "
              f"{args.images / cpu:.1f} images/s per core (target >= 10)")
        print("  per stage (CPU ms, one image):")
        for stage, ms in stage_breakdown(images, depths).items():
            print(f"    {stage:18s} {ms:7.2f}")


if __name__ == "__main__":
    main()
