"""Middlebury: MiddEval3 (training Q/H/F, 15 scenes, mask0nocc) and the 2014 full-size scenes (PFM, inf = no GT)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from stereo.datasets import register_family
from stereo.datasets.base import DatasetOptions, SampleFiles
from stereo.datasets.families.common import GroundTruth, NativeFamily, nocc_from_mask, optional, sub_root
from stereo.errors import DatasetError
from stereo.io import read_pfm

MIDDEVAL3_SCENES = ("Adirondack", "ArtL", "Jadeplant", "Motorcycle", "MotorcycleE", "Piano", "PianoL", "Pipes",
                    "Playroom", "Playtable", "PlaytableP", "Recycle", "Shelves", "Teddy", "Vintage")


def pfm_with_mask(files: SampleFiles, max_disp: float | None = None) -> GroundTruth:
    """PFM GT (GT exists where finite) with an optional `mask0nocc.png` (255 = non-occluded)."""
    disp = read_pfm(files.disp)
    valid = np.isfinite(disp)
    if max_disp is not None:
        valid &= np.abs(np.where(valid, disp, 0)) < max_disp
    return disp, valid, nocc_from_mask(files.extra.get("mask"), valid)


def scene_files(folder: Path, name: str, right: str = "im1.png", gt: Path | None = None) -> SampleFiles:
    gt = gt or folder
    mask = optional(gt / "mask0nocc.png")
    return SampleFiles(name=name, left=folder / "im0.png", right=folder / right,
                       disp=gt / ("disp0GT.pfm" if (gt / "disp0GT.pfm").exists() or not (gt / "disp0.pfm").exists()
                                  else "disp0.pfm"),
                       extra={"mask": mask} if mask else {})


@register_family
class MiddEval3(NativeFamily):
    id = "middlebury"
    trains_with_occlusion = True   # upstream passes its occlusion mask to the loss
    nocc_mask = "mask0nocc.png"
    description = "Middlebury MiddEval3 training{Q,H,F} (--resolution; disp0GT.pfm, mask0nocc 255 = non-occluded), 15 scenes"

    def find_samples(self, root: Path, options: DatasetOptions):
        if options.resolution not in ("Q", "H", "F"):
            raise DatasetError(self.id, f"resolution must be Q, H or F, got {options.resolution!r}")
        base = sub_root(root, "MiddEval3") / f"training{options.resolution}"
        for folder in sorted(p for p in base.glob("*") if (p / "im0.png").is_file()):
            yield scene_files(folder, folder.name)

    def ground_truth(self, files, options) -> GroundTruth:
        return pfm_with_mask(files)

    def expected_names(self, options):
        return list(MIDDEVAL3_SCENES)


@register_family
class Middlebury2014(NativeFamily):
    id = "middlebury2014"
    description = ("Middlebury 2014 full-size scenes <Scene>-{perfect,imperfect}/ (disp0.pfm, inf = no GT; "
                   "params right=im1|im1E|im1L)")

    def find_samples(self, root: Path, options: DatasetOptions):
        right = f"{options.params.get('right', 'im1')}.png"
        for folder in sorted(p for p in root.glob("*-*perfect") if (p / "im0.png").is_file()):
            yield scene_files(folder, folder.name, right=right)

    def ground_truth(self, files, options) -> GroundTruth:
        return pfm_with_mask(files, max_disp=1e3)  # RAFT-Stereo's guard: no true 2014 disparity reaches 1000 px
