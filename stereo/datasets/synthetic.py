"""Procedural stereo scenes with exact disparity, for the demo corpus and for tests that need known geometry.

A scene is a stack of layers (a full-frame background, the sky, rectangles, discs), each a plane whose
disparity is affine in the left image, d(x, y) = a + b·x + c·y, carrying a procedural texture defined in
left-image coordinates. Both views are z-buffered (larger disparity = nearer): the left pixel (x, y) shows the
nearest layer's texture at (x, y); the right pixel (x_r, y) shows each layer's texture at the left coordinate x
solving x - d(x, y) = x_r. So the right view is the left one warped by the ground truth, exactly: where the
disparity is an integer, `right[y, x - d] == left[y, x]` on every non-occluded pixel. The occlusion mask of the
left view is computed analytically (a nearer layer covers x - d in the right view, or x - d leaves the frame).

Random scenes (`render_scene`) draw their layout, then give each layer a disparity interval taken from the
requested distribution's quantiles in proportion to the layer's visible area, so that the pixel statistics of
the rendered ground truth follow the requested range, mean and median. Everything is vectorised numpy.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

from stereo.errors import StereoError

TEXTURES = ("noise", "stripes", "checker", "gradient")
STYLES = ("indoor", "outdoor", "mixed")
_MAX_SLOPE = 0.5   # |∂d/∂x| of a slanted layer: keeps x - d(x) monotone (a surface never seen from behind)


class SceneError(StereoError):
    """Scene or distribution parameters that cannot describe a renderable scene."""


# --------------------------------------------------------------------------------------------- distribution

@dataclass(frozen=True)
class DisparityDistribution:
    """A continuous distribution of pixel disparities with an exact minimum, maximum, median and mean.

    Its quantile function is a power curve on each half: Q(p) = min + (median - min)·(2p)^alpha below the median
    and median + (max - median)·(2p - 1)^beta above; alpha and beta are solved so that the mean is exact
    (a heavy right tail, as in most stereo datasets, gets beta > 1).
    """

    min: float
    max: float
    mean: float
    median: float
    alpha: float = field(init=False)
    beta: float = field(init=False)

    def __post_init__(self):
        lo, hi, mean, med = (float(v) for v in (self.min, self.max, self.mean, self.median))
        if not (0 <= lo < med < hi):
            raise SceneError(f"disparity distribution needs 0 <= min < median < max, got min {lo}, median {med}, "
                             f"max {hi}")
        if not (lo < mean < hi):
            raise SceneError(f"disparity mean {mean} is outside the range {lo}..{hi}")
        alpha, beta = 1.0, _solve_half(2 * mean - lo - (med - lo) / 2.0 - med, hi - med)
        if beta is None:  # the upper half alone cannot reach the mean: reshape the lower half too
            beta = 1.0 if 2 * mean - lo - med - (hi - med) / 2.0 < (med - lo) / 2.0 else 50.0
            alpha = _solve_half(2 * mean - lo - med - (hi - med) / (beta + 1.0), med - lo)
            if alpha is None:
                raise SceneError(f"no distribution on {lo}..{hi} has median {med} and mean {mean}")
        object.__setattr__(self, "alpha", alpha)
        object.__setattr__(self, "beta", beta)

    def quantile(self, p) -> np.ndarray:
        """Q(p) for p in [0, 1] (array in, array out)."""
        p = np.clip(np.asarray(p, dtype=np.float64), 0.0, 1.0)
        low = self.min + (self.median - self.min) * np.power(np.minimum(2 * p, 1.0), self.alpha)
        high = self.median + (self.max - self.median) * np.power(np.maximum(2 * p - 1, 0.0), self.beta)
        return np.where(p <= 0.5, low, high)

    def interval_mean(self, p0: float, p1: float) -> float:
        """Mean disparity of the probability slice [p0, p1] (midpoint rule; Q is smooth)."""
        if p1 <= p0:
            return float(self.quantile(p0))
        return float(self.quantile(p0 + (p1 - p0) * (np.arange(64) + 0.5) / 64).mean())

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        return self.quantile(rng.random(n))

    def scaled(self, factor: float, cap: float | None = None) -> "DisparityDistribution":
        """The same shape at another image scale (all values × factor), with the maximum optionally capped."""
        hi = self.max * factor if cap is None else min(self.max * factor, cap)
        return DisparityDistribution(self.min * factor, hi, self.mean * factor, self.median * factor)


def _solve_half(target: float, span: float) -> float | None:
    """Exponent k with span / (k + 1) == target (the mean contribution of one half), inside [1/50, 50]."""
    if span <= 0 or target <= 0:
        return None
    k = span / target - 1.0
    return k if 0.02 <= k <= 50.0 else None


# ------------------------------------------------------------------------------------------------ textures

@dataclass(frozen=True)
class Texture:
    """A procedural colour pattern evaluated at continuous left-image coordinates (any float arrays).

    kind: "noise" (multi-octave value noise), "stripes", "checker" or "gradient" (a smooth ramp: little texture,
    the hard case for matching). `detail` adds fine value noise on top so most surfaces stay matchable.
    """

    kind: str
    colors: np.ndarray                 # 2×3 in 0..255
    scale: float                       # feature size in pixels
    angle: float
    phase: float
    lattice: np.ndarray                # G×G random values in [0, 1) for the value noise
    detail: float = 0.0
    contrast: float = 1.0

    def __call__(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        cos, sin = math.cos(self.angle), math.sin(self.angle)
        along = u * cos + v * sin
        if self.kind == "noise":
            t = 0.6 * _value_noise(self.lattice, u, v, self.scale) + 0.4 * _value_noise(self.lattice.T, u, v,
                                                                                         self.scale / 2.7)
            mix = np.clip(0.5 + (t - 0.5) * 2.0 * self.contrast, 0, 1)[..., None]
            rgb = self.colors[0] * (1 - mix) + self.colors[1] * mix
        else:
            if self.kind == "stripes":
                mix = 0.5 + 0.5 * np.sin(2 * np.pi * along / self.scale + self.phase)
            elif self.kind == "checker":
                across = -u * sin + v * cos
                mix = ((np.floor(along / self.scale + self.phase) + np.floor(across / self.scale)) % 2).astype(float)
            elif self.kind == "gradient":
                mix = 0.5 + 0.5 * np.sin(along / (self.scale * 8.0) + self.phase)
            else:
                raise SceneError(f"unknown texture {self.kind!r}; known: {', '.join(TEXTURES)}")
            mix = (0.5 + (mix - 0.5) * self.contrast)[..., None]
            rgb = self.colors[0] * (1 - mix) + self.colors[1] * mix
        if self.detail > 0:
            fine = _value_noise(self.lattice[:, ::-1], u, v, 1.7)
            rgb = rgb + ((fine - 0.5) * (120.0 * self.detail))[..., None]
        return rgb


def _value_noise(lattice: np.ndarray, u: np.ndarray, v: np.ndarray, scale: float) -> np.ndarray:
    """Bilinearly interpolated random G×G lattice (period G·scale pixels), shape u.shape, values in [0, 1]."""
    g = lattice.shape[0]
    flat = lattice.reshape(-1)
    x, y = u / scale, v / scale
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = x - x0, y - y0
    i0, j0 = x0.astype(np.int64) % g, (y0.astype(np.int64) % g) * g
    i1, j1 = (i0 + 1) % g, (j0 + g) % (g * g)
    a, b, c, d = flat[j0 + i0], flat[j0 + i1], flat[j1 + i0], flat[j1 + i1]
    top = a + (b - a) * fx
    return top + (c + (d - c) * fx - top) * fy


def random_texture(rng: np.random.Generator, weights: Mapping[str, float], scale: float = 6.0,
                   detail: float = 0.3, contrast: float = 1.0, palette: str = "any") -> Texture:
    """A texture of a kind drawn with the given weights, random colours (palette "sky": pale blues)."""
    kinds = [k for k in TEXTURES if weights.get(k, 0) > 0]
    unknown = set(weights) - set(TEXTURES)
    if unknown or not kinds:
        raise SceneError(f"texture weights must name some of {', '.join(TEXTURES)}, got {dict(weights)}")
    p = np.array([weights[k] for k in kinds], float)
    kind = kinds[int(rng.choice(len(kinds), p=p / p.sum()))]
    if palette == "sky":
        base = np.array([150.0, 185.0, 230.0]) + rng.uniform(-15, 15, 3)
        colors = np.stack([base, base + rng.uniform(5, 25, 3)])
        kind, detail = "gradient", 0.0
    else:
        colors = rng.uniform(20, 235, (2, 3))
    return Texture(kind=kind, colors=colors, scale=float(scale * rng.uniform(0.6, 1.6)),
                   angle=float(rng.uniform(0, np.pi)), phase=float(rng.uniform(0, 2 * np.pi)),
                   lattice=rng.random((16, 16)), detail=float(detail), contrast=float(contrast))


# -------------------------------------------------------------------------------------------------- layers

@dataclass(frozen=True)
class Layer:
    """One planar surface. shape: "full" (covers everything), "rect" (centre cx, cy, half sizes hw, hh, rotation
    angle) or "ellipse" (same parameters as semi-axes). Disparity d = a + b·x + c·y in left-image pixels, b < 1.
    `has_gt` False marks surfaces without ground truth (the sky)."""

    shape: str
    plane: tuple[float, float, float]
    texture: Texture
    cx: float = 0.0
    cy: float = 0.0
    hw: float = 0.0
    hh: float = 0.0
    angle: float = 0.0
    has_gt: bool = True

    def inside(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        if self.shape == "full":
            return np.ones(np.broadcast(x, y).shape, bool)
        cos, sin = math.cos(self.angle), math.sin(self.angle)
        du, dv = x - self.cx, y - self.cy
        u, v = du * cos + dv * sin, -du * sin + dv * cos
        if self.shape == "rect":
            return (np.abs(u) < self.hw) & (np.abs(v) < self.hh)
        if self.shape == "ellipse":
            return (u / self.hw) ** 2 + (v / self.hh) ** 2 < 1.0
        raise SceneError(f"unknown layer shape {self.shape!r}; known: full, rect, ellipse")

    def rows(self, height: int) -> slice:
        """The image rows the shape can touch (views differ only along x, so this holds for both)."""
        if self.shape == "full":
            return slice(0, height)
        ey = self.hw * abs(math.sin(self.angle)) + self.hh * abs(math.cos(self.angle))
        return slice(max(0, int(math.floor(self.cy - ey))), max(0, min(height, int(math.ceil(self.cy + ey)) + 1)))

    def disparity(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        a, b, c = self.plane
        return a + b * x + c * y

    def source_x(self, x_right: np.ndarray, y: np.ndarray) -> np.ndarray:
        """The left-image x whose point lands on x_right in the right view: x - d(x, y) = x_right."""
        a, b, c = self.plane
        return (x_right + a + c * y) / (1.0 - b)


# ----------------------------------------------------------------------------------------------- rendering

@dataclass
class RenderedScene:
    """Both views and the exact ground truth of the left view.

    disparity: dense true disparity (sky 0). valid: GT given (not sky, and inside the sparse GT pattern).
    occluded: the left pixel is not visible in the right view (a nearer surface, or outside the frame).
    layer, right_layer: index of the visible layer per pixel of the left and of the right view.
    out_of_frame: the left pixel's match x - d falls outside the right image (a subset of `occluded`).
    """

    left: np.ndarray
    right: np.ndarray
    disparity: np.ndarray
    valid: np.ndarray
    occluded: np.ndarray
    layer: np.ndarray
    right_layer: np.ndarray

    @property
    def out_of_frame(self) -> np.ndarray:
        x_r = np.arange(self.disparity.shape[1])[None, :] - self.disparity
        return self.occluded & ((x_r < 0) | (x_r > self.disparity.shape[1] - 1))

    @property
    def nocc(self) -> np.ndarray:
        return self.valid & ~self.occluded

    def as_sample(self, name: str) -> dict:
        """The sample contract (disp 0 where there is no GT)."""
        disp = np.where(self.valid, self.disparity, 0).astype(np.float32)
        return {"left": self.left, "right": self.right, "disp": disp, "valid": self.valid.copy(),
                "nocc": self.nocc, "name": name}


def _zbuffer(layers: Sequence[Layer], xs: np.ndarray, ys: np.ndarray, right_view: bool):
    """Nearest layer per pixel: (index, disparity, the left-image x to sample its texture at)."""
    best_d = np.full(xs.shape, -np.inf)
    best_k = np.full(xs.shape, -1, np.int64)
    best_u = np.zeros(xs.shape)
    for k, layer in enumerate(layers):
        rows = layer.rows(xs.shape[0])
        x, y = xs[rows], ys[rows]
        u = layer.source_x(x, y) if right_view else x
        d = layer.disparity(u, y)
        take = layer.inside(u, y) & (d > best_d[rows])
        best_d[rows][take], best_k[rows][take], best_u[rows][take] = d[take], k, u[take]
    return best_k, best_d, best_u


def _shade(layers: Sequence[Layer], index: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    img = np.zeros(index.shape + (3,))
    for k, layer in enumerate(layers):
        sel = index == k
        if sel.any():
            img[sel] = layer.texture(u[sel], v[sel])
    return img


def render_layers(layers: Sequence[Layer], height: int, width: int, *, rng: np.random.Generator | None = None,
                  noise: float = 0.0, photometric: float = 0.0, gt_mask: np.ndarray | None = None,
                  grey: bool = False) -> RenderedScene:
    """Render both views of a layer stack. noise: std of independent Gaussian sensor noise per view (grey levels);
    photometric: amplitude of a random gain/offset of the right view; gt_mask: where GT is given (default all);
    grey: luminance only (as ETH3D's grey cameras), still three channels."""
    for layer in layers:
        if not layer.plane[1] < 1.0:
            raise SceneError(f"layer slope b = {layer.plane[1]} must be < 1 (the surface would face away)")
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    k_left, d_left, _ = _zbuffer(layers, xs, ys, right_view=False)
    k_right, _, u_right = _zbuffer(layers, xs, ys, right_view=True)
    if (k_left < 0).any() or (k_right < 0).any():
        raise SceneError("some pixels are covered by no layer (add a 'full' background layer)")
    left = _shade(layers, k_left, xs, ys)
    right = _shade(layers, k_right, u_right, ys)

    # occlusion: the point lands outside the right frame, or a nearer layer covers where it lands
    x_r = xs - d_left
    occluded = (x_r < 0) | (x_r > width - 1)
    for layer in layers:
        rows = layer.rows(height)
        u = layer.source_x(x_r[rows], ys[rows])
        occluded[rows] |= layer.inside(u, ys[rows]) & (layer.disparity(u, ys[rows]) > d_left[rows] + 1e-6)

    has_gt = np.array([layer.has_gt for layer in layers])[k_left]
    valid = has_gt if gt_mask is None else has_gt & gt_mask
    if rng is not None and photometric > 0:
        gain = 1.0 + rng.uniform(-photometric, photometric, 3)
        right = right * gain + rng.uniform(-photometric, photometric) * 40.0
    if rng is not None and noise > 0:
        left = left + rng.normal(0.0, noise, left.shape)
        right = right + rng.normal(0.0, noise, right.shape)
    if grey:
        luma = np.array([0.299, 0.587, 0.114])
        left, right = (np.repeat((img @ luma)[..., None], 3, axis=2) for img in (left, right))
    to8 = lambda img: np.clip(np.rint(img), 0, 255).astype(np.uint8)  # noqa: E731
    disparity = np.where(has_gt, d_left, 0.0).astype(np.float32)
    return RenderedScene(left=to8(left), right=to8(right), disparity=disparity, valid=valid,
                         occluded=occluded, layer=k_left, right_layer=k_right)


# ------------------------------------------------------------------------------------------- random scenes

@dataclass(frozen=True)
class SceneParams:
    """What a random scene looks like.

    height, width: image size. baseline (m), focal (px): the rig; they fix depth = focal·baseline/disparity
    (`depth_of`), while the disparity distribution fixes what the images show. style: "outdoor" (sky band without
    GT at the top, a ground plane receding to the horizon), "indoor" (a back wall, more and larger objects) or
    "mixed" (either, per scene). objects: min/max number of foreground objects. slant: probability that a layer
    is a slanted plane. textures: relative weights of the texture kinds; texture_scale: feature size (px);
    detail: fine texture on top; contrast. noise: sensor noise std (grey levels); photometric: right-view gain
    and offset amplitude. gt_density: fraction of all pixels given GT (1 = dense; KITTI-like LiDAR about 0.25),
    confined to the rows below gt_top·height. grey: luminance-only images.
    """

    disparity: DisparityDistribution
    height: int = 96
    width: int = 192
    baseline: float = 0.54
    focal: float = 180.0
    style: str = "mixed"
    objects: tuple[int, int] = (4, 9)
    slant: float = 0.4
    textures: Mapping[str, float] = field(default_factory=lambda: {"noise": 2, "stripes": 1, "checker": 1,
                                                                    "gradient": 0.5})
    texture_scale: float = 6.0
    detail: float = 0.3
    contrast: float = 1.0
    noise: float = 1.0
    photometric: float = 0.0
    gt_density: float = 1.0
    gt_top: float = 0.0
    grey: bool = False

    def __post_init__(self):
        if self.style not in STYLES:
            raise SceneError(f"unknown scene style {self.style!r}; known: {', '.join(STYLES)}")
        if self.height < 8 or self.width < 8:
            raise SceneError(f"image size {self.width}x{self.height} is too small")
        if not (0 < self.gt_density <= 1) or not (0 <= self.gt_top < 1):
            raise SceneError("gt_density must be in (0, 1] and gt_top in [0, 1)")
        if self.gt_density > 1 - self.gt_top + 1e-9:
            raise SceneError(f"gt_density {self.gt_density} cannot fit below gt_top {self.gt_top}")

    def depth_of(self, disparity: np.ndarray) -> np.ndarray:
        """Metric depth of a disparity map for this rig (inf where the disparity is 0)."""
        with np.errstate(divide="ignore"):
            return np.where(disparity > 0, self.focal * self.baseline / np.maximum(disparity, 1e-12), np.inf)


def _layout(params: SceneParams, rng: np.random.Generator) -> tuple[list[dict], float | None]:
    """Shapes and slant directions, back to front (disparities come later). Returns (layers, horizon row)."""
    h, w = params.height, params.width
    outdoor = params.style == "outdoor" or (params.style == "mixed" and rng.random() < 0.5)
    horizon = float(h * rng.uniform(0.25, 0.45)) if outdoor else None
    specs: list[dict] = [{"shape": "full", "slant": "y" if outdoor else str(rng.choice(["x", "y"]))}]
    n = int(rng.integers(params.objects[0], params.objects[1] + 1))
    for i in range(n):
        depth_rank = (i + 1) / (n + 1)                       # nearer objects are drawn larger
        size = min(h, w) * rng.uniform(0.12, 0.35) * (0.7 + 0.8 * depth_rank)
        aspect = rng.uniform(0.5, 2.0)
        shape = str(rng.choice(["rect", "rect", "ellipse"]))
        angle = float(rng.uniform(-0.6, 0.6)) if rng.random() < 0.4 else 0.0
        cy = rng.uniform(0.1 * h, h) if horizon is None else rng.uniform(horizon - 0.2 * h, h)
        specs.append({"shape": shape, "cx": float(rng.uniform(-0.05 * w, 1.05 * w)), "cy": float(cy),
                      "hw": float(size * math.sqrt(aspect)), "hh": float(size / math.sqrt(aspect)), "angle": angle,
                      "slant": str(rng.choice(["x", "y"])) if rng.random() < params.slant else "none"})
    return specs, horizon


def _bbox(spec: dict, h: int, w: int) -> tuple[float, float, float, float]:
    """Axis-aligned extent of a shape clipped to the frame: (x0, x1, y0, y1)."""
    if spec["shape"] == "full":
        return 0.0, w - 1.0, 0.0, h - 1.0
    cos, sin = abs(math.cos(spec["angle"])), abs(math.sin(spec["angle"]))
    ex, ey = spec["hw"] * cos + spec["hh"] * sin, spec["hw"] * sin + spec["hh"] * cos
    x0, x1 = max(0.0, spec["cx"] - ex), min(w - 1.0, spec["cx"] + ex)
    y0, y1 = max(0.0, spec["cy"] - ey), min(h - 1.0, spec["cy"] + ey)
    return x0, max(x1, x0 + 1.0), y0, max(y1, y0 + 1.0)


def _plane_in(lo: float, mean: float, hi: float, slant: str, box: tuple[float, float, float, float],
              rng: np.random.Generator) -> tuple[float, float, float]:
    """An affine disparity plane centred on `mean` whose values over the box stay inside [lo, hi] (so the
    layer order is kept); "y" slants are nearer at the bottom, like a ground plane."""
    x0, x1, y0, y1 = box
    half = max(0.0, min(mean - lo, hi - mean))
    if slant == "y":
        c = 2.0 * half / (y1 - y0)
        return mean - c * (y0 + y1) / 2.0, 0.0, c
    if slant == "x":
        b = min(2.0 * half / (x1 - x0), _MAX_SLOPE) * (1 if rng.random() < 0.5 else -1)
        return mean - b * (x0 + x1) / 2.0, b, 0.0
    return mean, 0.0, 0.0


def render_scene(params: SceneParams, seed) -> RenderedScene:
    """A random scene whose ground-truth pixel distribution follows `params.disparity` (seed: an int or a
    sequence of ints for `np.random.default_rng`)."""
    rng = np.random.default_rng(seed)
    h, w = params.height, params.width
    specs, horizon = _layout(params, rng)

    # visible area of each layer in the left view, with the back-to-front order fixed by the list order
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    owner = np.zeros((h, w), np.int64)
    for k, spec in enumerate(specs[1:], start=1):
        probe = Layer(spec["shape"], (0.0, 0.0, 0.0), None, spec["cx"], spec["cy"], spec["hw"], spec["hh"],
                      spec["angle"])
        rows = probe.rows(h)
        owner[rows][probe.inside(xs[rows], ys[rows])] = k
    sky = ys < horizon if horizon is not None else np.zeros((h, w), bool)
    sky &= owner == 0
    counts = np.bincount(owner[~sky], minlength=len(specs)).astype(float)
    edges = np.concatenate([[0.0], np.cumsum(counts)]) / max(counts.sum(), 1.0)
    bounds = params.disparity.quantile(edges)
    means = [params.disparity.interval_mean(edges[k], edges[k + 1]) for k in range(len(specs))]

    layers: list[Layer] = []
    tex = dict(scale=params.texture_scale, detail=params.detail, contrast=params.contrast)
    if horizon is not None:
        layers.append(Layer("full", (0.0, 0.0, 0.0), random_texture(rng, params.textures, palette="sky", **tex),
                            has_gt=False))
    for k, spec in enumerate(specs):
        lo, hi = bounds[k], bounds[k + 1]
        gap = min(1e-3, (hi - lo) / 4.0)                     # disjoint intervals: no two layers tie
        lo, hi = lo + gap, hi - gap
        if spec["shape"] == "full" and horizon is not None:  # outdoor background: the ground, horizon to bottom
            shape, box = "rect", (0.0, w - 1.0, horizon, h - 1.0)
            geometry = {"cx": w / 2.0, "cy": (horizon + 2.0 * h) / 2.0, "hw": 4.0 * w, "hh": (2.0 * h - horizon) / 2.0}
        else:
            shape, box = spec["shape"], _bbox(spec, h, w)
            geometry = {key: spec.get(key, 0.0) for key in ("cx", "cy", "hw", "hh", "angle")}
        plane = _plane_in(lo, min(max(means[k], lo), hi), hi, spec["slant"], box, rng)
        layers.append(Layer(shape, plane, random_texture(rng, params.textures, **tex), **geometry))
    gt_mask = _gt_pattern(params, rng)
    return render_layers(layers, h, w, rng=rng, noise=params.noise, photometric=params.photometric, gt_mask=gt_mask,
                         grey=params.grey)


def _gt_pattern(params: SceneParams, rng: np.random.Generator) -> np.ndarray | None:
    """Where GT is given: dense (None), or a LiDAR-like random pattern below gt_top of the given overall density."""
    if params.gt_density >= 1.0 and params.gt_top == 0:
        return None
    h, w = params.height, params.width
    top = int(round(params.gt_top * h))
    mask = np.zeros((h, w), bool)
    region = (h - top) * w
    keep = rng.random((h - top, w)) < params.gt_density * h * w / region
    mask[top:] = keep
    return mask
