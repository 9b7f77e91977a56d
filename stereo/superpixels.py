"""LSC super pixels of the left image, computed once per image and cached outside the dataset.

NMRF's proposal loss needs, per training sample, the super-pixel labels of the full-resolution left image
(OpenCV contrib LSC: region 10, ratio 0.075, 20 iterations, on the float32 BGR image), cropped together with the
sample. Labels are cached as 16-bit PNGs (as upstream stores them, hence labels pass through uint16) in a folder
the trainer chooses beside its runs, keyed by the image's content (a BLAKE2 hash of its pixels), so the same
image in two datasets, a renamed dataset or a resumed run all reuse one file, and nothing is ever written into
a dataset root. Writes are atomic, so parallel loader workers may race harmlessly.
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path

import cv2
import numpy as np

from stereo.errors import StereoError
from stereo.io import read_png16, write_png16

LABEL_KEY = "super_pixel_label"
LSC_REGION_SIZE, LSC_RATIO, LSC_ITERATIONS = 10, 0.075, 20


def lsc_labels(rgb: np.ndarray) -> np.ndarray:
    """H×W×3 uint8 RGB → H×W int32 LSC labels (through uint16, as upstream caches them). One OpenCV thread:
    LSC on float images varies run to run with several."""
    if not hasattr(cv2, "ximgproc"):
        raise StereoError("LSC super pixels need OpenCV's contrib modules (pip install opencv-contrib-python-headless)")
    bgr = cv2.cvtColor(np.asarray(rgb, dtype=np.float32), cv2.COLOR_RGB2BGR)
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        lsc = cv2.ximgproc.createSuperpixelLSC(bgr, region_size=LSC_REGION_SIZE, ratio=LSC_RATIO)
        lsc.iterate(LSC_ITERATIONS)
        labels = lsc.getLabels()
    finally:
        cv2.setNumThreads(threads)
    return labels.astype(np.uint16).astype(np.int32)


def image_key(rgb: np.ndarray) -> str:
    """A content key of an image: its shape and pixels."""
    h = hashlib.blake2b(digest_size=16)
    h.update(repr((rgb.shape, str(rgb.dtype))).encode())
    h.update(np.ascontiguousarray(rgb).data)
    return h.hexdigest()


class SuperpixelCache:
    """`labels(rgb)`: cached LSC labels of an image (computed and stored on first use)."""

    def __init__(self, folder):
        self.folder = Path(folder)

    def path(self, rgb: np.ndarray) -> Path:
        key = image_key(rgb)
        return self.folder / key[:2] / f"{key}_lsc.png"

    def labels(self, rgb: np.ndarray) -> np.ndarray:
        path = self.path(rgb)
        if path.is_file():
            labels = read_png16(path)
            if labels.shape == rgb.shape[:2]:
                return labels.astype(np.int32)
        labels = lsc_labels(rgb)
        tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.png")
        write_png16(tmp, labels.astype(np.uint16))
        os.replace(tmp, path)
        return labels


class AddSuperpixels:
    """Transform step (first in the chain, on the full-resolution sample): adds `super_pixel_label` (H×W int32),
    which the later crop/pad steps then cut like every per-pixel array (padding gets −1)."""

    def __init__(self, folder):
        self.cache = SuperpixelCache(folder)

    def __call__(self, sample, rng):
        out = dict(sample)
        out[LABEL_KEY] = self.cache.labels(sample["left"])
        return out

    def __repr__(self) -> str:
        return f"AddSuperpixels({str(self.cache.folder)!r})"
