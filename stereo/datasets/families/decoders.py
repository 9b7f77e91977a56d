"""Named disparity decoders: one encoding each, with its own invalid convention.

Used by the `list` format (`decoder` + `scale` options) and by the native families, so that one encoding
is decoded by one function. Each returns (disp float32 in px, valid bool) with `disp / scale` applied.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from stereo.datasets.families.common import valid_positive
from stereo.errors import DatasetError, FormatError
from stereo.io import (read_dsp5, read_float16_png, read_fsd_disparity, read_npy, read_pfm, read_raw,
                       read_sintel_disparity)


def _png(path: Path, bits: int) -> tuple[np.ndarray, np.ndarray]:
    raw = read_raw(path)
    if raw.ndim != 2 or raw.dtype.itemsize * 8 != bits:
        got = f"{raw.shape[2] if raw.ndim == 3 else 1}-channel {raw.dtype.itemsize * 8}-bit"
        raise FormatError(path, f"expected a single-channel {bits}-bit PNG, got a {got} image")
    return raw, raw > 0  # integers: Decoder.__call__ converts and scales them in one pass


def _float(arr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return arr, valid_positive(arr)


def _dsp5_half(path: Path) -> tuple[np.ndarray, np.ndarray]:
    disp = read_dsp5(path)[::2, ::2]  # Spring stores GT at twice the image size, values in image pixels
    return disp, valid_positive(disp)


@dataclass(frozen=True)
class Decoder:
    read: Callable[[Path], tuple[np.ndarray, np.ndarray]]
    scale: float | None  # default divisor; None = the user must give one
    invalid: str

    def __call__(self, path: Path, scale: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        disp, valid = self.read(Path(path))
        divisor = scale if scale is not None else (self.scale or 1.0)
        if disp.dtype != np.float32:  # integer PNG values: convert and scale in one pass (same float32 result)
            if divisor == 1.0:
                return disp.astype(np.float32), valid
            return np.divide(disp, np.float32(divisor), dtype=np.float32), valid
        if divisor != 1.0:
            own = disp.flags.writeable and disp.base is None  # a fresh array: divide in place
            disp = np.divide(disp, np.float32(divisor), out=disp if own else None)
        return disp, valid


DECODERS: dict[str, Decoder] = {
    "png16": Decoder(lambda p: _png(p, 16), None, "16-bit PNG / scale, 0 = invalid"),
    "png8": Decoder(lambda p: _png(p, 8), None, "8-bit PNG / scale, 0 = invalid"),
    "kitti": Decoder(lambda p: _png(p, 16), 256.0, "16-bit PNG / 256 (KITTI), 0 = invalid"),
    "pfm": Decoder(lambda p: _float(read_pfm(p)), 1.0, "PFM float, non-finite or <= 0 = invalid"),
    "npy": Decoder(lambda p: _float(read_npy(p)), 1.0, "NumPy float array, non-finite or <= 0 = invalid"),
    "float16png": Decoder(lambda p: _float(read_float16_png(p)), 1.0,
                          "float16 bits in a uint16 PNG, non-finite or <= 0 = invalid"),
    "sintel": Decoder(lambda p: _float(read_sintel_disparity(p)), 1.0, "Sintel RGB R*4+G/64+B/16384, 0 = invalid"),
    "fsd": Decoder(lambda p: _float(read_fsd_disparity(p)), 1.0,
                   "FoundationStereo RGB (R*255^2+G*255+B)/1000, 0 = invalid"),
    "dsp5": Decoder(_dsp5_half, 1.0, "Spring HDF5 at 2x size, taken [::2, ::2]; 0/NaN = invalid"),
}


def get_decoder(name: str | None, scale: float | None, dataset: str) -> Decoder:
    """The decoder a `list` dataset declares; png decoders need an explicit scale (a wrong one is silent)."""
    if name is None:
        raise DatasetError(dataset, f"the list format needs a decoder (one of {', '.join(DECODERS)})")
    if name not in DECODERS:
        raise DatasetError(dataset, f"unknown decoder {name!r}; known: {', '.join(DECODERS)}")
    decoder = DECODERS[name]
    if decoder.scale is None and scale is None:
        raise DatasetError(dataset, f"decoder {name!r} needs a scale (the divisor, e.g. 256 for KITTI, 4 for "
                                    f"Middlebury 2003 quarter size)")
    if scale is not None and not scale > 0:
        raise DatasetError(dataset, f"scale must be > 0, got {scale}")
    return decoder
