"""Zero-shot evaluation of a model, or of a folder of predictions, on one benchmark under one named protocol.

`evaluate(predictor, dataset, benchmark, protocol)` scores every sample of `dataset`: the predictor is a model
honouring the model contract (run in eval mode under `torch.inference_mode`, inputs normalised with
`stereo.transforms.normalize` and padded as the protocol says, output cropped back), or a `PredictionFolder`
("bring your own predictions": `DIR/<name>.pfm` or `DIR/<name>.png`, 16-bit / 256, `<name>` = the sample's name).
The protocol decides the scored pixels, the headline metric and the averaging (`stereo.protocols`); the metrics
are `stereo.metrics`. `save_predictions=DIR` writes the layout a `PredictionFolder` reads back, so a later
evaluation of the saved folder gives identical numbers.
"""
from __future__ import annotations

import contextlib
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Iterator

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from stereo.errors import EvaluationError, FormatError
from stereo.io import read_pfm, read_png16, write_pfm
from stereo.metrics import METRICS, ErrorCounts, aggregate, error_counts
from stereo.protocols import DEFAULT_PROTOCOL, BENCHMARKS, BenchmarkRule, Padding, get_protocol
from stereo.transforms import normalize


@dataclass(frozen=True)
class ImageResult:
    """One image's scored pixel count and metrics (NaN metrics when it has no scored pixel)."""

    name: str
    valid_pixels: int
    epe: float
    d1: float
    bad1: float
    bad2: float
    bad3: float

    @classmethod
    def from_counts(cls, name: str, counts: ErrorCounts) -> "ImageResult":
        return cls(name, counts.pixels, **counts.rates())

    def to_dict(self) -> dict:
        return {"name": self.name, "valid_pixels": self.valid_pixels, **{m: getattr(self, m) for m in METRICS}}


@dataclass(frozen=True)
class EvalResult:
    """Result of one evaluation. `value` is the headline metric, aggregated as the protocol says (`mean` too:
    the per-image mean, or the pooled rates for pooled protocols). `empty_images`: names of images without any
    scored pixel, left out of the mean (the reference code would have scored them 0)."""

    benchmark: str
    protocol: str
    metric: str
    value: float
    mean: dict
    images: list[ImageResult]
    empty_images: tuple[str, ...] = field(default=())

    def to_dict(self) -> dict:
        """The JSON shape of `orchestrate evaluate --json`."""
        return {"benchmark": self.benchmark, "protocol": self.protocol, "metric": self.metric, "value": self.value,
                "mean": dict(self.mean), "images": [im.to_dict() for im in self.images]}


class PredictionFolder:
    """Disparity predictions on disk: `root/<name>.pfm`, else `root/<name>.png` (16-bit, disparity × 256)."""

    def __init__(self, root):
        self.root = Path(root).expanduser()
        if not self.root.is_dir():
            raise EvaluationError(f"prediction folder {self.root} does not exist")

    def path(self, name: str) -> Path:
        for suffix in (".pfm", ".png"):
            candidate = self.root / f"{name}{suffix}"
            if candidate.is_file():
                return candidate
        raise EvaluationError(f"no prediction for sample {name!r}: neither {self.root / (name + '.pfm')} "
                              f"nor {self.root / (name + '.png')} exists")

    def read(self, name: str, size: tuple[int, int]) -> np.ndarray:
        """The prediction for `name` as H×W float32; EvaluationError when it is unreadable or not `size` (H, W)."""
        path = self.path(name)
        try:
            disp = read_pfm(path) if path.suffix == ".pfm" else read_png16(path).astype(np.float32) / 256.0
        except FormatError as exc:
            raise EvaluationError(f"prediction {exc}") from exc
        if disp.shape != tuple(size):
            got = f"{disp.shape[1]}x{disp.shape[0]}" + (f"x{disp.shape[2]}" if disp.ndim == 3 else "")
            raise EvaluationError(f"prediction {path} is {got}, but sample {name!r} is {size[1]}x{size[0]}")
        return disp


_OUT_OF_MEMORY = (MemoryError, getattr(torch, "OutOfMemoryError", torch.cuda.OutOfMemoryError))


def _is_out_of_memory(exc: BaseException) -> bool:
    """CUDA and CPU allocation failures (the CPU allocator raises a plain RuntimeError)."""
    if isinstance(exc, _OUT_OF_MEMORY):
        return True
    text = str(exc).lower()
    return isinstance(exc, RuntimeError) and any(s in text for s in (
        "out of memory", "not enough memory", "can't allocate memory", "cannot allocate memory"))


def _model_device(model) -> torch.device:
    if isinstance(model, torch.nn.Module):
        for tensor in list(model.parameters()) + list(model.buffers()):
            return tensor.device
    return torch.device("cpu")


def pad_image(image: np.ndarray, amounts: tuple[int, int, int, int]) -> np.ndarray:
    """Edge-replicate padding of an H×W(×C) array by (top, bottom, left, right)."""
    if not any(amounts):
        return image
    return cv2.copyMakeBorder(image, *amounts, cv2.BORDER_REPLICATE)


def model_input(image: np.ndarray, amounts: tuple[int, int, int, int], device: torch.device,
                on_device: bool | None = None) -> torch.Tensor:
    """Padded, normalised 1×3×H×W input. On a GPU (`on_device`, the default there) the uint8 image is copied
    first (a quarter of the bytes), then normalised and padded on the GPU, costing the CPU nothing; on the CPU
    it is padded as uint8 (the fewest bytes to copy), then normalised. Normalisation is per pixel, so both
    orders give the same tensor."""
    if not (device.type != "cpu" if on_device is None else on_device):
        return normalize(np.ascontiguousarray(pad_image(image, amounts))).to(device)
    x = normalize(torch.from_numpy(np.ascontiguousarray(image)).to(device, non_blocking=True))
    top, bottom, left, right = amounts
    return F.pad(x, (left, right, top, bottom), mode="replicate") if any(amounts) else x


def predict(model: torch.nn.Module, left: np.ndarray, right: np.ndarray, padding: Padding,
            device: torch.device | None = None, precision: str = "fp32", name: str = "") -> np.ndarray:
    """One pair through a model in eval mode: pad, normalise, infer, crop back → H×W float32 disparity."""
    h, w = left.shape[:2]
    amounts = padding.amounts(h, w)
    top, _, lft, _ = amounts
    device = device or _model_device(model)
    autocast = (torch.autocast(device.type, dtype={"bf16": torch.bfloat16, "fp16": torch.float16}[precision])
                if precision != "fp32" else contextlib.nullcontext())
    ph, pw = h + amounts[0] + amounts[1], w + amounts[2] + amounts[3]
    try:
        x, y = (model_input(image, amounts, device) for image in (left, right))
        with torch.inference_mode(), autocast:
            out = model(x, y)
        if not isinstance(out, torch.Tensor) or out.ndim != 4 or tuple(out.shape[:2]) != (1, 1) \
                or tuple(out.shape[2:]) != (ph, pw):
            shape = tuple(out.shape) if isinstance(out, torch.Tensor) else type(out).__name__
            raise EvaluationError(f"model {getattr(model, 'model_name', type(model).__name__)!r} returned {shape} "
                                  f"for a 1x3x{ph}x{pw} input; the contract is 1x1x{ph}x{pw} disparity in eval()")
        return out[0, 0, top:top + h, lft:lft + w].float().cpu().numpy()
    except EvaluationError:
        raise
    except Exception as exc:
        if not _is_out_of_memory(exc):
            raise
        if device.type == "cuda":
            torch.cuda.empty_cache()
        raise EvaluationError(f"out of memory evaluating sample {name!r}: image {w}x{h} (padded to {pw}x{ph}) "
                              f"does not fit on {device} ({type(exc).__name__}); evaluate on a larger device "
                              f"or a smaller resolution") from exc


def colourize(disp: np.ndarray, vmax: float) -> np.ndarray:
    """Disparity → H×W×3 uint8 BGR (OpenCV turbo colour map, 0..vmax); non-finite values black."""
    finite = np.isfinite(disp)
    scaled = np.clip(np.where(finite, disp, 0.0) * (255.0 / max(vmax, 1e-6)), 0, 255).astype(np.uint8)
    out = cv2.applyColorMap(scaled, cv2.COLORMAP_TURBO)
    out[~finite] = 0
    return out


def _write_colour(folder: Path, name: str, disp: np.ndarray, gt: np.ndarray, scored: np.ndarray) -> None:
    """Scale by the GT's maximum (same scale for every model on one image), else the prediction's 99th pct."""
    vmax = float(gt[scored].max()) if scored.any() else float(np.nanpercentile(np.where(np.isfinite(disp), disp,
                                                                                           np.nan), 99))
    path = folder / f"{name}.png"
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), colourize(disp, vmax if np.isfinite(vmax) else 1.0)):
        raise EvaluationError(f"cannot write colour prediction {path}")


def _samples(dataset) -> Iterator[dict]:
    """The dataset's samples in order, decoding the next one in a thread while the current one is scored."""
    n = len(dataset)
    if n == 0:
        return
    with ThreadPoolExecutor(max_workers=1) as pool:
        pending = pool.submit(dataset.__getitem__, 0)
        for i in range(n):
            sample = pending.result()
            if i + 1 < n:
                pending = pool.submit(dataset.__getitem__, i + 1)
            yield sample


def evaluate(predictor, dataset, benchmark: str, protocol=DEFAULT_PROTOCOL, save_predictions=None,
             save_colour=None, progress: Callable[..., Iterable] | None = None, device=None,
             precision: str = "fp32") -> EvalResult:
    """Score `predictor` (a model, a `PredictionFolder` or a folder path) on every sample of `dataset`.

    benchmark: kitti12 | kitti15 | middlebury | eth3d. protocol: a name or `Protocol`. save_predictions: folder
    for `<name>.pfm`; save_colour: folder for colour-mapped `<name>.png`. progress: a wrapper called as
    `progress(iterable, total=n, desc=...)` (e.g. `orchestrator.cli.common.progress`). device: where a model runs
    (default: where its weights are); precision: fp32 | bf16 | fp16 (autocast, meant for CUDA).
    """
    proto = get_protocol(protocol)
    if benchmark not in BENCHMARKS:
        raise EvaluationError(f"unknown benchmark {benchmark!r}; known benchmarks: {', '.join(BENCHMARKS)}")
    if precision not in ("fp32", "bf16", "fp16"):
        raise EvaluationError(f"unknown precision {precision!r}; choose fp32, bf16 or fp16")
    rule: BenchmarkRule = proto.rule(benchmark)
    if isinstance(predictor, (str, os.PathLike)):
        predictor = PredictionFolder(predictor)
    save_dir = Path(save_predictions) if save_predictions is not None else None
    colour_dir = Path(save_colour) if save_colour is not None else None
    if save_dir is not None and colour_dir is not None and save_dir.resolve() == colour_dir.resolve():
        raise EvaluationError(f"colour images and predictions would share {save_dir}: the colour <name>.png files "
                              f"would read back as 16-bit predictions; give save_colour another folder")

    if getattr(dataset, "transform", None) is not None and hasattr(dataset, "with_transform"):
        dataset = dataset.with_transform(None)  # benchmarks are scored on the decoded samples, never augmented
    model = None if isinstance(predictor, PredictionFolder) else predictor
    was_training = bool(getattr(model, "training", False))
    if model is not None:
        if not callable(model):
            raise EvaluationError(f"predictor {type(model).__name__} is neither a model nor a PredictionFolder")
        if isinstance(model, torch.nn.Module):
            if device is not None:
                model.to(device)
            model.eval()
            device = torch.device(device) if device is not None else _model_device(model)
        else:
            device = torch.device(device or "cpu")

    # a model's inference overlaps the next sample's decoding; scoring files alone is too quick to gain from it
    samples: Iterable = _samples(dataset) if model is not None else (dataset[i] for i in range(len(dataset)))
    if progress is not None:
        samples = progress(samples, total=len(dataset), desc=f"evaluate {benchmark} ({proto.name})")
    results: list[ImageResult] = []
    counts: list[ErrorCounts] = []
    try:
        for sample in samples:
            name, gt = sample["name"], sample["disp"]
            if model is None:
                disp = predictor.read(name, gt.shape)
            else:
                disp = predict(model, sample["left"], sample["right"], rule.padding, device, precision, name)
            scored = sample[rule.mask]
            c = error_counts(disp, gt, scored, rule.min_disp, rule.max_disp)
            counts.append(c)
            results.append(ImageResult.from_counts(name, c))
            if save_dir is not None:
                write_pfm(save_dir / f"{name}.pfm", disp)
            if colour_dir is not None:
                _write_colour(colour_dir, name, disp, gt, scored & (gt > 0))
    finally:
        if model is not None and was_training:
            model.train()

    if not results:
        raise EvaluationError(f"dataset {getattr(dataset, 'name', '?')!r} has no samples to evaluate")
    agg = aggregate(counts, rule.aggregation)
    if agg.empty_images == len(results):
        raise EvaluationError(f"dataset {getattr(dataset, 'name', '?')!r}: no image has a pixel scored by protocol "
                              f"{proto.name!r} on {benchmark} ({rule.describe()}); wrong dataset or benchmark?")
    empty = tuple(r.name for r in results if r.valid_pixels == 0)
    return EvalResult(benchmark, proto.name, rule.metric, agg.metrics[rule.metric], agg.metrics, results, empty)
