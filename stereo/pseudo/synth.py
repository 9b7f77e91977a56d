"""Monocular image collection + depth → pseudo-stereo dataset in the `pseudo` layout (see `stereo.pseudo.layout`).

Per image: read, resize (see `output_size`), depth → disparity (seeded scale s), sharpen, forward warp, fill the
holes, write four files atomically. `synthesize` is a pure library call (the orchestrator runs it as a plan
node): resumable — images already recorded in OUT/manifest.json with all four files present are skipped, and the
manifest is rewritten atomically as images finish — and parallel over images (a process pool). Every random
choice of an image (its scale s, its background for `random` fill) comes from a generator seeded by
(seed, name), so the output depends neither on the worker count nor on where a run was resumed.
"""
from __future__ import annotations

import ctypes
import hashlib
import inspect
import json
import math
import multiprocessing
import signal
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Sequence

import cv2
import numpy as np

from stereo.datasets.filehash import hash_cache
from stereo.errors import DatasetError, FormatError, StereoError
from stereo.io import read_image
from stereo.pseudo import layout
from stereo.pseudo.depth import DEFAULT_PNG_SCALE, FolderDepth, TransformersDepth
from stereo.pseudo.disparity import SCALE_RANGE, SHARPEN_THRESHOLD, WIDE_PROB, WIDE_RANGE, ScaleRule, \
    depth_to_disparity, sharpen
from stereo.pseudo.fill import FILL_METHODS, fill_holes
from stereo.pseudo.warp import DEFAULT_DEPTH_TOLERANCE, forward_warp

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".webp", ".tif", ".tiff")
DEPTH_KINDS = ("inverse", "metric")
# the paper: images smaller than 352×640 were resized (aspect kept) to width ≥ 768 and height ≥ 384
SMALL_BELOW = (640, 352)
RESIZE_TO_AT_LEAST = (768, 384)
MANIFEST_VERSION = 1


class SynthError(StereoError):
    """Synthesis cannot start or go on (bad parameters, an output folder made with other parameters)."""


@dataclass(frozen=True)
class SynthParams:
    """Everything that decides the synthesised files (recorded in the manifest and checked on resume)."""

    depth_kind: str = "inverse"
    depth_scale: float = DEFAULT_PNG_SCALE
    depth_model: str | None = None
    fill: str = "random"
    fill_command: tuple[str, ...] | None = None
    seed: int = 0
    width: int | None = None
    height: int | None = None
    scale_range: tuple[float, float] = SCALE_RANGE
    wide_prob: float = WIDE_PROB
    wide_range: tuple[float, float] = WIDE_RANGE
    sharpen_threshold: float = SHARPEN_THRESHOLD
    depth_tolerance: float = DEFAULT_DEPTH_TOLERANCE
    png_compression: int = 1

    def to_json(self) -> dict:
        d = asdict(self)
        for key in ("fill_command", "scale_range", "wide_range"):
            if d[key] is not None:
                d[key] = list(d[key])
        return d

    def check(self) -> None:
        if self.depth_kind not in DEPTH_KINDS:
            raise SynthError(f"unknown depth kind {self.depth_kind!r} (expected one of {', '.join(DEPTH_KINDS)})")
        if self.fill not in FILL_METHODS:
            raise SynthError(f"unknown fill method {self.fill!r} (expected one of {', '.join(FILL_METHODS)})")
        if self.fill == "command" and not self.fill_command:
            raise SynthError("fill 'command' needs a fill command (--fill-command PROGRAM [ARGS...])")
        if (self.width is None) != (self.height is None):
            raise SynthError("give both width and height, or neither")
        if self.width is not None and (self.width < 8 or self.height < 8):
            raise SynthError(f"output size {self.width}x{self.height} is too small")
        if not self.depth_scale > 0:
            raise SynthError(f"depth scale must be positive, got {self.depth_scale}")
        if not 0 <= self.png_compression <= 9:
            raise SynthError(f"PNG compression must be 0..9, got {self.png_compression}")


def image_seed(seed: int, name: str) -> int:
    """A 64-bit seed for one image, from the run seed and the image name only."""
    return int.from_bytes(hashlib.blake2b(f"{seed}:{name}".encode(), digest_size=8).digest(), "little")


def list_images(images_dir) -> list[tuple[str, Path]]:
    """(name, path) of every image under `images_dir` (recursive; hidden files skipped), sorted by name."""
    root = Path(images_dir)
    if not root.is_dir():
        raise DatasetError(str(root), "images folder does not exist")
    found: dict[str, Path] = {}
    for path in sorted(root.rglob("*")):
        rel = path.relative_to(root)
        if any(part.startswith(".") for part in rel.parts) or path.suffix.lower() not in IMAGE_SUFFIXES:
            continue
        if not path.is_file():
            continue
        name = rel.with_suffix("").as_posix()
        if name in found:
            raise DatasetError(str(root), f"two images share the name {name!r}: {found[name].name} and {path.name}")
        found[name] = path
    if not found:
        raise DatasetError(str(root), f"no images ({', '.join(IMAGE_SUFFIXES)}) found")
    return sorted(found.items())


def output_size(width: int, height: int, target: tuple[int, int] | None) -> tuple[tuple[int, int], bool]:
    """((resized width, height), crop?) for an image of width×height.

    Without a target (the paper's rule): an image smaller than 640×352 in either side is scaled up, aspect
    kept, until width ≥ 768 and height ≥ 384; larger images keep their size. With a target W×H: the image is
    scaled (up or down, aspect kept) to the smallest size covering W×H and then centre-cropped to exactly W×H.
    """
    if target is None:
        if width >= SMALL_BELOW[0] and height >= SMALL_BELOW[1]:
            return (width, height), False
        scale = max(RESIZE_TO_AT_LEAST[0] / width, RESIZE_TO_AT_LEAST[1] / height)
        min_w, min_h = RESIZE_TO_AT_LEAST
        return (max(min_w, round(width * scale)), max(min_h, round(height * scale))), False
    tw, th = target
    if (width, height) == (tw, th):
        return (width, height), False
    scale = max(tw / width, th / height)
    return (max(tw, math.ceil(width * scale - 1e-9)), max(th, math.ceil(height * scale - 1e-9))), True


def _resize(array: np.ndarray, size: tuple[int, int], crop_to: tuple[int, int] | None, image: bool) -> np.ndarray:
    """Scale to `size` (area filter when shrinking an image, else bilinear), then centre-crop to `crop_to`."""
    h, w = array.shape[:2]
    if (w, h) != size:
        shrink = image and size[0] < w
        array = cv2.resize(array, size, interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    if crop_to is not None:
        x0 = (size[0] - crop_to[0]) // 2
        y0 = (size[1] - crop_to[1]) // 2
        array = np.ascontiguousarray(array[y0:y0 + crop_to[1], x0:x0 + crop_to[0]])
    return array


@dataclass
class _Context:
    """What every worker needs: the collection, the depth folder or model, the output and the parameters."""

    images: list[tuple[str, Path]]
    images_root: Path
    depth_dir: Path | None
    out_dir: Path
    params: SynthParams
    index: dict[str, int] = field(default_factory=dict)
    depth_source: Callable | None = None

    def source(self) -> Callable:
        if self.depth_source is None:
            p = self.params
            self.depth_source = (TransformersDepth(p.depth_model) if p.depth_model
                                 else FolderDepth(self.depth_dir, p.depth_scale))
        return self.depth_source


_CTX: _Context | None = None


def _die_with_parent() -> None:
    """Linux: a pool worker gets SIGKILL when the synthesising process dies (no orphans after a kill)."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _init_worker(ctx: _Context, single_thread: bool) -> None:
    global _CTX
    if single_thread:
        _die_with_parent()
        cv2.setNumThreads(1)
    ctx.index = {name: i for i, (name, _) in enumerate(ctx.images)}
    _CTX = ctx


def _background_for(ctx: _Context, i: int, rng: np.random.Generator) -> tuple[str, np.ndarray] | tuple[None, None]:
    if ctx.params.fill != "random" or len(ctx.images) < 2:
        return None, None
    j = int(rng.integers(len(ctx.images) - 1))
    j += j >= i
    name, path = ctx.images[j]
    return name, read_image(path)


def synth_one(name: str) -> tuple[str, dict]:
    """Synthesise one image of the worker's collection; returns (name, manifest record)."""
    ctx = _CTX
    p = ctx.params
    i = ctx.index[name]
    path = ctx.images[i][1]
    image = read_image(path)
    source = ctx.source()
    # precomputed depth belongs to the image as stored; a model sees the image at its output size, as the
    # paper resized small images before depth estimation
    depth = source(name, image) if source.precomputed else None
    h, w = image.shape[:2]
    target = (p.width, p.height) if p.width is not None else None
    size, crop = output_size(w, h, target)
    resized = size != (w, h) or crop
    if resized:
        image = _resize(image, size, target if crop else None, image=True)
        if depth is not None:
            depth = _resize(depth, size, target if crop else None, image=False)
    if depth is None:
        depth = source(name, image)
    seed = image_seed(p.seed, name)
    disp_rng, fill_rng = (np.random.default_rng([seed, k]) for k in (0, 1))
    disp, s = depth_to_disparity(depth, p.depth_kind, disp_rng, ScaleRule(p.scale_range, p.wide_prob, p.wide_range))
    wide = s > p.scale_range[1]
    disp = sharpen(disp, p.sharpen_threshold)
    right, holes = forward_warp(image, disp, p.depth_tolerance)
    background_name, background = _background_for(ctx, i, fill_rng)
    right = fill_holes(right, holes, p.fill, background=background, command=p.fill_command, name=name)

    files = layout.sample_paths(ctx.out_dir, name)
    if not resized and path.suffix.lower() == ".png":
        layout.write_bytes_atomic(files[layout.LEFT], path.read_bytes())
    else:
        layout.write_png_atomic(files[layout.LEFT], image, p.png_compression)
    layout.write_pfm_atomic(files[layout.DISPARITY], disp)
    layout.write_png_atomic(files[layout.HOLES], holes.astype(np.uint8) * 255, p.png_compression)
    layout.write_png_atomic(files[layout.RIGHT], right, p.png_compression)
    record = {"s": s, "wide": bool(wide), "source": path.relative_to(ctx.images_root).as_posix(),
              "input_size": [w, h], "size": [image.shape[1], image.shape[0]], "resized": bool(resized),
              "hole_fraction": round(float(holes.mean()), 6), "background": background_name}
    return name, record


def _pool_task(name: str) -> tuple[str, dict]:
    """`synth_one` in a pool worker: user errors travel back as SynthError (FormatError does not unpickle)."""
    try:
        return synth_one(name)
    except StereoError as exc:
        raise SynthError(str(exc)) from None


def _load_manifest(out_dir: Path, params: SynthParams) -> dict:
    path = out_dir / layout.MANIFEST
    if not path.is_file():
        return {}
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise FormatError(path, f"unreadable manifest ({exc}); remove it to start the synthesis again") from None
    old = manifest.get("params", {})
    new = params.to_json()
    changed = [k for k in new if old.get(k) != new[k]]
    if changed:
        diffs = ", ".join(f"{k}: {old.get(k)!r} → {new[k]!r}" for k in changed)
        raise SynthError(f"{out_dir} was synthesised with other parameters ({diffs}); "
                         f"use another output folder or remove it")
    return manifest


class _ManifestWriter:
    """Keeps the manifest in memory and rewrites it atomically as images finish.

    The pause between rewrites is 20× the last rewrite's duration, so small manifests are rewritten after every
    image and rewriting a huge one stays below ~5 % of the run time.
    """

    def __init__(self, path: Path, manifest: dict):
        self.path, self.manifest = path, manifest
        self.interval = 0.0
        self._last = time.monotonic()

    def add(self, name: str, record: dict) -> None:
        self.manifest["images"][name] = record
        if time.monotonic() - self._last >= self.interval:
            self.flush()

    def flush(self) -> None:
        start = time.monotonic()
        self.manifest["count"] = len(self.manifest["images"])
        layout.write_json_atomic(self.path, self.manifest)
        self._last = time.monotonic()
        self.interval = 20 * (self._last - start)


def synthesize(images_dir, depth_dir, out_dir, depth_kind: str = "inverse", fill: str = "random", seed: int = 0,
               width: int | None = None, height: int | None = None, workers: int = 1,
               progress: Callable[..., Iterable] | None = None, depth_scale: float = DEFAULT_PNG_SCALE,
               fill_command: Sequence[str] | None = None, depth_model=None,
               scale_range: tuple[float, float] = SCALE_RANGE, wide_prob: float = WIDE_PROB,
               wide_range: tuple[float, float] = WIDE_RANGE, sharpen_threshold: float = SHARPEN_THRESHOLD,
               depth_tolerance: float = DEFAULT_DEPTH_TOLERANCE, png_compression: int = 1) -> dict:
    """Turn `images_dir` (+ depth maps under `depth_dir`, or a local transformers model `depth_model`) into a
    pseudo-stereo dataset under `out_dir`; returns the manifest (also written to OUT/manifest.json).

    depth_kind: "inverse" (Depth Anything, MiDaS) or "metric". depth_scale: the divisor of 16-bit PNG depth
    (100: Stereo Anything's DA-V2 files). fill: one of FILL_METHODS (`command` runs `fill_command`). width and
    height: an exact output size (see `output_size`). workers: processes (1 = in this process). progress: an
    iterable wrapper such as `orchestrator.cli.common.progress` (called as progress(iterable, total=, desc=)).
    """
    params = SynthParams(depth_kind=depth_kind, depth_scale=float(depth_scale),
                         depth_model=str(depth_model) if depth_model else None, fill=fill,
                         fill_command=tuple(fill_command) if fill_command and fill == "command" else None,
                         seed=int(seed), width=width, height=height, scale_range=tuple(map(float, scale_range)),
                         wide_prob=float(wide_prob), wide_range=tuple(map(float, wide_range)),
                         sharpen_threshold=float(sharpen_threshold), depth_tolerance=float(depth_tolerance),
                         png_compression=int(png_compression))
    params.check()
    if (depth_model is None) == (depth_dir is None):
        raise SynthError("give either a depth folder or a depth model (not both)")
    if depth_model is None and not Path(depth_dir).is_dir():
        raise FormatError(depth_dir, "depth folder does not exist")
    images = list_images(images_dir)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    layout.remove_stale_temporaries(out_dir)
    manifest = _load_manifest(out_dir, params)
    names = {name for name, _ in images}
    done = {name: rec for name, rec in manifest.get("images", {}).items()
            if name in names and layout.is_complete(out_dir, name)}
    manifest = {"format": "pseudo", "version": MANIFEST_VERSION, "params": params.to_json(),
                "images_dir": str(Path(images_dir).resolve()),
                "depth_dir": str(Path(depth_dir).resolve()) if depth_dir is not None else None,
                "images": done, "complete": False, "count": len(done), "total": len(images)}
    writer = _ManifestWriter(out_dir / layout.MANIFEST, manifest)
    writer.flush()
    todo = [name for name, _ in images if name not in done]
    ctx = _Context(images=images, images_root=Path(images_dir),
                   depth_dir=Path(depth_dir) if depth_dir is not None else None, out_dir=out_dir, params=params)
    try:
        for name, record in _run(ctx, todo, workers, progress):
            writer.add(name, record)
    finally:
        manifest["complete"] = len(manifest["images"]) == len(images)
        writer.flush()
    return manifest


# the keyword arguments a `synth:` block of experiments.yaml may give (everything but out_dir and progress)
SYNTH_KEYS = tuple(k for k in inspect.signature(synthesize).parameters if k not in ("out_dir", "progress"))
# of those, the ones that do not change the output
NON_RESULT_KEYS = ("workers",)


def collection_fingerprint(images_dir, depth_dir=None) -> str:
    """Hash of the input collection (image and depth file names, sizes and content hashes, cached per machine by
    stat: `stereo.datasets.filehash`): with the result-deciding synth options, what a plan node's key needs so
    that changed inputs re-synthesise and copied inputs do not."""
    entries = [("i", f"{name}\0{path.suffix}", path) for name, path in list_images(images_dir)]
    if depth_dir is not None and Path(depth_dir).is_dir():
        root = Path(depth_dir)
        entries += [("d", path.relative_to(root).as_posix(), path) for path in
                    sorted(p for p in root.rglob("*") if p.is_file() and not p.name.startswith("."))]
    stats = [(path, path.stat()) for _, _, path in entries]
    hashes = hash_cache().hashes(stats, "sample")
    h = hashlib.sha256(b"content:sample")
    for (tag, name, _), (_, st), digest in zip(entries, stats, hashes):
        h.update(f"{tag}\0{name}\0{st.st_size}\0{digest}\0".encode())
    return h.hexdigest()[:16]


def _run(ctx: _Context, todo: list[str], workers: int, progress) -> Iterable[tuple[str, dict]]:
    wrap = (lambda it: progress(it, total=len(todo), desc="synth")) if progress else (lambda it: it)
    if workers <= 1 or len(todo) <= 1:
        _init_worker(ctx, single_thread=False)
        yield from wrap(synth_one(name) for name in todo)
        return
    # spawn, not fork: a forked child inherits OpenCV's (and torch's) thread pools mid-state and can deadlock in
    # its first call into them; spawned workers start clean (each pays its imports once, about a second)
    with multiprocessing.get_context("spawn").Pool(min(workers, len(todo)), initializer=_init_worker,
                                                   initargs=(ctx, True)) as pool:
        chunk = max(1, min(8, len(todo) // (4 * workers)))
        yield from wrap(pool.imap_unordered(_pool_task, todo, chunksize=chunk))


__all__ = ["synthesize", "synth_one", "output_size", "list_images", "image_seed", "collection_fingerprint",
           "SynthParams", "SynthError", "SYNTH_KEYS", "NON_RESULT_KEYS"]
