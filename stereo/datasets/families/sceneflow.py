"""SceneFlow (FlyingThings3D, Monkaa, Driving): frames_<pass>pass/.../{left,right}/XXXX.png, GT disparity/.../*.pfm.

Root is the folder holding the three subsets (or one subset itself). params: `subsets` (list, default all
present), `things_split` ("TRAIN" | "TEST", FlyingThings3D only; default both; the paper's pre-training uses
TRAIN only). GT >= 512 px is invalid.
"""
from __future__ import annotations

from pathlib import Path

from stereo.datasets import register_family
from stereo.datasets.base import DatasetOptions, SampleFiles
from stereo.datasets.families.common import GroundTruth, NativeFamily, check_pass, find, valid_positive
from stereo.errors import DatasetError
from stereo.io import read_pfm

SUBSETS = ("FlyingThings3D", "Monkaa", "Driving")
MAX_DISP = 512.0
THINGS_SPLITS = ("TRAIN", "TEST")


@register_family
class SceneFlow(NativeFamily):
    id = "sceneflow"
    description = "SceneFlow FlyingThings3D/Monkaa/Driving (--pass clean|final; PFM disparity, >= 512 invalid)"

    def find_samples(self, root: Path, options: DatasetOptions):
        frames = f"frames_{check_pass(options, self.id)}pass"
        wanted = options.params.get("subsets")
        subsets = [(s, root / s) for s in SUBSETS if (root / s).is_dir() and (not wanted or s in wanted)]
        if not subsets and (root / frames).is_dir():
            subsets = [(root.name, root)]  # root is one subset folder
        split = options.params.get("things_split")
        if split is not None and split not in THINGS_SPLITS:
            raise DatasetError(self.id, f"params.things_split must be one of {', '.join(THINGS_SPLITS)}, "
                                        f"got {split!r}")
        for label, base in subsets:
            pattern = f"{split}/**/left/*.png" if split and label == "FlyingThings3D" else "**/left/*.png"
            for left in find(base / frames, pattern):
                rel = left.relative_to(base / frames)
                yield SampleFiles(
                    name="/".join((label, *rel.parent.parent.parts, left.stem)),
                    left=left, right=base / frames / rel.parent.parent / "right" / left.name,
                    disp=(base / "disparity" / rel).with_suffix(".pfm"))

    def ground_truth(self, files: SampleFiles, options: DatasetOptions) -> GroundTruth:
        disp = read_pfm(files.disp)
        valid = valid_positive(disp, MAX_DISP)
        return disp, valid, valid
