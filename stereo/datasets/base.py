"""The sample contract, the family interface and the one loader class every dataset shares.

A dataset *family* is a discovery rule (which files under a root form one sample) plus a decoder (how those
files become a sample). `StereoDataset` is the only loader: it holds a family, a root and a list of
`SampleFiles`, decodes on demand and applies an optional transform with a per-item random generator.
"""
from __future__ import annotations

import hashlib
import os
from abc import ABC, abstractmethod
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence, TypedDict

import numpy as np

from stereo.datasets.filehash import canonical_mode, hash_cache
from stereo.errors import DatasetError, FormatError


class Sample(TypedDict, total=False):
    """One stereo sample. Required keys: left, right, disp, valid, nocc, name.

    left, right: H×W×3 uint8 RGB. disp: H×W float32 disparity of the left view in pixels (0 where invalid).
    valid: H×W bool, GT exists. nocc: H×W bool, GT exists and is not occluded (== valid without an occlusion
    mask). name: str, unique within the dataset (KITTI frame id, Middlebury/ETH3D scene, relative stem...).
    Optional: "source" (dataset name inside a mix), "index" (position in the dataset), "occlusion" (True: `nocc`
    marks occlusion a training loss may use, `Family.trains_with_occlusion`).
    """

    left: np.ndarray
    right: np.ndarray
    disp: np.ndarray
    valid: np.ndarray
    nocc: np.ndarray
    name: str
    source: str
    index: int
    occlusion: bool


REQUIRED_KEYS = ("left", "right", "disp", "valid", "nocc", "name")


@dataclass(frozen=True)
class SampleFiles:
    """The files that make up one sample, found by a family's discovery rule.

    `disp` may be None for image-only samples (test splits). `extra` carries family-specific paths or values
    (occlusion mask, non-occluded mask, camera file, focal length, baseline...).
    """

    name: str
    left: Path
    right: Path
    disp: Path | None = None
    extra: Mapping[str, Any] = field(default_factory=dict)

    def paths(self) -> list[Path]:
        """Every file the sample reads (for fingerprints and existence checks)."""
        out = [self.left, self.right] + ([self.disp] if self.disp is not None else [])
        out += [v for v in self.extra.values() if isinstance(v, Path)]
        return out


@dataclass(frozen=True)
class DatasetOptions:
    """Options a family may honour. Unused options are ignored by families that do not need them.

    pass_: "clean" | "final" (sceneflow, sintel). resolution: "Q" | "H" | "F" (middlebury).
    split: optional text file restricting discovery (one sample per line: a name, or paths relative to root).
    subset: accept an incomplete benchmark. decoder / scale: for the `list` format. params: any other
    family-specific value (e.g. sceneflow subsets, eth3d gt folder), plain data only.
    """

    pass_: str = "clean"
    resolution: str = "H"
    split: Path | None = None
    subset: bool = False
    decoder: str | None = None
    scale: float | None = None
    params: Mapping[str, Any] = field(default_factory=dict)

    def with_(self, **changes) -> "DatasetOptions":
        return replace(self, **changes)


class Family(ABC):
    """A dataset family: subclass, set `id` and `description`, implement `discover` and `decode`.

    Benchmarks also set `expected_names` (the names a complete benchmark has) so that `StereoDataset` can
    check completeness. Families are stateless singletons registered with `register_family`.
    """

    id: str = ""
    description: str = ""
    #: the per-sample file marking non-occluded pixels (SampleFiles.extra["mask"]), for families that have one
    nocc_mask: str | None = None
    #: whether training losses that take occlusion (NMRF's) get this family's `valid & ~nocc` as the occluded
    #: pixels: True where upstream OpenStereo's data pipeline passes the dataset's occlusion mask (docs/RECIPE.md)
    trains_with_occlusion: bool = False

    @abstractmethod
    def discover(self, root: Path, options: DatasetOptions) -> list[SampleFiles]:
        """The samples under `root`, sorted by name (an optional options.split restricts them)."""

    @abstractmethod
    def decode(self, files: SampleFiles, options: DatasetOptions) -> Sample:
        """Read one sample's files into the sample contract (resolving the format's invalid markers)."""

    def expected_names(self, options: DatasetOptions) -> Sequence[str] | None:
        """Names of a complete benchmark, or None for training sets (no completeness check)."""
        return None


Transform = Callable[[Sample, np.random.Generator], Sample]


def check_sample(sample: Sample, where: str) -> Sample:
    """Enforce the sample contract (shapes, dtypes, keys); a decoder bug or a bad file shows up here."""
    missing = [k for k in REQUIRED_KEYS if k not in sample]
    if missing:
        raise FormatError(where, f"decoder returned no {', '.join(missing)}")
    left, right, disp = sample["left"], sample["right"], sample["disp"]
    if left.ndim != 3 or left.shape[2] != 3 or left.dtype != np.uint8:
        raise FormatError(where, f"left image must be H×W×3 uint8, got {left.shape} {left.dtype}")
    if right.shape != left.shape or right.dtype != np.uint8:
        raise FormatError(where, f"right image {right.shape} does not match left {left.shape}")
    hw = left.shape[:2]
    for key, dtype in (("disp", np.float32), ("valid", np.bool_), ("nocc", np.bool_)):
        arr = sample[key]
        if arr.shape != hw:
            raise FormatError(where, f"{key} has size {arr.shape[1]}x{arr.shape[0]}, images are {hw[1]}x{hw[0]}")
        if arr.dtype != dtype:
            raise FormatError(where, f"{key} must be {np.dtype(dtype).name}, got {arr.dtype}")
    return sample


FINGERPRINT_MODES = ("sample", "full", "content", "stat")   # stat: the default's old name (= sample)


def file_sha256(path) -> str:
    """The sha256 of a file's bytes (hex), read in 1 MiB chunks."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


class StereoDataset:
    """The one loader: a family's sample-file list, decoded on demand (a `torch.utils.data.Dataset`).

    `ds[i]` decodes sample i; `ds[(i, seed)]` also applies the transform with `np.random.default_rng(seed)`, so
    augmentation depends only on the seed the sampler derives from (run seed, iteration, sample index), not on
    worker count or process state. With a transform and a plain int key, the seed is (dataset seed, i).
    """

    def __init__(self, family: Family, root: Path, files: Sequence[SampleFiles], options: DatasetOptions,
                 name: str | None = None, transform: Transform | None = None, seed: int = 0):
        self.family = family
        self.root = Path(root)
        self.files = list(files)
        self.options = options
        self.name = name or family.id
        self.transform = transform
        self.seed = seed

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, key) -> Sample:
        index, seed = key if isinstance(key, tuple) else (key, None)
        files = self.files[index]
        try:
            sample = self.family.decode(files, self.options)
        except FormatError as exc:
            if self.name == self.family.id or f"dataset {self.name!r}" in exc.detail:
                raise
            raise FormatError(exc.path, f"{exc.detail} (dataset {self.name!r}, sample {files.name!r})") from exc
        except (OSError, ValueError) as exc:
            raise FormatError(files.left.parent, f"dataset {self.name!r}, sample {files.name!r}: {exc}") from exc
        sample = check_sample(sample, f"dataset {self.name!r}, sample {files.name!r}")
        sample["source"] = self.name
        sample["index"] = index
        if self.family.trains_with_occlusion:
            sample["occlusion"] = True
        if self.transform is not None:
            if seed is None:
                seed = int.from_bytes(hashlib.blake2b(f"{self.seed}:{index}".encode(), digest_size=8).digest(), "little")
            sample = self.transform(sample, np.random.default_rng(seed))
        return sample

    def epoch_order(self, seed: int, epoch: int) -> np.ndarray:
        """The order in which a trainer visits the samples in one epoch: a permutation fixed by (seed, epoch)."""
        return np.random.default_rng([seed, epoch]).permutation(len(self.files))

    def with_transform(self, transform: Transform | None, seed: int = 0) -> "StereoDataset":
        """A view of the same files with another transform (no rediscovery)."""
        return StereoDataset(self.family, self.root, self.files, self.options, self.name, transform, seed)

    def missing_nocc_masks(self) -> list[str]:
        """Names of the samples whose non-occlusion mask (`family.nocc_mask`) is missing: their `nocc` would
        silently equal `valid` (every GT pixel scored)."""
        if not self.family.nocc_mask:
            return []
        return [f.name for f in self.files if not f.extra.get("mask")]

    def fingerprint(self, mode: str = "sample") -> str:
        """Hash of the dataset's content: every file's path relative to root, size and content hash
        (`stereo.datasets.filehash`: `sample` by default, `full` or `content` for every byte). Modification times
        and inodes only tell the per-machine hash cache that a file is unchanged: copying or moving the data
        (new mtimes, another root, another machine) keeps the fingerprint; an edit changes it.

        Used in the orchestrator's content keys."""
        if mode not in FINGERPRINT_MODES:
            raise DatasetError(self.name, f"unknown fingerprint mode {mode!r}; known: {', '.join(FINGERPRINT_MODES)}")
        mode = canonical_mode(mode)
        listed: list[tuple[str, list[tuple[str, Path, os.stat_result | None]]]] = []
        present: list[tuple[Path, os.stat_result]] = []
        for files in self.files:
            entries = []
            for path in files.paths():
                try:
                    rel = os.path.relpath(path, self.root)
                except ValueError:   # another drive (Windows)
                    rel = str(path)
                try:
                    st = os.stat(path)
                except OSError:
                    st = None
                entries.append((rel, path, st))
                if st is not None:
                    present.append((path, st))
            listed.append((files.name, entries))
        hashes = iter(hash_cache().hashes(present, mode))
        h = hashlib.sha256(f"{self.family.id}\0content:{mode}".encode())
        for name, entries in listed:
            h.update(name.encode())
            for rel, path, st in entries:
                h.update((f"\0{rel}\0-1" if st is None else f"\0{rel}\0{st.st_size}\0{next(hashes)}").encode())
        return h.hexdigest()[:16]
