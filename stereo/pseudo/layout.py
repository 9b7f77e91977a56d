"""The `pseudo` dataset layout on disk, and the atomic writes that keep it consistent when a run is killed.

    OUT/left/<name>.png        the monocular image (left view; its PNG bytes copied when no resize was needed)
    OUT/right/<name>.png       the forward-warped, hole-filled right view
    OUT/disparity/<name>.pfm   left-view disparity in px (float32)
    OUT/holes/<name>.png       255 where the warp left a hole (before filling), else 0
    OUT/manifest.json          every parameter, the seed, and per image its record (scale s, ...)

`<name>` is the image's path relative to the images folder without its suffix (a file stem for a flat folder).
Every file is written to a hidden temporary name in its final folder and renamed into place (`os.replace` is
atomic on POSIX), so a reader never sees a half-written file; `remove_stale_temporaries` clears what a killed
run left behind.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np

from stereo.io import write_pfm

LEFT, RIGHT, DISPARITY, HOLES = "left", "right", "disparity", "holes"
MANIFEST = "manifest.json"
_TMP_MARK = ".tmp-"
# (OpenCV < 4.10 has no filter choice: it then keeps its default filters)
_PNG_FAST = [cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE] + (
    [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB] if hasattr(cv2, "IMWRITE_PNG_FILTER") else [])


def sample_paths(out_dir, name: str) -> dict[str, Path]:
    """The four files of sample `name` under a pseudo dataset root."""
    out = Path(out_dir)
    return {LEFT: out / LEFT / f"{name}.png", RIGHT: out / RIGHT / f"{name}.png",
            DISPARITY: out / DISPARITY / f"{name}.pfm", HOLES: out / HOLES / f"{name}.png"}


def is_complete(out_dir, name: str) -> bool:
    return all(p.is_file() for p in sample_paths(out_dir, name).values())


def _temporary(path: Path) -> Path:
    """A hidden sibling of `path`, unique per process, keeping the suffix (writers may check it)."""
    return path.with_name(f".{path.stem}{_TMP_MARK}{os.getpid()}{path.suffix}")


def write_bytes_atomic(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temporary(path)
    with open(tmp, "wb") as fh:
        fh.write(data)
    os.replace(tmp, path)


def encode_png(image: np.ndarray, compression: int = 1) -> bytes:
    """PNG bytes of an H×W×3 RGB or H×W grey uint8 image (lossless at any compression level 0..9).

    The SUB row filter with zlib's run-length strategy encodes a 352×832 photo about 1.5-2× faster than
    OpenCV's default (adaptive filters) at level 1, for files of about the same size.
    """
    pixels = cv2.cvtColor(image, cv2.COLOR_RGB2BGR) if image.ndim == 3 else image
    ok, buf = cv2.imencode(".png", pixels, [cv2.IMWRITE_PNG_COMPRESSION, int(compression), *_PNG_FAST])
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()


def write_png_atomic(path: Path, image: np.ndarray, compression: int = 1) -> None:
    write_bytes_atomic(path, encode_png(image, compression))


def write_pfm_atomic(path: Path, arr: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temporary(path)
    write_pfm(tmp, arr)
    os.replace(tmp, path)


def write_json_atomic(path: Path, obj) -> None:
    write_bytes_atomic(Path(path), (json.dumps(obj, indent=1, sort_keys=True) + "\n").encode())


def is_temporary(path: Path) -> bool:
    return path.name.startswith(".") and _TMP_MARK in path.name


def _writer_alive(path: Path) -> bool:
    """Whether the process that is writing temporary `path` (its pid is in the name) still runs."""
    pid = path.name.rsplit(_TMP_MARK, 1)[1].split(".", 1)[0]
    if not pid.isdigit() or int(pid) == os.getpid():
        return False
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_temporaries(out_dir) -> int:
    """Delete the temporary files a killed run left under the layout's folders (not those of a writer that
    is still running); returns how many."""
    count = 0
    out = Path(out_dir)
    candidates = [out.glob(".*")] + [(out / sub).rglob(".*") for sub in (LEFT, RIGHT, DISPARITY, HOLES)]
    for found in candidates:
        for path in found:
            if path.is_file() and is_temporary(path) and not _writer_alive(path):
                path.unlink(missing_ok=True)
                count += 1
    return count
