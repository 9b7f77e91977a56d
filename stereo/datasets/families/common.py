"""What every native-layout family shares: file finding, split files, the decode skeleton, invalid masks.

A family built on `NativeFamily` only says where its files are (`find_samples`) and how its ground truth
becomes (disp, valid, nocc) (`ground_truth`); reading the images, checking sizes, naming the file at fault,
zeroing invalid disparities and restricting to a split file happen here once.
"""
from __future__ import annotations

import os
from abc import abstractmethod
from pathlib import Path
from typing import Iterable

import cv2
import numpy as np

from stereo.datasets.base import DatasetOptions, Family, Sample, SampleFiles
from stereo.errors import DatasetError, FormatError
from stereo.io import read_gray, read_image

GroundTruth = tuple[np.ndarray, np.ndarray, np.ndarray]  # disp float32, valid bool, nocc bool


def sub_root(root: Path, *names: str) -> Path:
    """`root/name` for the first name that exists, else root itself (users point at either level)."""
    for name in names:
        if (root / name).is_dir():
            return root / name
    return root


def find(root: Path, pattern: str) -> list[Path]:
    """Files matching a recursive glob pattern under root, sorted."""
    return sorted(p for p in root.glob(pattern) if p.is_file())


def rel_stem(path: Path, root: Path) -> str:
    """Path relative to root, POSIX separators, without suffix: a stable sample name."""
    return Path(os.path.relpath(path, root)).with_suffix("").as_posix()


def valid_positive(disp: np.ndarray, max_disp: float | None = None) -> np.ndarray:
    """GT exists where disparity is finite and > 0 (and below max_disp when the dataset caps it)."""
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(disp) & (disp > 0)
        if max_disp is not None:
            valid &= disp < max_disp
    return valid


def depth_to_disparity(depth: np.ndarray, numerator: float, invalid: np.ndarray | None = None,
                       min_depth: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """disparity = numerator / depth (numerator = focal px × baseline, in depth's unit); invalid where the
    depth is non-finite, ≤ min_depth, or flagged by the dataset's own marker."""
    depth = depth.astype(np.float32, copy=False)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(depth) & (depth > min_depth)
    if invalid is not None:
        valid &= ~invalid
    disp = np.zeros(depth.shape, np.float32)
    np.divide(np.float32(numerator), depth, out=disp, where=valid)
    return disp, valid & np.isfinite(disp)


def nocc_from_mask(path: Path | None, valid: np.ndarray, nocc_value: int = 255) -> np.ndarray:
    """Middlebury/ETH3D `mask0nocc.png` (255 = non-occluded): nocc = valid & mask == 255; no mask: = valid."""
    if path is None:
        return valid.copy()
    mask = read_gray(path)
    if mask.shape != valid.shape:
        raise FormatError(path, f"mask is {mask.shape[1]}x{mask.shape[0]}, ground truth is "
                                f"{valid.shape[1]}x{valid.shape[0]}")
    return valid & (mask == nocc_value)


def check_pass(options: DatasetOptions, dataset: str) -> str:
    """The render pass (sceneflow, sintel): "clean" or "final"."""
    if options.pass_ not in ("clean", "final"):
        raise DatasetError(dataset, f"pass must be clean or final, got {options.pass_!r}")
    return options.pass_


def optional(path: Path) -> Path | None:
    return path if path.is_file() else None


def make_sample(left: np.ndarray, right: np.ndarray, disp: np.ndarray, valid: np.ndarray,
                nocc: np.ndarray, name: str) -> Sample:
    """The contract: float32 disparity that is 0 wherever GT is invalid; nocc ⊆ valid."""
    valid = np.ascontiguousarray(valid, dtype=bool)
    # A new array: disp where valid, 0 elsewhere (OpenCV's masked copy: a seventh of np.copyto's time).
    disp = cv2.copyTo(np.ascontiguousarray(disp, dtype=np.float32), valid.view(np.uint8),
                      np.zeros(valid.shape, np.float32))
    nocc = valid.copy() if nocc is valid else np.ascontiguousarray(nocc, dtype=bool) & valid
    return {"left": left, "right": right, "disp": disp, "valid": valid, "nocc": nocc, "name": name}


def _size(arr: np.ndarray) -> str:
    return f"{arr.shape[1]}x{arr.shape[0]}"


def read_split(path: Path, dataset: str) -> list[str]:
    """Entries of a split file: the first token of each non-empty, non-comment line."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(dataset, f"split file {path} does not exist")
    entries = []
    for line in path.read_text().splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            entries.append(line.split()[0])
    if not entries:
        raise DatasetError(dataset, f"split file {path} lists no samples")
    return entries


def restrict_to_split(files: list[SampleFiles], root: Path, split: Path | None, dataset: str) -> list[SampleFiles]:
    """Keep the samples a split file names, by sample name or by left-image path relative to root.

    An entry that matches nothing is an error (a typo must not silently shrink a training set).
    """
    if split is None:
        return files
    index: dict[str, SampleFiles] = {}
    for f in files:
        index[f.name] = f
        rel = Path(os.path.relpath(f.left, root)).as_posix()
        index[rel] = f
        index[str(f.left)] = f
    entries = read_split(split, dataset)
    missing = [e for e in entries if e not in index]
    if missing:
        shown = ", ".join(missing[:5]) + (f" and {len(missing) - 5} more" if len(missing) > 5 else "")
        raise DatasetError(dataset, f"split file {split}: {len(missing)} entries not found under {root}: {shown}")
    chosen, seen = [], set()
    for e in entries:
        f = index[e]
        if f.name not in seen:
            seen.add(f.name)
            chosen.append(f)
    return chosen


class NativeFamily(Family):
    """A family read from its native layout: subclasses give `find_samples` and `ground_truth`."""

    @abstractmethod
    def find_samples(self, root: Path, options: DatasetOptions) -> Iterable[SampleFiles]:
        """Every sample of the native layout under root (any order)."""

    @abstractmethod
    def ground_truth(self, files: SampleFiles, options: DatasetOptions) -> GroundTruth:
        """(disp, valid, nocc) at the left image's resolution, raw invalid markers resolved."""

    def discover(self, root: Path, options: DatasetOptions) -> list[SampleFiles]:
        files = sorted(self.find_samples(Path(root), options), key=lambda f: f.name)
        names = [f.name for f in files]
        if len(set(names)) != len(names):
            dup = sorted({n for n in names if names.count(n) > 1})[:3]
            raise DatasetError(self.id, f"duplicate sample names under {root}: {', '.join(dup)}")
        return restrict_to_split(files, Path(root), options.split, self.id)

    def decode(self, files: SampleFiles, options: DatasetOptions) -> Sample:
        try:
            left = read_image(files.left)
            right = read_image(files.right)
            if right.shape != left.shape:
                raise FormatError(files.right, f"right image is {_size(right)}, left image is {_size(left)}")
            if files.disp is None:
                empty = np.zeros(left.shape[:2], bool)
                return make_sample(left, right, np.zeros(left.shape[:2], np.float32), empty, empty, files.name)
            disp, valid, nocc = self.ground_truth(files, options)
            if disp.shape != left.shape[:2]:
                raise FormatError(files.disp, f"ground truth is {_size(disp)} but the left image "
                                              f"{files.left.name} is {_size(left)}")
            return make_sample(left, right, disp, valid, nocc, files.name)
        except FormatError as exc:
            detail = str(exc)[len(exc.path) + 2:]
            raise FormatError(exc.path, f"{detail} (format {self.id!r}, sample {files.name!r})") from None
