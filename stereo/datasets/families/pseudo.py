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
from typing import Iterable

from stereo.datasets import register_family
from stereo.datasets.base import DatasetOptions, SampleFiles
from stereo.datasets.families.common import GroundTruth, NativeFamily, rel_stem, valid_positive
from stereo.errors import FormatError
from stereo.io import read_pfm
from stereo.pseudo import layout


def _listed_names(root: Path) -> set[str] | None:
    """The finished images a manifest lists (None without a manifest: a layout written by other means)."""
    path = root / layout.MANIFEST
    if not path.is_file():
        return None
    try:
        images = json.loads(path.read_text()).get("images")
    except (OSError, ValueError, AttributeError) as exc:
        raise FormatError(path, f"unreadable manifest ({exc})") from None
    return set(images) if isinstance(images, dict) else None


@register_family
class PseudoFamily(NativeFamily):
    id = "pseudo"
    description = "pseudo-stereo from monocular images (orchestrate synth): left/, right/, disparity/*.pfm, holes/"

    def find_samples(self, root: Path, options: DatasetOptions) -> Iterable[SampleFiles]:
        left_dir = root / layout.LEFT
        if not left_dir.is_dir():
            return
        listed = _listed_names(root)
        for left in left_dir.rglob("*.png"):
            if layout.is_temporary(left):
                continue
            name = rel_stem(left, left_dir)
            if listed is not None and name not in listed:
                continue
            paths = layout.sample_paths(root, name)
            if not (paths[layout.RIGHT].is_file() and paths[layout.DISPARITY].is_file()):
                continue
            holes = paths[layout.HOLES]
            yield SampleFiles(name=name, left=left, right=paths[layout.RIGHT], disp=paths[layout.DISPARITY],
                              extra={"holes": holes} if holes.is_file() else {})

    def ground_truth(self, files: SampleFiles, options: DatasetOptions) -> GroundTruth:
        disp = read_pfm(files.disp)
        if disp.ndim != 2:
            raise FormatError(files.disp, f"expected a single-channel disparity PFM, got shape {disp.shape}")
        valid = valid_positive(disp)
        return disp, valid, valid
