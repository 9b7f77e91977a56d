"""The evaluator's own cost per KITTI-sized image against the raw decode of its files (run by hand, not a test).

    python benchmarks/evaluate.py [--kitti KITTI2015_ROOT] [--rounds R] [--images N]

It times, interleaved in R rounds of N images, the CPU time of one thread (so that other processes on a shared
machine do not count; the best round of each is kept):
  decode:   cv2.imread of the 16-bit GT PNG + reading the float32 PFM prediction (raw bytes to an array, the
            floor of any PFM reader) — the denominator;
  scoring:  `evaluate()` over decoded samples and predictions already in memory (prediction size check, the
            protocol's mask, the fused metric pass, per-image records, aggregation, `to_dict`);
  padding:  what the model path adds around a model on the CPU: edge-padding both images to 384x1248 and
            cropping the prediction back (`pad_image`; the crop is scored without a copy). A model on a GPU
            gets its uint8 images padded there (`stereo.evaluate.model_input`), costing the CPU nothing.
It prints each in ms, their ratios to decode (target < 10 %): scoring alone for a
prediction folder or a CUDA model, scoring + host padding for a model on the CPU, and for information the
model-input normalisation (`stereo.transforms.normalize`, part of feeding any model, not counted above).
The GT is the real KITTI 2015 frame in ../shared/data when present, otherwise a synthetic sparse one.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from stereo.evaluate import PredictionFolder, evaluate, pad_image  # noqa: E402
from stereo.io import write_pfm  # noqa: E402
from stereo.protocols import get_protocol  # noqa: E402
from stereo.transforms import normalize  # noqa: E402

KITTI_H, KITTI_W = 375, 1242
DEFAULT_KITTI = REPO.parent / "shared" / "data" / "KITTI2015"


def ground_truth_png(kitti: Path, out: Path) -> Path:
    """The real KITTI GT file, or a synthetic sparse one of the same size (lidar-like: no GT in the top third)."""
    real = kitti / "training" / "disp_occ_0" / "000046_10.png"
    if real.is_file():
        return real
    rng = np.random.default_rng(0)
    disp = np.zeros((KITTI_H, KITTI_W), np.uint16)
    rows = slice(KITTI_H // 3, KITTI_H)
    keep = rng.random((KITTI_H - KITTI_H // 3, KITTI_W)) < 0.2
    disp[rows] = np.where(keep, rng.uniform(1, 150, keep.shape) * 256, 0).astype(np.uint16)
    path = out / "gt.png"
    cv2.imwrite(str(path), disp)
    return path


def read_pfm_raw(path: Path) -> np.ndarray:
    """Header lines, then the float32 body as a (flipped) view: no reader can do less."""
    with open(path, "rb") as fh:
        fh.readline()
        w, h = map(int, fh.readline().split())
        fh.readline()
        body = np.fromfile(fh, "<f4", count=w * h)
    return body.reshape(h, w)[::-1]


class MemoryPredictions(PredictionFolder):
    """Predictions already decoded (the file read is the denominator, not the evaluator's own work)."""

    def __init__(self, arrays: dict):
        self.root, self.arrays = Path("."), arrays

    def read(self, name, size):
        disp = self.arrays[name]
        if disp.shape != tuple(size):
            raise AssertionError("size check")
        return disp


class MemoryDataset:
    """Decoded samples: `len` and `ds[i]`, what `evaluate` uses of a StereoDataset."""

    name = "kitti15-in-memory"

    def __init__(self, samples):
        self.samples = samples

    def __len__(self):
        return len(self.samples)

    def __getitem__(self, i):
        return self.samples[i]


def best_ms(fn, count: int, results: dict, key: str) -> None:
    """CPU time of this thread (time another process takes from it does not count), best round kept."""
    start = time.thread_time()
    fn()
    results[key] = min(results.get(key, float("inf")), (time.thread_time() - start) * 1e3 / count)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--kitti", type=Path, default=DEFAULT_KITTI, help="KITTI 2015 root with 000046_10")
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument("--images", type=int, default=20)
    args = parser.parse_args()
    cv2.setNumThreads(1)
    import torch
    torch.set_num_threads(1)

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        gt_path = ground_truth_png(args.kitti, tmp)
        gt_raw = cv2.imread(str(gt_path), cv2.IMREAD_UNCHANGED)
        gt = gt_raw.astype(np.float32) / 256.0
        rng = np.random.default_rng(1)
        yy, xx = np.mgrid[0:KITTI_H, 0:KITTI_W].astype(np.float32)
        pred = (5 + 60 * yy / KITTI_H + 3 * np.sin(xx / 40) + rng.normal(0, 2, gt.shape)).astype(np.float32)
        pfm = tmp / "000046_10.pfm"
        write_pfm(pfm, pred)
        left = rng.integers(0, 256, (KITTI_H, KITTI_W, 3), dtype=np.uint8)
        right = rng.integers(0, 256, (KITTI_H, KITTI_W, 3), dtype=np.uint8)

        n = args.images
        names = [f"{i:06d}_10" for i in range(n)]
        samples = [{"name": name, "left": left, "right": right, "disp": gt, "valid": gt > 0, "nocc": gt > 0}
                   for name in names]
        dataset, predictions = MemoryDataset(samples), MemoryPredictions({name: pred for name in names})
        padding = get_protocol("stereo-anything").rule("kitti15").padding
        amounts = padding.amounts(KITTI_H, KITTI_W)
        output = np.zeros((KITTI_H + amounts[0] + amounts[1], KITTI_W + amounts[2] + amounts[3]), np.float32)

        def decode():
            for _ in range(n):
                cv2.imread(str(gt_path), cv2.IMREAD_UNCHANGED)
                read_pfm_raw(pfm)

        def scoring():
            evaluate(predictions, dataset, "kitti15").to_dict()

        def pad():
            for _ in range(n):
                pad_image(left, amounts)
                pad_image(right, amounts)
                output[amounts[0]:amounts[0] + KITTI_H, amounts[2]:amounts[2] + KITTI_W]

        from stereo.metrics import error_counts
        valid = samples[0]["valid"]

        def kernel():
            for _ in range(n):
                error_counts(pred, gt, valid, 0.0, 192.0)

        def norm():
            for _ in range(max(1, n // 4)):
                normalize(pad_image(left, amounts))

        evaluate(predictions, MemoryDataset(samples[:1]), "kitti15")  # compile / load the kernel
        results: dict = {}
        for _ in range(args.rounds):
            best_ms(decode, n, results, "decode")
            best_ms(scoring, n, results, "scoring")
            best_ms(pad, n, results, "padding")
            best_ms(kernel, n, results, "kernel")
        for _ in range(3):
            best_ms(norm, max(1, n // 4), results, "normalize")

    scored = int((gt > 0).sum())
    d = results["decode"]
    print(f"KITTI-sized image {KITTI_W}x{KITTI_H} ({'real' if gt_path.parent.name == 'disp_occ_0' else 'synthetic'} "
          f"GT, {scored} GT pixels), padded to {output.shape[1]}x{output.shape[0]}; best of {args.rounds} rounds "
          f"x {n} images, CPU time of one thread")
    print(f"  decode GT PNG + PFM prediction      {d:7.3f} ms/image")
    print(f"  scoring (evaluate, in memory)       {results['scoring']:7.3f} ms/image  {100 * results['scoring'] / d:5.1f} %"
          f"   (of which the metric pass {results['kernel']:.3f} ms)")
    print(f"  padding 2 images + crop (CPU model) {results['padding']:7.3f} ms/image  {100 * results['padding'] / d:5.1f} %"
          f"   (a CUDA model is padded on the GPU: 0 ms here)")
    files_or_gpu = results["scoring"]
    cpu_model = results["scoring"] + results["padding"]
    for label, total in (("predictions folder / CUDA model", files_or_gpu), ("CPU model (+ host padding)", cpu_model)):
        verdict = "meets" if total < 0.1 * d else "misses"
        print(f"  evaluator total, {label:<31} {total:6.3f} ms/image  {100 * total / d:5.1f} %   "
              f"({verdict} the 10 % target)")
    print(f"  (info) normalize one padded image   {results['normalize']:7.3f} ms: model input, not counted")
    return 0 if files_or_gpu < 0.1 * d else 1


if __name__ == "__main__":
    sys.exit(main())
