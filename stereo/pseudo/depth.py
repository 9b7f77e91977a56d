"""Monocular depth sources: precomputed depth files matched to images by name, or a local transformers model.

A depth source is a callable `source(name, image) -> H×W float32` (name = the image's relative stem, image =
its H×W×3 uint8 pixels) with a `precomputed` flag: precomputed maps belong to the image as stored and are
resized with it; a model is run on the image after resizing. Whether the values are inverse depth (Depth Anything, MiDaS: larger =
nearer) or metric depth (larger = farther) is declared by the caller (`depth_kind`), not guessed.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from stereo.errors import FormatError, StereoError
from stereo.io import read_npy, read_pfm, read_png16

DEPTH_SUFFIXES = (".npy", ".png", ".pfm")
# Stereo Anything stored Depth Anything V2 output as a 16-bit PNG holding depth × 100
DEFAULT_PNG_SCALE = 100.0


def read_depth(path, png_scale: float = DEFAULT_PNG_SCALE) -> np.ndarray:
    """H×W float32 depth from a .npy array, a 16-bit PNG holding depth × `png_scale`, or a PFM."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".npy":
        depth = read_npy(path)
    elif suffix == ".png":
        depth = read_png16(path).astype(np.float32)
        depth /= np.float32(png_scale)
    elif suffix == ".pfm":
        depth = read_pfm(path)
    else:
        raise FormatError(path, f"unknown depth file type (expected one of {', '.join(DEPTH_SUFFIXES)})")
    if depth.ndim != 2:
        raise FormatError(path, f"depth must be a single-channel H×W map, got shape {depth.shape}")
    return depth


class FolderDepth:
    """Precomputed depth under `depth_dir`, one file per image with the same relative stem
    (`images/a/b.jpg` ↔ `depth/a/b.npy|.png|.pfm`); a missing file or a size mismatch is a FormatError."""

    precomputed = True  # maps belong to the images as stored (resized with them)

    def __init__(self, depth_dir, png_scale: float = DEFAULT_PNG_SCALE):
        self.depth_dir = Path(depth_dir)
        self.png_scale = float(png_scale)
        if not self.depth_dir.is_dir():
            raise FormatError(self.depth_dir, "depth folder does not exist")

    def path_for(self, name: str) -> Path:
        base = self.depth_dir / name
        for suffix in DEPTH_SUFFIXES:
            candidate = base.with_name(base.name + suffix)
            if candidate.is_file():
                return candidate
        raise FormatError(base.with_name(base.name + ".npy|.png|.pfm"),
                          f"no depth map for image {name!r} in {self.depth_dir}")

    def __call__(self, name: str, image: np.ndarray) -> np.ndarray:
        path = self.path_for(name)
        depth = read_depth(path, self.png_scale)
        if depth.shape != image.shape[:2]:
            raise FormatError(path, f"depth map is {depth.shape[1]}x{depth.shape[0]}, "
                                    f"image {name!r} is {image.shape[1]}x{image.shape[0]}")
        return depth


class TransformersDepth:
    """A Hugging Face `transformers` depth-estimation model (Depth Anything, DPT, ...) from a local folder.

    Loads with `local_files_only=True` (never downloads). Output is the model's `predicted_depth` resized
    (bicubic) to the image size: relative inverse depth for Depth Anything / DPT / MiDaS. Runs on CUDA with
    fp16 autocast when available, else on CPU in fp32. The import is lazy: transformers is an optional extra.
    """

    precomputed = False  # runs on the image at its output size

    def __init__(self, model_dir, device: str | None = None):
        self.model_dir = Path(model_dir)
        if not self.model_dir.is_dir():
            raise FormatError(self.model_dir, "depth model folder does not exist")
        try:
            import torch
            from transformers import AutoImageProcessor, AutoModelForDepthEstimation
        except ImportError:
            raise StereoError("a transformers depth model needs the `transformers` package: "
                              "pip install transformers (or the project's [hf] extra)") from None
        self._torch = torch
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        try:
            self.processor = AutoImageProcessor.from_pretrained(self.model_dir, local_files_only=True)
            self.model = AutoModelForDepthEstimation.from_pretrained(self.model_dir, local_files_only=True)
        except (OSError, ValueError) as exc:
            raise FormatError(self.model_dir, f"not a loadable transformers depth-estimation model ({exc})") from None
        self.model.to(self.device).eval()

    def __call__(self, name: str, image: np.ndarray) -> np.ndarray:
        torch = self._torch
        inputs = self.processor(images=image, return_tensors="pt")
        pixel_values = inputs["pixel_values"].to(self.device)
        with torch.inference_mode(), torch.autocast(self.device.type, dtype=torch.float16,
                                                    enabled=self.device.type == "cuda"):
            predicted = self.model(pixel_values=pixel_values).predicted_depth
        predicted = predicted.float()
        if predicted.ndim == 3:
            predicted = predicted[:, None]
        resized = torch.nn.functional.interpolate(predicted, size=image.shape[:2], mode="bicubic",
                                                  align_corners=False)
        return resized[0, 0].cpu().numpy().astype(np.float32)
