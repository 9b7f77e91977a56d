"""ETH3D two-view training: images in two_view_training/, GT in two_view_training_gt/ or merged beside them."""
from __future__ import annotations

from pathlib import Path

from stereo.datasets import register_family
from stereo.datasets.base import DatasetOptions
from stereo.datasets.families.common import GroundTruth, NativeFamily, sub_root
from stereo.datasets.families.middlebury import pfm_with_mask, scene_files

ETH3D_SCENES = tuple(
    [f"delivery_area_{i}{s}" for i in (1, 2, 3) for s in "ls"]
    + [f"electro_{i}{s}" for i in (1, 2, 3) for s in "ls"]
    + ["facade_1s", "forest_1s", "forest_2s"]
    + [f"playground_{i}{s}" for i in (1, 2, 3) for s in "ls"]
    + ["terrace_1s", "terrace_2s"]
    + [f"terrains_{i}{s}" for i in (1, 2) for s in "ls"])


@register_family
class Eth3d(NativeFamily):
    id = "eth3d"
    trains_with_occlusion = True   # upstream passes its occlusion mask to the loss
    nocc_mask = "mask0nocc.png"
    description = "ETH3D two-view training (PFM, inf = no GT, mask0nocc; GT in two_view_training_gt/ or merged), 27 scenes"

    def find_samples(self, root: Path, options: DatasetOptions):
        images = sub_root(root, "two_view_training")
        gt_root = Path(options.params.get("gt", images.parent / "two_view_training_gt"))
        for folder in sorted(p for p in images.glob("*") if (p / "im0.png").is_file()):
            gt = gt_root / folder.name
            yield scene_files(folder, folder.name, gt=gt if (gt / "disp0GT.pfm").exists() else folder)

    def ground_truth(self, files, options) -> GroundTruth:
        return pfm_with_mask(files)

    def expected_names(self, options):
        return list(ETH3D_SCENES)
