"""MPI Sintel stereo: training/{clean,final}_{left,right}/<scene>/frame_NNNN.png, RGB-packed disparities.

`valid` = GT exists (decoded disparity > 0). `nocc` additionally excludes occluded pixels
(`occlusions/`, 255 = occluded) and out-of-frame pixels (`outofframe/`, 255 = the match leaves the right
image): neither has a visible correspondence, so both are "occluded" for the non-occluded metric.
"""
from __future__ import annotations

from pathlib import Path

from stereo.datasets import register_family
from stereo.datasets.base import DatasetOptions, SampleFiles
from stereo.datasets.families.common import GroundTruth, NativeFamily, check_pass, find, optional, rel_stem, sub_root
from stereo.datasets.families.decoders import DECODERS
from stereo.errors import FormatError
from stereo.io import read_gray


@register_family
class Sintel(NativeFamily):
    id = "sintel"
    trains_with_occlusion = True   # upstream passes its occlusion mask to the loss
    description = "MPI Sintel stereo training (--pass clean|final; RGB disparity R*4+G/64+B/16384, occlusions -> nocc)"

    def find_samples(self, root: Path, options: DatasetOptions):
        check_pass(options, self.id)
        base = sub_root(root, "training")
        left_dir = base / f"{options.pass_}_left"
        for left in find(left_dir, "*/*.png"):
            rel = left.relative_to(left_dir)
            extra = {k: p for k in ("occlusions", "outofframe") if (p := optional(base / k / rel))}
            yield SampleFiles(name=rel_stem(left, left_dir), left=left,
                              right=base / f"{options.pass_}_right" / rel, disp=base / "disparities" / rel,
                              extra=extra)

    def ground_truth(self, files: SampleFiles, options: DatasetOptions) -> GroundTruth:
        disp, valid = DECODERS["sintel"](files.disp)
        nocc = valid.copy()
        for key in ("occlusions", "outofframe"):
            if key in files.extra:
                mask = read_gray(files.extra[key])
                if mask.shape != valid.shape:
                    raise FormatError(files.extra[key], f"{key} mask size differs from the disparity")
                nocc &= mask < 128
        return disp, valid, nocc
