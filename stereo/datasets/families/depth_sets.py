"""Training sets whose GT is depth: disparity = focal (px) × baseline / depth, with each set's own units.

fallingthings (depth 0.1 mm, fx per folder from _camera_settings.json, baseline 6 cm), vkitti2 (depth cm,
65535 = sky), tartanair (depth m in .npy, f·B = 80), stereocarla (depth cm, baseline from the folder name).
"""
from __future__ import annotations

import json
import re
from functools import lru_cache
from pathlib import Path

from stereo.datasets import register_family
from stereo.datasets.base import DatasetOptions, SampleFiles
from stereo.datasets.families.common import GroundTruth, NativeFamily, depth_to_disparity, find, rel_stem, sub_root
from stereo.errors import FormatError
from stereo.io import read_npy, read_png16


def _depth_family_gt(disp_and_valid) -> GroundTruth:
    disp, valid = disp_and_valid
    return disp, valid, valid


@lru_cache(maxsize=4096)
def fallingthings_fx(camera_file: str) -> float:
    """fx of the left camera in a FallingThings `_camera_settings.json` (about 768.16 px)."""
    path = Path(camera_file)
    try:
        return float(json.loads(path.read_text())["camera_settings"][0]["intrinsic_settings"]["fx"])
    except FileNotFoundError:
        raise FormatError(path, "camera settings file not found (needed for the focal length)") from None
    except (ValueError, KeyError, IndexError, TypeError) as exc:
        raise FormatError(path, f"no camera_settings[0].intrinsic_settings.fx ({exc!r})") from None


@register_family
class FallingThings(NativeFamily):
    id = "fallingthings"
    description = "FallingThings (fat/{mixed,single}: XXXXXX.left.depth.png, 0.1 mm; disp = fx*6cm/depth, fx from _camera_settings.json)"
    baseline_cm = 6.0

    def find_samples(self, root: Path, options: DatasetOptions):
        base = sub_root(root, "fat")
        for left in find(base, "**/*.left.jpg"):
            stem = left.name[: -len(".left.jpg")]
            yield SampleFiles(name=rel_stem(left.with_name(stem), base), left=left,
                              right=left.with_name(f"{stem}.right.jpg"), disp=left.with_name(f"{stem}.left.depth.png"),
                              extra={"camera": left.parent / "_camera_settings.json"})

    def ground_truth(self, files, options) -> GroundTruth:
        fx = fallingthings_fx(str(files.extra["camera"]))
        # depth in 0.1 mm: d = fx * B_m / (depth / 1e4) = fx * B_cm * 100 / depth
        return _depth_family_gt(depth_to_disparity(read_png16(files.disp), fx * self.baseline_cm * 100.0))


@register_family
class VirtualKitti2(NativeFamily):
    id = "vkitti2"
    description = "Virtual KITTI 2 (SceneXX/<variation>/frames/{rgb,depth}/Camera_{0,1}; depth cm, 65535 = sky)"
    focal, baseline_m = 725.0087, 0.532725

    def find_samples(self, root: Path, options: DatasetOptions):
        for left in find(root, "*/*/frames/rgb/Camera_0/rgb_*.jpg"):
            frames = left.parents[2]
            number = left.stem[len("rgb_"):]
            yield SampleFiles(name=f"{rel_stem(frames.parent, root)}/{number}", left=left,
                              right=frames / "rgb" / "Camera_1" / left.name,
                              disp=frames / "depth" / "Camera_0" / f"depth_{number}.png")

    def ground_truth(self, files, options) -> GroundTruth:
        depth = read_png16(files.disp)
        # depth in cm: d = f * B_m / (depth / 100)
        return _depth_family_gt(depth_to_disparity(depth, self.focal * self.baseline_m * 100.0, depth == 65535))


@register_family
class TartanAir(NativeFamily):
    id = "tartanair"
    description = "TartanAir (<env>/{Easy,Hard}/P0NN/image_{left,right}, depth_left/*.npy in m; disp = 80 / depth)"
    focal_times_baseline = 80.0  # f = 320 px, B = 0.25 m

    def find_samples(self, root: Path, options: DatasetOptions):
        for left in find(root, "**/image_left/*_left.png"):
            traj, number = left.parents[1], left.stem[: -len("_left")]
            yield SampleFiles(name=f"{rel_stem(traj, root)}/{number}", left=left,
                              right=traj / "image_right" / f"{number}_right.png",
                              disp=traj / "depth_left" / f"{number}_left_depth.npy")

    def ground_truth(self, files, options) -> GroundTruth:
        return _depth_family_gt(depth_to_disparity(read_npy(files.disp), self.focal_times_baseline))


_BASELINE = re.compile(r"baseline_(\d+)$")


@register_family
class StereoCarla(NativeFamily):
    id = "stereocarla"
    description = ("StereoCarla (<condition>/townNN/left/{rgb,depth}, right baseline_XXX/rgb; depth cm, "
                   "disp = B_cm*1385.64/depth; params baselines=[...])")
    focal = 1385.64

    def find_samples(self, root: Path, options: DatasetOptions):
        wanted = options.params.get("baselines")
        for town in sorted(p for p in root.glob("*/town*") if (p / "left" / "rgb").is_dir()):
            baselines = [(int(m.group(1)), b) for b in sorted(town.glob("baseline_*"))
                         if (m := _BASELINE.search(b.name)) and (not wanted or int(m.group(1)) in map(int, wanted))]
            for left in find(town / "left" / "rgb", "*"):
                for cm, folder in baselines:
                    yield SampleFiles(name=f"{rel_stem(town, root)}/{folder.name}/{left.stem}", left=left,
                                      right=folder / "rgb" / left.name,
                                      disp=town / "left" / "depth" / f"{left.stem}.png", extra={"baseline_cm": cm})

    def ground_truth(self, files, options) -> GroundTruth:
        numerator = files.extra["baseline_cm"] * self.focal  # depth and baseline both in cm
        return _depth_family_gt(depth_to_disparity(read_png16(files.disp), numerator))
