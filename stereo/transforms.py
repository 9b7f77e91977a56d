"""Training augmentation and tensor conversion.

Every random transform takes the sample and a `np.random.Generator` (see `StereoDataset`), so a run's
augmentation depends only on (seed, iteration, sample index). `normalize` and `collate` are shared by the
trainer and the evaluator: models always receive ImageNet-normalised B×3×H×W float tensors.
"""
from __future__ import annotations

import threading
from collections.abc import Sequence

import cv2
import numpy as np
import torch

from stereo.datasets.base import Sample, Transform
from stereo.errors import StereoError

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def normalize(images: np.ndarray | torch.Tensor) -> torch.Tensor:
    """uint8 RGB, H×W×3 or B×H×W×3 (numpy or tensor) → float32 B×3×H×W, ImageNet-normalised."""
    t = torch.as_tensor(images)
    if t.ndim == 3:
        t = t[None]
    t = t.permute(0, 3, 1, 2).float().div_(255.0)
    mean = torch.tensor(IMAGENET_MEAN, dtype=t.dtype, device=t.device).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=t.dtype, device=t.device).view(1, 3, 1, 1)
    return t.sub_(mean).div_(std)


def denormalize(t: torch.Tensor) -> np.ndarray:
    """Inverse of `normalize`: B×3×H×W float → B×H×W×3 uint8 (for classical methods and figures)."""
    mean = torch.tensor(IMAGENET_MEAN, dtype=t.dtype, device=t.device).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=t.dtype, device=t.device).view(1, 3, 1, 1)
    x = (t * std + mean).mul(255.0).round_().clamp_(0, 255).to(torch.uint8)
    return x.permute(0, 2, 3, 1).cpu().numpy()


def collate(samples: Sequence[dict]) -> dict:
    """Stack same-sized samples into a batch: left/right normalised B×3×H×W, disp B×1×H×W float32,
    valid/nocc B×1×H×W bool, name list; `super_pixel_label` B×1×H×W int32 when every sample has one."""
    batch = {
        "left": normalize(np.stack([s["left"] for s in samples])),
        "right": normalize(np.stack([s["right"] for s in samples])),
        "disp": torch.from_numpy(np.stack([s["disp"] for s in samples]))[:, None],
        "valid": torch.from_numpy(np.stack([s["valid"] for s in samples]))[:, None],
        "nocc": torch.from_numpy(np.stack([s["nocc"] for s in samples]))[:, None],
        "name": [s["name"] for s in samples],
    }
    if all("super_pixel_label" in s for s in samples):
        batch["super_pixel_label"] = torch.from_numpy(np.stack([s["super_pixel_label"] for s in samples]))[:, None]
    return batch


# ---------------------------------------------------------------------------------------------------------
# Training augmentation (reference/protocol.md): photometric work on the full image, then pad-or-crop.
# ---------------------------------------------------------------------------------------------------------

IMAGE_KEYS = ("left", "right")
# What padding puts into per-pixel arrays other than images (replicated) and masks (False); default 0.
PAD_VALUES = {"super_pixel_label": -1}
# ITU-R 601 luma, the grey that torchvision's contrast and saturation blend towards.
GREY_WEIGHTS = np.array([0.2989, 0.587, 0.114])
_GREY_ROWS = np.concatenate([np.tile(GREY_WEIGHTS, (3, 1)), np.zeros((3, 1))], axis=1)  # 3×4: grey(x) per channel
_EYE34 = np.eye(3, 4)


class Compose:
    """Apply transforms in order, all drawing from the one generator (so a seed fixes the whole chain)."""

    def __init__(self, transforms: Sequence[Transform]):
        self.transforms = list(transforms)

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        for t in self.transforms:
            sample = t(sample, rng)
        return sample

    def __repr__(self) -> str:
        return f"Compose({self.transforms!r})"


class RandomCrop:
    """Crop every per-pixel array of the sample to `size` = (H, W) at one random offset.

    Where the image is smaller than the crop along an axis, the sample is padded instead, placed at a random
    offset inside the H×W canvas: images are edge-replicated (as the evaluation protocol pads them), `disp` is
    padded with 0 and `valid`/`nocc` with False, so padded pixels never supervise (other arrays: `PAD_VALUES`,
    e.g. super-pixel labels −1). Left and right share the
    offset, hence disparities stay correct. Per-pixel arrays are those whose first two dimensions equal the
    image size; everything else passes through. A pure crop returns views of the input (no copy: the loader
    decodes a fresh sample per item, and the later steps write new arrays).
    """

    def __init__(self, size: tuple[int, int] = (352, 640)):
        h, w = (int(v) for v in size)
        if h <= 0 or w <= 0:
            raise StereoError(f"crop size must be positive, got {h}x{w} (H×W)")
        self.size = (h, w)

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        h, w = sample["left"].shape[:2]
        ch, cw = self.size
        # Along each axis: a crop offset into the image (>= 0), or minus the padding before it (< 0).
        y = _offset(rng, h, ch)
        x = _offset(rng, w, cw)
        out = dict(sample)
        for key, arr in sample.items():
            if isinstance(arr, np.ndarray) and arr.shape[:2] == (h, w):
                out[key] = _crop_or_pad(arr, y, x, ch, cw, replicate=key in IMAGE_KEYS, fill=PAD_VALUES.get(key, 0))
        return out

    def __repr__(self) -> str:
        return f"RandomCrop(size={self.size})"


def _offset(rng: np.random.Generator, size: int, crop: int) -> int:
    if size >= crop:
        return int(rng.integers(0, size - crop + 1))
    return -int(rng.integers(0, crop - size + 1))


def _crop_or_pad(arr: np.ndarray, y: int, x: int, ch: int, cw: int, replicate: bool, fill=0) -> np.ndarray:
    y0, x0 = max(y, 0), max(x, 0)
    part = arr[y0:y0 + ch, x0:x0 + cw]
    top, left = max(-y, 0), max(-x, 0)
    bottom, right = ch - top - part.shape[0], cw - left - part.shape[1]
    if not (top or left or bottom or right):
        return part  # a view: the photometric steps write new arrays, collate stacks into new memory
    if arr.dtype == np.bool_:
        out = np.zeros((ch, cw) + arr.shape[2:], dtype=np.bool_)
        out[top:top + part.shape[0], left:left + part.shape[1]] = part
        return out
    border = cv2.BORDER_REPLICATE if replicate else cv2.BORDER_CONSTANT
    return cv2.copyMakeBorder(np.ascontiguousarray(part), top, bottom, left, right, border, value=fill)


class ColorJitter:
    """Brightness, contrast, saturation and hue jitter in a random order, as torchvision's ColorJitter does on
    the PIL images RAFT-Stereo and OpenStereo feed it (each step rounds and saturates to uint8).

    Factors are drawn uniformly from the given ranges, the hue shift from [-hue, hue] (fraction of the colour
    circle; applied in float HSV, exact up to the step's rounding). With probability
    1 - asymmetric_prob both images get the same factors and order, and the contrast reference (mean grey) is
    pooled over both, as jittering the stacked pair does; otherwise each image draws its own.
    """

    def __init__(self, brightness=(0.6, 1.4), contrast=(0.6, 1.4), saturation=(0.6, 1.4), hue: float = 0.159,
                 asymmetric_prob: float = 0.2):
        for label, span in (("brightness", brightness), ("contrast", contrast), ("saturation", saturation)):
            lo, hi = span
            if not 0 <= lo <= hi:
                raise StereoError(f"{label} range must satisfy 0 <= low <= high, got {span}")
        if not 0 <= hue <= 0.5:
            raise StereoError(f"hue must lie in [0, 0.5], got {hue}")
        if not 0 <= asymmetric_prob <= 1:
            raise StereoError(f"asymmetric_prob must lie in [0, 1], got {asymmetric_prob}")
        self.brightness, self.contrast, self.saturation = tuple(brightness), tuple(contrast), tuple(saturation)
        self.hue = float(hue)
        self.asymmetric_prob = float(asymmetric_prob)

    def draw(self, rng: np.random.Generator) -> dict:
        """One set of jitter parameters: the op order and the four factors."""
        return {"order": rng.permutation(4),
                "brightness": float(rng.uniform(*self.brightness)),
                "contrast": float(rng.uniform(*self.contrast)),
                "saturation": float(rng.uniform(*self.saturation)),
                "hue": float(rng.uniform(-self.hue, self.hue))}

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        out = dict(sample)
        if rng.random() < self.asymmetric_prob:
            for key in IMAGE_KEYS:
                out[key] = apply_jitter([sample[key]], self.draw(rng))[0]
        else:
            out.update(zip(IMAGE_KEYS, apply_jitter([sample[k] for k in IMAGE_KEYS], self.draw(rng))))
        return out

    def __repr__(self) -> str:
        return (f"ColorJitter(brightness={self.brightness}, contrast={self.contrast}, "
                f"saturation={self.saturation}, hue={self.hue}, asymmetric_prob={self.asymmetric_prob})")


def apply_jitter(images: list[np.ndarray], params: dict) -> list[np.ndarray]:
    """Jitter uint8 RGB images with one parameter set (see `ColorJitter.draw`); returns new images.

    brightness b: x*b; contrast c: c*x + (1-c)*m, m the mean grey pooled over all `images` as they are when
    the step runs; saturation s: s*x + (1-s)*grey(x); hue: rotation of the HSV hue. Every step rounds to
    nearest and saturates to 0..255, as on 8-bit images. Brightness, contrast and saturation are each one 3×4
    affine `cv2.transform` (measured faster than a lookup table). The first step writes new arrays (the
    inputs, possibly crop views, are left alone), later ones work in place.
    """
    images = list(images)
    fresh = [False] * len(images)

    def each(step):
        for i, img in enumerate(images):
            images[i] = step(img, img if fresh[i] else None)
            fresh[i] = True

    for op in params["order"]:
        if op in (0, 1, 2):
            matrix = _step_matrix(op, params, images)
            each(lambda img, dst, m=matrix: cv2.transform(img, m, dst=dst))  # uint8 out: rounds, saturates
        elif params["hue"] != 0.0:
            each(lambda img, dst: rotate_hue(img, params["hue"] * 360.0, dst))
    return [img if done else img.copy() for img, done in zip(images, fresh)]


def _step_matrix(op: int, params: dict, images: list[np.ndarray]) -> np.ndarray:
    """The 3×4 affine map of a brightness (0), contrast (1) or saturation (2) step."""
    if op == 0:
        b = params["brightness"]
        return np.array([[b, 0, 0, 0], [0, b, 0, 0], [0, 0, b, 0]], np.float32)
    if op == 1:
        c = params["contrast"]
        npix = sum(img.shape[0] * img.shape[1] for img in images)
        grey = sum(float(GREY_WEIGHTS @ cv2.mean(img)[:3]) * img.shape[0] * img.shape[1] for img in images) / npix
        off = (1.0 - c) * grey
        return np.array([[c, 0, 0, off], [0, c, 0, off], [0, 0, c, off]], np.float32)
    s = params["saturation"]
    m = _GREY_ROWS * (1.0 - s)
    m[:, :3] += _EYE34[:, :3] * s
    return m.astype(np.float32)


def rotate_hue(img: np.ndarray, degrees: float, dst: np.ndarray | None = None, rows: int = 48) -> np.ndarray:
    """Rotate the hue of a uint8 RGB image through float HSV (H in degrees: no quantisation) into `dst`
    (a new array if None; may be `img` itself).

    Works in bands of `rows` rows so the float intermediates stay in cache (3x faster than whole-image).
    """
    h, w = img.shape[:2]
    dst = np.empty_like(img, order="C") if dst is None else dst
    shift = (float(degrees), 0.0, 0.0, 0.0)
    rgb, hsv = _band_buffers(min(rows, h), w)
    for y in range(0, h, rows):
        band = img[y:y + rows]
        f, g = rgb[:band.shape[0]], hsv[:band.shape[0]]
        np.copyto(f, band, casting="unsafe")
        cv2.cvtColor(f, cv2.COLOR_RGB2HSV, dst=g)
        cv2.add(g, shift, dst=g)  # OpenCV wraps a hue outside [0, 360) on the way back
        cv2.cvtColor(g, cv2.COLOR_HSV2RGB, dst=f)
        cv2.convertScaleAbs(f, dst=dst[y:y + rows])  # rounds and saturates to uint8
    return dst


_scratch = threading.local()


def _band_buffers(rows: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Two float32 rows×w×3 scratch bands, kept per thread: fresh 250 KB arrays for every image would each
    cost page faults (glibc maps allocations that large anew)."""
    bufs = getattr(_scratch, "bands", None)
    if bufs is None or bufs[0].shape != (rows, w, 3):
        bufs = _scratch.bands = (np.empty((rows, w, 3), np.float32), np.empty((rows, w, 3), np.float32))
    return bufs


class RandomErase:
    """With probability `prob`, paint 1..max_boxes boxes (sides drawn from `size`, inclusive) into the RIGHT
    image, filled with its mean colour before erasing: simulates occlusions seen by one camera only.

    A box starts anywhere in the image and is clipped at its border (as RAFT-Stereo's eraser does). The left
    image and the ground truth are untouched: the left view stays fully supervised.
    """

    def __init__(self, prob: float = 0.5, max_boxes: int = 2, size: tuple[int, int] = (50, 99)):
        if not 0 <= prob <= 1:
            raise StereoError(f"erase probability must lie in [0, 1], got {prob}")
        if max_boxes < 1 or not 0 < size[0] <= size[1]:
            raise StereoError(f"erase needs max_boxes >= 1 and 0 < min size <= max size, got {max_boxes}, {size}")
        self.prob, self.max_boxes, self.size = float(prob), int(max_boxes), (int(size[0]), int(size[1]))

    def boxes(self, rng: np.random.Generator, h: int, w: int) -> list[tuple[int, int, int, int]]:
        """The (y0, x0, y1, x1) boxes of one draw, clipped to the image (empty when not erasing)."""
        if rng.random() >= self.prob:
            return []
        out = []
        for _ in range(int(rng.integers(1, self.max_boxes + 1))):
            x0, y0 = int(rng.integers(0, w)), int(rng.integers(0, h))
            dx, dy = (int(v) for v in rng.integers(self.size[0], self.size[1] + 1, size=2))
            out.append((y0, x0, min(y0 + dy, h), min(x0 + dx, w)))
        return out

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        right = sample["right"]
        boxes = self.boxes(rng, *right.shape[:2])
        if not boxes:
            return sample
        mean = np.round(np.array(cv2.mean(right)[:3])).astype(np.uint8)
        right = right.copy()
        for y0, x0, y1, x1 in boxes:
            right[y0:y1, x0:x1] = mean
        out = dict(sample)
        out["right"] = right
        return out

    def __repr__(self) -> str:
        return f"RandomErase(prob={self.prob}, max_boxes={self.max_boxes}, size={self.size})"


def build_train_transform(crop: tuple[int, int] | None = (352, 640), jitter: bool = True,
                          asymmetric_prob: float = 0.2, erase_prob: float = 0.5,
                          brightness=(0.6, 1.4), contrast=(0.6, 1.4), saturation=(0.6, 1.4), hue: float = 0.159,
                          erase_boxes: int = 2, erase_size: tuple[int, int] = (50, 99)) -> Transform:
    """The paper's training augmentation: colour jitter (symmetric, asymmetric with `asymmetric_prob`),
    right-image erasing with `erase_prob`, then pad-or-crop to `crop` (None: keep the size). No scaling, no flips.

    The order is the released configs' (jitter → erase → crop on the full-resolution image): the contrast
    reference and the erase fill are means over the whole image, and an erase box may land outside the later
    crop (on large images it often does), so cropping first would erase far more often than the recipe does.
    """
    steps: list[Transform] = []
    if jitter:
        steps.append(ColorJitter(brightness, contrast, saturation, hue, asymmetric_prob))
    if erase_prob > 0:
        steps.append(RandomErase(erase_prob, erase_boxes, erase_size))
    if crop is not None:
        steps.append(RandomCrop(crop))
    return Compose(steps)
