"""Dynamic Replica: official annotation layout, or the pre-converted disparity-PNG variant.

Official (`params.variant = "annotations"`, chosen when a `frame_annotations_<split>.jgz` exists): gzip JSON
frame annotations give each frame's image, depth (float16 bits in a uint16 PNG) and camera (pytorch3d
R, T and NDC focal length); disparity = fx (px) × baseline / depth, the baseline being the distance between
the left and right camera centres of that frame; depth < 1e-5 is invalid.
Pre-converted (`variant = "png100"`): `<seq>_left/images/*.png`, the right view in `<seq>_right/images/`,
disparity `<seq>_left/disparities/<image stem>.png` as uint16 / 100 (OpenStereo's encoding), 0 invalid.
`params.split` picks the split (default "train").
"""
from __future__ import annotations

import gzip
import json
from pathlib import Path

import numpy as np

from stereo.datasets import register_family
from stereo.datasets.base import DatasetOptions, SampleFiles
from stereo.datasets.families.common import GroundTruth, NativeFamily, depth_to_disparity, find
from stereo.datasets.families.decoders import DECODERS
from stereo.errors import DatasetError, FormatError
from stereo.io import read_float16_png

MIN_DEPTH = 1e-5


def _annotation_file(root: Path, split: str) -> Path | None:
    name = f"frame_annotations_{split}.jgz"
    for candidate in (root / name, root / split / name):
        if candidate.is_file():
            return candidate
    return None


def load_annotations(path: Path) -> list[dict]:
    try:
        with gzip.open(path, "rt", encoding="utf8") as fh:
            frames = json.load(fh)
    except (OSError, EOFError, ValueError) as exc:
        raise FormatError(path, f"not a gzip JSON annotation file ({exc})") from None
    if not isinstance(frames, list):
        raise FormatError(path, "expected a JSON list of frame annotations")
    return frames


def focal_px(viewpoint: dict, height: int, width: int) -> float:
    """fx in pixels from the annotation's NDC focal length (pytorch3d conventions)."""
    fmt = viewpoint.get("intrinsics_format", "ndc_isotropic").lower()
    if fmt == "ndc_isotropic":
        rescale = min(height, width) / 2.0
    elif fmt == "ndc_norm_image_bounds":
        rescale = width / 2.0
    else:
        raise ValueError(f"unknown intrinsics_format {fmt!r}")
    return float(np.atleast_1d(viewpoint["focal_length"])[0]) * rescale


def camera_centre(viewpoint: dict) -> np.ndarray:
    """World position of a pytorch3d camera (X_view = X_world @ R + T, so C = -T @ R^T)."""
    R = np.asarray(viewpoint["R"], np.float64)
    T = np.asarray(viewpoint["T"], np.float64)
    return -T @ R.T


def _pairs(frames: list[dict], path: Path):
    by_key: dict[tuple[str, int], dict[str, dict]] = {}
    for frame in frames:
        try:
            key = (frame["sequence_name"], int(frame["frame_number"]))
            by_key.setdefault(key, {})[frame["camera_name"]] = frame
        except (KeyError, TypeError, ValueError) as exc:
            raise FormatError(path, f"frame annotation without sequence_name/frame_number/camera_name ({exc!r})") from None
    for key in sorted(by_key):
        cams = by_key[key]
        if "left" not in cams or "right" not in cams:
            raise FormatError(path, f"sequence {key[0]} frame {key[1]} lacks its {'left' if 'left' not in cams else 'right'} camera")
        yield key, cams["left"], cams["right"]


@register_family
class DynamicReplica(NativeFamily):
    id = "dynamicreplica"
    description = ("Dynamic Replica (frame_annotations_<split>.jgz: disp = fx*baseline/depth, float16 depth PNG; "
                   "or params variant=png100: disparities/*.png / 100)")

    def variant(self, root: Path, options: DatasetOptions) -> str:
        variant = options.params.get("variant")
        if variant is None:
            variant = "annotations" if _annotation_file(root, options.params.get("split", "train")) else "png100"
        if variant not in ("annotations", "png100"):
            raise DatasetError(self.id, f"params.variant must be annotations or png100, got {variant!r}")
        return variant

    def find_samples(self, root: Path, options: DatasetOptions):
        split = options.params.get("split", "train")
        base = root / split if (root / split).is_dir() else root
        if self.variant(root, options) == "png100":
            yield from self._find_png100(base)
            return
        path = _annotation_file(root, split)
        if path is None:
            raise DatasetError(self.id, f"no frame_annotations_{split}.jgz under {root} or {root / split}")
        for (sequence, number), left, right in _pairs(load_annotations(path), path):
            try:
                height, width = left["image"]["size"]
                fx = focal_px(left["viewpoint"], int(height), int(width))
                baseline = float(np.linalg.norm(camera_centre(left["viewpoint"]) - camera_centre(right["viewpoint"])))
                files = (base / left["image"]["path"], base / right["image"]["path"], base / left["depth"]["path"])
            except (KeyError, TypeError, ValueError) as exc:
                raise FormatError(path, f"sequence {sequence} frame {number}: incomplete annotation ({exc!r})") from None
            yield SampleFiles(name=f"{sequence}/{number:06d}", left=files[0], right=files[1], disp=files[2],
                              extra={"variant": "annotations", "fx_baseline": fx * baseline})

    @staticmethod
    def _find_png100(base: Path):
        for left in find(base, "*_left/images/*.png"):
            seq = left.parents[1].name[: -len("_left")]
            right_dir = base / f"{seq}_right" / "images"
            yield SampleFiles(name=f"{seq}/{left.stem}", left=left,
                              right=right_dir / left.name.replace(f"{seq}_left", f"{seq}_right"),
                              disp=left.parents[1] / "disparities" / f"{left.stem}.png", extra={"variant": "png100"})

    def ground_truth(self, files: SampleFiles, options: DatasetOptions) -> GroundTruth:
        if files.extra["variant"] == "png100":
            disp, valid = DECODERS["png16"](files.disp, 100.0)
        else:
            disp, valid = depth_to_disparity(read_float16_png(files.disp), files.extra["fx_baseline"], min_depth=MIN_DEPTH)
        return disp, valid, valid
