"""KITTI 2012 and 2015 stereo: 16-bit PNG / 256, disp_occ* = all GT (valid), disp_noc* = non-occluded GT."""
from __future__ import annotations

from pathlib import Path

from stereo.datasets import register_family
from stereo.datasets.base import DatasetOptions, SampleFiles
from stereo.datasets.families.common import GroundTruth, NativeFamily, find, optional, sub_root
from stereo.datasets.families.decoders import DECODERS


class _Kitti(NativeFamily):
    left_dir = right_dir = occ_dir = noc_dir = ""
    count = 0

    def find_samples(self, root: Path, options: DatasetOptions):
        base = sub_root(root, "training")
        for left in find(base / self.left_dir, "*_10.png"):
            yield SampleFiles(name=left.stem, left=left, right=base / self.right_dir / left.name,
                              disp=base / self.occ_dir / left.name,
                              extra={"noc": p} if (p := optional(base / self.noc_dir / left.name)) else {})

    def ground_truth(self, files: SampleFiles, options: DatasetOptions) -> GroundTruth:
        disp, valid = DECODERS["kitti"](files.disp)
        nocc = DECODERS["kitti"](files.extra["noc"])[1] & valid if "noc" in files.extra else valid
        return disp, valid, nocc

    def expected_names(self, options: DatasetOptions):
        return [f"{i:06d}_10" for i in range(self.count)]


@register_family
class Kitti12(_Kitti):
    id = "kitti12"
    description = "KITTI 2012 stereo (training/colored_0|1, disp_occ /256; disp_noc = non-occluded), 194 pairs"
    left_dir, right_dir, occ_dir, noc_dir, count = "colored_0", "colored_1", "disp_occ", "disp_noc", 194


@register_family
class Kitti15(_Kitti):
    id = "kitti15"
    description = "KITTI 2015 stereo (training/image_2|3, disp_occ_0 /256; disp_noc_0 = non-occluded), 200 pairs"
    left_dir, right_dir, occ_dir, noc_dir, count = "image_2", "image_3", "disp_occ_0", "disp_noc_0", 200
