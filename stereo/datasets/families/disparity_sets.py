"""Training sets that store disparity directly, each with its own encoding.

instereo2k (16-bit PNG / 100), crestereo (16-bit PNG / 32), unrealstereo4k (float32 .npy, >= 512 invalid),
fsd (FoundationStereo RGB-packed), spring (HDF5 at 2x size).
"""
from __future__ import annotations

from pathlib import Path

from stereo.datasets import register_family
from stereo.datasets.base import DatasetOptions, SampleFiles
from stereo.datasets.families.common import GroundTruth, NativeFamily, find, rel_stem, valid_positive
from stereo.datasets.families.decoders import DECODERS


class _DecodedDisparity(NativeFamily):
    """GT = one named decoder at `scale`, optionally capped at `max_disp`; no occlusion information."""
    decoder, scale, max_disp = "pfm", 1.0, None

    def ground_truth(self, files: SampleFiles, options: DatasetOptions) -> GroundTruth:
        disp, valid = DECODERS[self.decoder](files.disp, self.scale)
        if self.max_disp is not None:
            valid &= valid_positive(disp, self.max_disp)
        return disp, valid, valid


def _split_dir(root: Path, options: DatasetOptions, default: str) -> Path:
    """`root/<params.split or default>` when the root holds split folders, else root."""
    split = options.params.get("split", default)
    return root / split if (root / split).is_dir() else root


@register_family
class InStereo2K(_DecodedDisparity):
    id = "instereo2k"
    description = "InStereo2K (train/partN/NNNNNN/{left,right}.png, left_disp.png / 100; params split=train|test)"
    decoder, scale = "png16", 100.0

    def find_samples(self, root: Path, options: DatasetOptions):
        base = _split_dir(root, options, "train")
        for left in find(base, "**/left.png"):
            yield SampleFiles(name=rel_stem(left.parent, base), left=left, right=left.with_name("right.png"),
                              disp=left.with_name("left_disp.png"))


@register_family
class CREStereo(_DecodedDisparity):
    id = "crestereo"
    description = "CREStereo synthetic ({hole,reflective,shapenet,tree}/<id>_{left,right}.jpg, <id>_left.disp.png / 32)"
    decoder, scale = "png16", 32.0

    def find_samples(self, root: Path, options: DatasetOptions):
        for left in find(root, "*/*_left.jpg"):
            stem = left.name[: -len("_left.jpg")]
            yield SampleFiles(name=f"{left.parent.name}/{stem}", left=left, right=left.with_name(f"{stem}_right.jpg"),
                              disp=left.with_name(f"{stem}_left.disp.png"))


@register_family
class UnrealStereo4K(_DecodedDisparity):
    id = "unrealstereo4k"
    description = "UnrealStereo4K (0000S/Image{0,1}/NNNNN.png, Disp0/NNNNN.npy float32; >= 512 invalid)"
    decoder, max_disp = "npy", 512.0

    def find_samples(self, root: Path, options: DatasetOptions):
        for left in find(root, "*/Image0/*.png"):
            scene = left.parents[1]
            yield SampleFiles(name=f"{scene.name}/{left.stem}", left=left, right=scene / "Image1" / left.name,
                              disp=scene / "Disp0" / f"{left.stem}.npy")


@register_family
class FoundationStereo(_DecodedDisparity):
    id = "fsd"
    description = "FoundationStereo dataset (<scene>/dataset/data/{left,right}/rgb, left/disparity RGB-packed /1000)"
    decoder = "fsd"

    def find_samples(self, root: Path, options: DatasetOptions):
        for left in find(root, "**/data/left/rgb/*.*"):
            data = left.parents[2]
            yield SampleFiles(name=f"{rel_stem(data.parent.parent, root)}/{left.stem}", left=left,
                              right=data / "right" / "rgb" / left.name,
                              disp=data / "left" / "disparity" / f"{left.stem}.png")


@register_family
class Spring(_DecodedDisparity):
    id = "spring"
    description = "Spring (train/NNNN/frame_{left,right}, disp1_left/*.dsp5 HDF5 at 2x, taken [::2, ::2]; params split)"
    decoder = "dsp5"

    def find_samples(self, root: Path, options: DatasetOptions):
        base = _split_dir(root, options, "train")
        for left in find(base, "*/frame_left/frame_left_*.png"):
            scene, number = left.parents[1], left.stem[len("frame_left_"):]
            gt = scene / "disp1_left" / f"disp1_left_{number}.dsp5"
            yield SampleFiles(name=f"{scene.name}/{number}", left=left,
                              right=scene / "frame_right" / f"frame_right_{number}.png",
                              disp=gt if base.name != "test" else None)
