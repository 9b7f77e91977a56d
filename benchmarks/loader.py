"""Training-loader speed on KITTI-sized samples against the raw decode limit (run by hand, not a test).

    python benchmarks/loader.py [--root KITTI2015_ROOT] [--synthetic N] [--rounds R] [--iters M]

Per worker (one thread: OpenCV is limited to one thread, as inside a DataLoader worker) it times
  raw:    cv2.imread of the sample's three files (left, right, 16-bit disparity) and nothing else;
  loader: the dataset's `ds[(i, seed)]` with `build_train_transform()` (decode + checks + colour jitter +
          right-image erasing in the released order + pad/crop 352x640), the item a training DataLoader worker
          produces (`Compose` computes per-pixel work inside the crop window only, see `jitter_erase_crop`).
  pixels: the project's readers (`stereo.io`, through `stereo.png_decoder`) of the same three files: the decode
          the loader really pays, which since the fast PNG path is below the raw limit above; "loader /
          pixels-only" then says what augmentation and the dataset's checks still cost on top of it.
Both run back to back in each of R rounds of M items (alternating which goes first), so each round gives a
ratio measured under the same machine load; the headline is the median of these paired ratios (target
>= 0.85, and >= 0.90 in the second phase). It also prints the best round's samples/s of each and where the
loader's time goes (decode alone, augmentation alone). A second phase repeats this with glibc told to keep freed
memory (`keep_freed_memory`, as the trainer's DataLoader workers do), which removes the page faults of the
per-item 0.5-2 MB arrays. `--cpu-time` measures each round in process CPU time instead of wall time: on a
machine shared with other work, waiting for a core then counts in neither column.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from stereo.datasets import build_dataset
from stereo.io import read_image, read_raw
from stereo.memory import keep_freed_memory
from stereo.transforms import build_train_transform

KITTI_H, KITTI_W = 375, 1242


def write_synthetic_kitti(root: Path, n: int, seed: int = 0) -> Path:
    """n KITTI 2015-layout samples of 375x1242: textured images (smooth structure plus sensor-like noise, so
    PNG compression is photo-like rather than trivially flat) and a sparse 16-bit disparity (/256, 0 = none)."""
    rng = np.random.default_rng(seed)
    base = root / "training"
    for sub in ("image_2", "image_3", "disp_occ_0"):
        (base / sub).mkdir(parents=True, exist_ok=True)
    yy, xx = np.mgrid[0:KITTI_H, 0:KITTI_W].astype(np.float32)
    for i in range(n):
        coarse = cv2.resize(rng.random((24, 80, 3), dtype=np.float32), (KITTI_W, KITTI_H), interpolation=cv2.INTER_CUBIC)
        img = np.clip(coarse * 200 + rng.normal(0, 6, (KITTI_H, KITTI_W, 3)), 0, 255).astype(np.uint8)
        disp = 10 + 60 * yy / KITTI_H + 5 * np.sin(xx / 40)
        shifted = cv2.remap(img, xx + disp, yy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        gt = np.where(rng.random((KITTI_H, KITTI_W)) < 0.2, np.round(disp * 256), 0).astype(np.uint16)
        gt[: KITTI_H // 3] = 0  # no LiDAR returns in the sky, as in KITTI
        name = f"{i:06d}_10.png"
        cv2.imwrite(str(base / "image_2" / name), img)
        cv2.imwrite(str(base / "image_3" / name), shifted)
        cv2.imwrite(str(base / "disp_occ_0" / name), gt)
    return root


CLOCK = time.perf_counter


def time_round(fn, items: list[int]) -> float:
    """Seconds per item for one pass over `items` (wall time, or CPU time with --cpu-time)."""
    t0 = CLOCK()
    for i in items:
        fn(i)
    return (CLOCK() - t0) / len(items)


def measure(raw, loader, decode, augment, pixels, items: list[int], rounds: int) -> dict:
    """Per-round seconds per item of each step, the steps back to back (order alternating per round)."""
    for fn in (raw, loader, decode, augment, pixels):  # warm the page cache and the allocator
        time_round(fn, items[:3])
    out = {"raw": [], "loader": [], "decode": [], "augment": [], "pixels": []}
    steps = [("raw", raw), ("loader", loader), ("decode", decode), ("augment", augment), ("pixels", pixels)]
    for r in range(rounds):
        for label, fn in (steps if r % 2 == 0 else steps[::-1]):
            out[label].append(time_round(fn, items))
    return out


def report(title: str, rounds: dict, target: float) -> float:
    t = {k: min(v) for k, v in rounds.items()}
    med = {k: float(np.median(v)) for k, v in rounds.items()}
    paired = np.array(rounds["raw"]) / np.array(rounds["loader"])
    ratio = float(np.median(paired))
    print(f"{title}: best round (median round in brackets)")
    print(f"  raw decode limit (3x cv2.imread): {1 / t['raw']:7.1f} samples/s  ({t['raw'] * 1e3:.2f} ms "
          f"[{med['raw'] * 1e3:.2f}])")
    print(f"  training loader (decode+augment): {1 / t['loader']:7.1f} samples/s  ({t['loader'] * 1e3:.2f} ms "
          f"[{med['loader'] * 1e3:.2f}])")
    print(f"  pixels only (stereo.io readers):  {1 / t['pixels']:7.1f} samples/s  ({t['pixels'] * 1e3:.2f} ms "
          f"[{med['pixels'] * 1e3:.2f}]); loader / pixels-only: "
          f"{float(np.median(np.array(rounds['pixels']) / np.array(rounds['loader']))):.2f}x median of paired rounds")
    print(f"    of which dataset decode alone:  {t['decode'] * 1e3:.2f} ms [{med['decode'] * 1e3:.2f}]; "
          f"augmentation alone: {t['augment'] * 1e3:.2f} ms [{med['augment'] * 1e3:.2f}]")
    print(f"  loader / raw decode limit: {ratio:.2f}x median of paired rounds (quartiles "
          f"{np.percentile(paired, 25):.2f}-{np.percentile(paired, 75):.2f}; best rounds "
          f"{t['raw'] / t['loader']:.2f}x); target >= {target:.2f}x: {'OK' if ratio >= target else 'BELOW TARGET'}")
    return ratio


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    default_root = REPO.parent / "shared" / "data" / "KITTI2015"
    parser.add_argument("--root", type=Path, default=default_root if default_root.is_dir() else None,
                        help="a KITTI 2015 root (default: ../shared/data/KITTI2015 when present)")
    parser.add_argument("--synthetic", type=int, default=0,
                        help="use N synthetic KITTI-layout samples in a temporary folder instead of --root")
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument("--iters", type=int, default=10, help="items per round")
    parser.add_argument("--no-malloc-phase", action="store_true",
                        help="skip the second phase (glibc told to keep freed memory, see keep_freed_memory)")
    parser.add_argument("--cpu-time", action="store_true",
                        help="time rounds in process CPU time (time.process_time) instead of wall time")
    args = parser.parse_args(argv)
    global CLOCK
    CLOCK = time.process_time if args.cpu_time else time.perf_counter

    cv2.setNumThreads(1)
    with tempfile.TemporaryDirectory() as tmp:
        if args.synthetic or args.root is None:
            root, what = write_synthetic_kitti(Path(tmp), args.synthetic or 3), f"{args.synthetic or 3} synthetic"
        else:
            root, what = args.root, f"real ({args.root})"
        raw_ds = build_dataset("kitti15", root, subset=True)
        transform = build_train_transform()
        ds = raw_ds.with_transform(transform, seed=0)
        files = raw_ds.files
        items = [k % len(files) for k in range(args.iters)]
        sample = raw_ds[0]
        assert sample["left"].shape == (KITTI_H, KITTI_W, 3), sample["left"].shape

        def raw(i):
            f = files[i]
            cv2.imread(str(f.left), cv2.IMREAD_COLOR)
            cv2.imread(str(f.right), cv2.IMREAD_COLOR)
            cv2.imread(str(f.disp), cv2.IMREAD_UNCHANGED)

        def pixels(i):  # the project's own readers (stereo.io): the decoder the loader really uses
            f = files[i]
            read_image(f.left)
            read_image(f.right)
            read_raw(f.disp)

        seeds = iter(range(10**9))
        loader = lambda i: ds[(i, next(seeds))]
        decode = lambda i: raw_ds[i]
        augment = lambda i: transform(sample, np.random.default_rng(next(seeds)))

        print(f"KITTI-sized samples ({KITTI_W}x{KITTI_H}), {what}; 1 worker, cv2 threads 1; "
              f"{args.rounds} rounds x {args.iters} items; {'CPU' if args.cpu_time else 'wall'} time")
        report("default allocator", measure(raw, loader, decode, augment, pixels, items, args.rounds), 0.85)
        if not args.no_malloc_phase:
            if keep_freed_memory():
                report("glibc keeping freed memory (stereo.memory, as the trainer sets in its DataLoader workers)",
                       measure(raw, loader, decode, augment, pixels, items, args.rounds), 0.90)
            else:
                print("(not glibc: the allocator phase is skipped)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
