"""Training augmentation and tensor conversion.

Every random transform takes the sample and a `np.random.Generator` (see `StereoDataset`), so a run's
augmentation depends only on (seed, iteration, sample index). `normalize` and `collate` are shared by the
trainer and the evaluator: models always receive ImageNet-normalised B×3×H×W float tensors.
"""
from __future__ import annotations

import threading
from collections.abc import Sequence

import cv2
import numba
import numpy as np
import torch
from numba.core import types
from numba.extending import intrinsic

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
    valid/nocc B×1×H×W bool, name list; `super_pixel_label` B×1×H×W int32 when every sample has one;
    `occluded` B×1×H×W bool (valid & ~nocc, False for samples without `occlusion`) when any sample has it."""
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
    if any(s.get("occlusion") for s in samples):   # occluded GT pixels where the dataset's mask reaches the loss
        batch["occluded"] = batch["valid"] & ~batch["nocc"] & torch.tensor(
            [bool(s.get("occlusion")) for s in samples]).view(-1, 1, 1, 1)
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
    """Apply transforms in order, all drawing from the one generator (so a seed fixes the whole chain).

    A run of `ColorJitter`, `RandomErase` (either may be absent) and then `RandomCrop` is executed by
    `jitter_erase_crop`: the same draws and the same output bits, computing only the pixels the crop keeps
    (plus the whole-image statistics the recipe needs).
    """

    def __init__(self, transforms: Sequence[Transform]):
        self.transforms = list(transforms)

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        steps, i = self.transforms, 0
        while i < len(steps):
            jitter = steps[i] if type(steps[i]) is ColorJitter else None
            j = i + (jitter is not None)
            erase = steps[j] if j < len(steps) and type(steps[j]) is RandomErase else None
            k = j + (erase is not None)
            if (jitter or erase) and k < len(steps) and type(steps[k]) is RandomCrop:
                sample = jitter_erase_crop(sample, rng, jitter, erase, steps[k])
                i = k + 1
            else:
                sample = steps[i](sample, rng)
                i += 1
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
    (a new array if None; may be `img` itself): OpenCV's float RGB→HSV, the shift added to H, float HSV→RGB,
    then rounding and saturating to uint8 (`cv2.convertScaleAbs`), bit for bit.

    Rows at least `HUE_KERNEL_MIN_WIDTH` pixels wide go through `_rotate_hue_rows`, one compiled pass that
    repeats the arithmetic of OpenCV's vectorised code in registers (2-3x faster than the round trip through
    float buffers); narrower rows, which OpenCV converts with its scalar code, go through OpenCV itself in
    bands of `rows` rows (the float intermediates then stay in cache).
    """
    h, w = img.shape[:2]
    dst = np.empty_like(img, order="C") if dst is None else dst
    if w >= HUE_KERNEL_MIN_WIDTH:
        src_rows, dst_rows = _pixel_rows(img), _pixel_rows(dst)
        if src_rows is not None and dst_rows is not None:
            if np.may_share_memory(img, dst):  # in place: through a scratch image (a copy costs 1/20 of the pass)
                out = _scratch_array("hue", img.shape, np.uint8)
                _rotate_hue_rows(*src_rows, *_pixel_rows(out), h, 3 * w, np.float32(degrees))
                np.copyto(dst, out)
            else:
                _rotate_hue_rows(*src_rows, *dst_rows, h, 3 * w, np.float32(degrees))
            return dst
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


# OpenCV converts a row of float pixels with its vectorised code once the row holds a vector (16 floats in its
# AVX-512 build; measured: every pixel of a row of 16 or more, the last ones included), a narrower row with its
# scalar code, which differs in the last bit and in wrapping a negative hue (docs/RECIPE.md).
HUE_KERNEL_MIN_WIDTH = 16


def _pixel_rows(img: np.ndarray) -> tuple[np.ndarray, int] | None:
    """A uint8 H×W×3 image whose rows are contiguous (a C array or a window of one) as one flat array from its
    first byte to its last plus the row step in bytes; None for any other layout."""
    h, w = img.shape[:2]
    step = img.strides[0]
    if img.dtype != np.uint8 or img.ndim != 3 or img.strides[1:] != (3, 1) or h == 0 or (h > 1 and step < 3 * w):
        return None
    if img.flags.c_contiguous:
        return img.reshape(-1), step
    return np.lib.stride_tricks.as_strided(img, ((h - 1) * step + 3 * w,), (1,)), step


@intrinsic
def _fma32(typingctx, a, b, c):
    """float32 a*b + c rounded once (the fused multiply-add OpenCV's x86 build uses)."""
    def codegen(context, builder, signature, args):
        return builder.fma(*args)
    return types.float32(types.float32, types.float32, types.float32), codegen


_F32 = np.float32
_EPS = _F32(np.finfo(np.float32).eps)
_TO_DEGREES = _F32(360.0) * (_F32(1.0) / _F32(360.0))  # RGB2HSV_f's hscale, rounded as OpenCV rounds it
_TO_SECTORS = _F32(6.0) / _F32(360.0)                  # HSV2RGB_f's hscale
_ZERO, _ONE, _TWO, _THREE, _FOUR, _FIVE, _SIX = (_F32(v) for v in range(7))
_60, _120, _240, _360, _255 = _F32(60), _F32(120), _F32(240), _F32(360), _F32(255)
_SIXTH = _ONE / _SIX  # as OpenCV's 1.0f / 6.0f


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _rotate_hue_rows(src, src_step, dst, dst_step, h, n, shift):
    """`rotate_hue` of `h` rows of `n` bytes (RGB pixels), row y at src[y * src_step] / dst[y * dst_step].

    Per pixel, in float32, the operations of OpenCV's vectorised RGB2HSV_f and HSV2RGB_f in their order and
    rounding (with the multiply-adds its x86 build fuses), then `convertScaleAbs`'s round-half-even and
    saturation. A hue pushed below 0 is not wrapped (it falls into sector 0 with a negative fraction), exactly
    as OpenCV's vectorised code does. Branch-free, so LLVM vectorises the pixel loop; `dst` must not overlap
    `src` (LLVM's run-time overlap check would then take its scalar loop, 15x slower).
    """
    for y in range(h):
        pixels = src[y * src_step:y * src_step + n]
        row = dst[y * dst_step:y * dst_step + n]
        for i in range(n // 3):
            r = _F32(pixels[3 * i])
            g = _F32(pixels[3 * i + 1])
            b = _F32(pixels[3 * i + 2])
            # RGB -> HSV
            v = max(max(r, g), b)
            diff = v - min(min(r, g), b)
            sat = diff / (v + _EPS)
            r_max, g_max = r == v, g == v
            hue = (g - b) if r_max else ((b - r) if g_max else (r - g))
            base = ((_360 if g < b else _ZERO) if r_max else (_120 if g_max else _240))
            hue = _fma32(hue, _60 / (diff + _EPS), base) * _TO_DEGREES
            # the shift, then HSV -> RGB
            hs = (hue + shift) * _TO_SECTORS
            whole = _F32(np.int32(hs))
            frac = hs - whole
            t1 = v * (_ONE - sat)
            t2 = v * _fma32(-sat, frac, _ONE)
            t3 = v * _fma32(-sat, _ONE - frac, _ONE)
            sector = whole - _F32(np.int32(whole * _SIXTH)) * _SIX
            red = v if sector < _ONE else (t2 if sector == _ONE else (t1 if sector < _FOUR else (t3 if sector == _FOUR else v)))
            green = t3 if sector < _ONE else (v if sector < _THREE else (t2 if sector == _THREE else t1))
            blue = t1 if sector < _TWO else (t3 if sector == _TWO else (v if sector < _FIVE else t2))
            row[3 * i] = np.uint8(min(np.rint(abs(red)), _255))
            row[3 * i + 1] = np.uint8(min(np.rint(abs(green)), _255))
            row[3 * i + 2] = np.uint8(min(np.rint(abs(blue)), _255))


_scratch = threading.local()


def _scratch_array(tag, shape: tuple[int, ...], dtype) -> np.ndarray:
    """A scratch array kept per thread under (tag, shape, dtype): fresh arrays of 250 KB and more for every
    image would each cost page faults (glibc maps allocations that large anew). Its contents are never returned."""
    cache = getattr(_scratch, "arrays", None)
    if cache is None:
        cache = _scratch.arrays = {}
    key = (tag, shape, np.dtype(dtype).str)
    arr = cache.get(key)
    if arr is None:
        if len(cache) >= 16:  # many image sizes (a mix of datasets): keep the cache bounded
            cache.clear()
        arr = cache[key] = np.empty(shape, dtype)
    return arr


def _band_buffers(rows: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Two float32 rows×w×3 scratch bands for `rotate_hue`, kept per thread (see `_scratch_array`)."""
    return _scratch_array("rgb", (rows, w, 3), np.float32), _scratch_array("hsv", (rows, w, 3), np.float32)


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


# ---------------------------------------------------------------------------------------------------------
# jitter → erase → crop, computing only what the crop keeps
# ---------------------------------------------------------------------------------------------------------

# Below this many columns a region is left to the unfused chain: OpenCV's vectorised float HSV→RGB (used on
# rows at least one vector wide) wraps a negative hue differently from its scalar code (used on narrower
# rows), so rotating the hue of a narrow region would not reproduce the full-width rotation bit for bit.
MIN_FUSED_WIDTH = 64


def jitter_erase_crop(sample: Sample, rng: np.random.Generator, jitter: "ColorJitter | None",
                      erase: "RandomErase | None", crop: RandomCrop) -> Sample:
    """`Compose([jitter, erase, crop])` (either of the first two may be None) with the same draws and the same
    output bits, but per-pixel work only inside the crop window.

    Every random draw is made first, in the chain's order (jitter's, the erase boxes, the crop offset), since
    none depends on pixel values. Then only what needs the whole image gets it: a contrast step's reference is
    the mean grey of the full image(s) as they are when the step runs, so the steps before it run on the full
    image; the erase fill is the mean colour of the full jittered right image, so when a box reaches into the
    window the right image is jittered in full. Everything else runs on the window alone (about half of a
    KITTI image for the paper's 352x640 crop). Full-image intermediates live in per-thread scratch arrays.
    """
    left, right = sample["left"], sample["right"]
    h, w = left.shape[:2]
    ch, cw = crop.size
    if min(cw, w) < MIN_FUSED_WIDTH and cw < w:
        for step in (jitter, erase, crop):
            if step is not None:
                sample = step(sample, rng)
        return sample

    # The draws, in the order ColorJitter, RandomErase and RandomCrop make them.
    params: list[dict | None] = [None, None]
    pooled = False
    if jitter is not None:
        if rng.random() < jitter.asymmetric_prob:
            params = [jitter.draw(rng), jitter.draw(rng)]
        else:
            params = [jitter.draw(rng)] * 2
            pooled = True
    boxes = erase.boxes(rng, *right.shape[:2]) if erase is not None else []
    y, x = _offset(rng, h, ch), _offset(rng, w, cw)

    y0, x0 = max(y, 0), max(x, 0)
    window = (slice(y0, min(y0 + ch, h)), slice(x0, min(x0 + cw, w)))
    wy1, wx1 = window[0].stop, window[1].stop
    erase_in_view = [(max(b0, y0) - y0, max(b1, x0) - x0, min(b2, wy1) - y0, min(b3, wx1) - x0)
                     for b0, b1, b2, b3 in boxes if b0 < wy1 and b2 > y0 and b1 < wx1 and b3 > x0]

    # How many leading jitter steps each image needs on the full image.
    images = [left, right]
    full_steps = [0, 0]
    if jitter is not None:
        for i, p in enumerate(params):
            full_steps[i] = list(p["order"]).index(1)  # the steps before contrast feed its whole-image mean
        if erase_in_view:
            full_steps[1] = 4
    # Each image is, at any time, the input (full), a scratch array (full, ours to overwrite) or a fresh array
    # of the window (ours, returned). A step writes a new array the first time, then works in place.
    state = ["input", "input"]
    for step in range(4 if jitter is not None else 0):
        op = params[0]["order"][step]
        shared = _step_matrix(op, params[0], images) if pooled and op in (0, 1, 2) else None
        for i in (0, 1):
            p = params[i]
            op = p["order"][step]
            if op == 3 and p["hue"] == 0.0:
                continue
            img, dst = images[i], None
            if step < full_steps[i]:
                if state[i] == "input":
                    dst, state[i] = _scratch_array(("full", i), img.shape, img.dtype), "scratch"
                else:
                    dst = img
            elif state[i] == "window":
                dst = img
            else:
                img, state[i] = img[window], "window"
            if op == 3:
                images[i] = rotate_hue(img, p["hue"] * 360.0, dst)
            else:
                # (a contrast reference is the mean of the image before this step: still the full one)
                matrix = shared if shared is not None else _step_matrix(op, p, [images[i]])
                images[i] = cv2.transform(img, matrix, dst=dst)  # uint8 out: rounds, saturates
    if erase_in_view:
        # the fill is the mean colour of the whole jittered right image, which is then still full
        fill = np.round(np.array(cv2.mean(images[1])[:3])).astype(np.uint8)
    for i in (0, 1):
        if state[i] != "window":
            images[i] = images[i][window].copy()
    for b0, b1, b2, b3 in erase_in_view:
        images[1][b0:b2, b1:b3] = fill

    out = dict(sample)
    ly, lx = min(y, 0), min(x, 0)  # the window's offset into itself: 0, or minus the padding before it
    for key, arr in sample.items():
        if key in IMAGE_KEYS:
            out[key] = _crop_or_pad(images[IMAGE_KEYS.index(key)], ly, lx, ch, cw, replicate=True)
        elif isinstance(arr, np.ndarray) and arr.shape[:2] == (h, w):
            out[key] = _crop_or_pad(arr, y, x, ch, cw, replicate=False, fill=PAD_VALUES.get(key, 0))
    return out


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
