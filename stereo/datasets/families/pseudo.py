"""`pseudo`: pseudo-stereo pairs synthesised from monocular images by `orchestrate synth` (stereo.pseudo).

Layout (stereo.pseudo.layout): left/<name>.png, right/<name>.png, disparity/<name>.pfm (left view, px),
holes/<name>.png, manifest.json. A sample needs its left, right and disparity files; when manifest.json lists
images, only those count (an interrupted synthesis exposes exactly its finished images).
GT: valid = disp > 0 (inverse depth 0, i.e. sky, gives disparity 0 and no GT); nocc = valid.
Hole pixels are right-view pixels no left pixel reached: they do not touch the left-view GT (every left pixel
with disp > 0 keeps its label), and the right image holds whatever the chosen fill put there (black for `none`).
holes/ is kept for inspection and fill ablations and is not part of the sample.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from stereo.datasets import register_family
from stereo.datasets.base import DatasetOptions, Family, Sample, SampleFiles
from stereo.errors import FormatError
from stereo.io import read_image, read_pfm
from stereo.pseudo import layout


def _listed_names(root: Path) -> set[str] | None:
    path = root / layout.MANIFEST
    if not path.is_file():
        return None
    try:
        images = json.loads(path.read_text()).get("images")
    except (OSError, ValueError) as exc:
        raise FormatError(path, f"unreadable manifest ({exc})") from None
    return set(images) if isinstance(images, dict) else None


def _split_names(split: Path | None) -> set[str] | None:
    if split is None:
        return None
    try:
        lines = Path(split).read_text().splitlines()
    except OSError as exc:
        raise FormatError(split, f"cannot read split file ({exc})") from None
    return {line.strip().removesuffix(".png") for line in lines if line.strip() and not line.startswith("#")}


@register_family
class PseudoFamily(Family):
    id = "pseudo"
    description = "pseudo-stereo from monocular images (orchestrate synth): left/, right/, disparity/*.pfm, holes/"

    def discover(self, root: Path, options: DatasetOptions) -> list[SampleFiles]:
        left_dir = root / layout.LEFT
        if not left_dir.is_dir():
            return []
        listed = _listed_names(root)
        wanted = _split_names(options.split)
        out = []
        for left in sorted(left_dir.rglob("*.png")):
            if layout.is_temporary(left):
                continue
            name = left.relative_to(left_dir).with_suffix("").as_posix()
            if (listed is not None and name not in listed) or (wanted is not None and name not in wanted):
                continue
            paths = layout.sample_paths(root, name)
            if not (paths[layout.RIGHT].is_file() and paths[layout.DISPARITY].is_file()):
                continue
            out.append(SampleFiles(name=name, left=left, right=paths[layout.RIGHT], disp=paths[layout.DISPARITY],
                                   extra={"holes": paths[layout.HOLES]} if paths[layout.HOLES].is_file() else {}))
        return sorted(out, key=lambda f: f.name)

    def decode(self, files: SampleFiles, options: DatasetOptions) -> Sample:
        left = read_image(files.left)
        right = read_image(files.right)
        disp = read_pfm(files.disp)
        if disp.ndim != 2:
            raise FormatError(files.disp, f"expected a single-channel disparity PFM, got shape {disp.shape}")
        valid = np.isfinite(disp) & (disp > 0)
        disp = np.where(valid, disp, np.float32(0)).astype(np.float32, copy=False)
        return Sample(left=left, right=right, disp=disp, valid=valid, nocc=valid.copy(), name=files.name)
