"""`list`: a user's own data as a text file of `left right [disp]` lines with a declared decoder and scale.

The list is the root itself (a file) or `options.params['list']`. Relative paths are resolved against the
root when the root is a folder (OpenStereo-style split lists), else against the list file's folder.
"""
from __future__ import annotations

import os
from pathlib import Path

from stereo.datasets import register_family
from stereo.datasets.base import DatasetOptions, SampleFiles
from stereo.datasets.families.common import GroundTruth, NativeFamily
from stereo.datasets.families.decoders import get_decoder
from stereo.errors import DatasetError


def _list_file(root: Path, options: DatasetOptions) -> tuple[Path, Path]:
    """(list file, folder relative paths start from)."""
    if root.is_file():
        return root, root.parent
    if "list" not in options.params:
        raise DatasetError("list", f"root {root} is a folder: give the list file as root or as params.list")
    listed = Path(options.params["list"]).expanduser()
    listed = listed if listed.is_absolute() else root / listed
    return listed, root


@register_family
class ListFamily(NativeFamily):
    id = "list"
    description = ("your own data: a text file of 'left right [disp]' lines (options decoder: png16|png8|kitti|pfm|"
                   "npy|float16png|sintel|fsd|dsp5, scale = divisor)")

    def find_samples(self, root: Path, options: DatasetOptions):
        get_decoder(options.decoder, options.scale, self.id)  # fail before reading anything
        listed, base = _list_file(root, options)
        if not listed.is_file():
            raise DatasetError(self.id, f"list file {listed} does not exist")
        for number, line in enumerate(listed.read_text().splitlines(), 1):
            fields = line.split()
            if not fields or fields[0].startswith("#"):
                continue
            if len(fields) not in (2, 3):
                raise DatasetError(self.id, f"{listed}:{number}: expected 'left right [disp]', got {len(fields)} fields")
            left, right, *disp = (Path(os.path.normpath(base / f)) for f in fields)  # absolute f stays f
            name = Path(os.path.relpath(left, base)).with_suffix("").as_posix()
            yield SampleFiles(name=name, left=left, right=right, disp=disp[0] if disp else None)

    def ground_truth(self, files: SampleFiles, options: DatasetOptions) -> GroundTruth:
        disp, valid = get_decoder(options.decoder, options.scale, self.id)(files.disp, options.scale)
        return disp, valid, valid
