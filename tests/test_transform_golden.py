"""The augmented samples stay bit-identical to those of the released pipeline (before the loader was sped up).

The hashes below were computed with the code as it was before any speed work on `stereo.transforms` (commit
ca3bff3): every per-pixel array of every augmented sample (left, right, disp, valid, nocc and, where present,
super-pixel labels) is fed, with its dtype and shape, into one SHA-256 per case. A case runs many seeds so
that each branch of the chain is taken: symmetric and asymmetric jitter, all op orders, erase boxes inside,
across and outside the later crop, crops and pads. A change that alters a single output bit changes the hash.
"""
from __future__ import annotations

import hashlib

import numpy as np
import pytest

from stereo.datasets import build_dataset
from stereo.transforms import build_train_transform

PER_PIXEL = ("left", "right", "disp", "valid", "nocc", "super_pixel_label")


def digest(samples) -> str:
    h = hashlib.sha256()
    for s in samples:
        for key in PER_PIXEL:
            if key in s:
                a = np.ascontiguousarray(s[key])
                h.update(f"{key}:{a.dtype.str}:{a.shape}".encode())
                h.update(a.tobytes())
    return h.hexdigest()


def textured_sample(h: int, w: int, seed: int, labels: bool = False) -> dict:
    """A photo-like pair from integer arithmetic only (gradients + noise, saturated patches), so it is the same
    on every numpy and OpenCV build; right = left shifted by a smooth disparity, sparse GT."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w]
    base = np.stack([(x * 3 + y) % 256, (y * 2 + 40) % 256, (x + y * 5 + 90) % 256], axis=-1)
    noise = rng.integers(-20, 21, size=(h, w, 3))
    left = np.clip(base + noise, 0, 255).astype(np.uint8)
    left[h // 4:h // 3, w // 5:w // 4] = (255, 0, 0)        # saturated colours
    left[h // 2:h // 2 + 10, :w // 3] = (255, 255, 255)
    shift = 10 + (x * 7 + y * 3) // max(w, 1) % 40
    right = left[y, np.clip(x + shift, 0, w - 1)]
    valid = rng.random((h, w)) < 0.3
    disp = np.where(valid, shift.astype(np.float32) + 0.25, 0).astype(np.float32)
    nocc = valid & (x < w - 50)
    s = {"left": left, "right": right, "disp": disp, "valid": valid, "nocc": nocc, "name": f"t{seed}"}
    if labels:
        s["super_pixel_label"] = ((y // 16) * 1000 + x // 16).astype(np.int32)
    return s


def augmented(sample: dict, transform, seeds) -> list[dict]:
    return [transform(sample, np.random.default_rng(seed)) for seed in seeds]


# (case, image size, transform arguments, seeds) -> hash computed with the pre-speed-up code
CASES = {
    "kitti-sized crop": ((375, 1242), {}, range(60)),
    "pad (image smaller than the crop)": ((300, 500), {}, range(40)),
    "no crop (full image)": ((200, 320), {"crop": None}, range(40)),
    "always asymmetric, always erase": ((375, 1242), {"asymmetric_prob": 1.0, "erase_prob": 1.0}, range(30)),
    "super-pixel labels": ((256, 700), {"crop": (128, 320)}, range(30)),
}
GOLDEN = {
    "kitti-sized crop": "7d60f40b1bdb35a0c0c5c80e4004bb3035dc2d967b9358b589cab1f45dd9194b",
    "pad (image smaller than the crop)": "a88df38258657fa97dd99e1aa80846e652ac31ef7340e714e32df3a67c4c5046",
    "no crop (full image)": "52cdd5d7c426f95d68ed05a044b1952513bfc9f8ba1ca6c43e823eda16f0d320",
    "always asymmetric, always erase": "017ee6f1c49cd7938dc494a9ec8d157c8e91862380ca774c176cc1af7b4f63e6",
    "super-pixel labels": "bee82d0f7abbcd3a39fcf30baf296f63fa3e6d3e8215f8d6a1e7298280c9509f",
    "real KITTI 2015": "d1bf73823301d1e0c9a94c2842cd257db8d953e6c0ee7d1b8fdc0ebd61a65b20",
}


@pytest.mark.parametrize("case", list(CASES))
def test_augmented_samples_match_the_released_pipeline(case):
    (h, w), kwargs, seeds = CASES[case]
    sample = textured_sample(h, w, seed=h + w, labels="labels" in case)
    out = augmented(sample, build_train_transform(**kwargs), seeds)
    assert digest(out) == GOLDEN[case]


def test_real_kitti_items_match_the_released_pipeline(shared_data):
    """The training loader's items (`ds[(i, seed)]`, decode + augmentation) on the real KITTI 2015 sample."""
    ds = build_dataset("kitti15", shared_data / "KITTI2015", subset=True).with_transform(build_train_transform())
    out = [ds[(0, seed)] for seed in range(40)]
    assert digest(out) == GOLDEN["real KITTI 2015"]
