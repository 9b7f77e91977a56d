"""Filling the holes a forward warp leaves in the synthetic right view.

Methods (`FILL_METHODS`): `random` — pixels of another image of the collection, colour-matched to the warped
view by per-channel mean/std transfer (Stereo-from-Mono); `telea` / `ns` — OpenCV inpainting; `none` — holes stay
black (they are recorded in holes/ either way); `command` — an external program (e.g. a RealFill-style model)
called with the image, mask and output paths. Every method changes only hole pixels.
"""
from __future__ import annotations

import subprocess
import tempfile
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from stereo.errors import StereoError
from stereo.io import read_image

FILL_METHODS = ("random", "telea", "ns", "none", "command")
INPAINT_RADIUS = 3
COMMAND_TIMEOUT_S = 600


class FillError(StereoError):
    """Hole filling failed (unknown method, missing background, failing external command)."""


_STATS_PIXELS = 20000


def _channel_stats(image: np.ndarray, mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel mean and std of an image's pixels (those in `mask` when given). At most ~20k pixels,
    evenly strided, are used: the statistics of a whole image to well under 1 %, at a fraction of the cost."""
    flat = image.reshape(-1, 3)
    index = np.flatnonzero(mask) if mask is not None and mask.any() else None
    count = len(flat) if index is None else len(index)
    step = max(1, count // _STATS_PIXELS)
    sample = (flat[::step] if index is None else flat[index[::step]]).astype(np.float32)
    return sample.mean(0), sample.std(0)


def colour_transfer(source: np.ndarray, target: np.ndarray, target_mask: np.ndarray | None = None,
                    where: np.ndarray | None = None) -> np.ndarray:
    """`source` (H×W×3 uint8) pixels with each channel's mean and std moved to those of `target`'s pixels
    (restricted to `target_mask` when given); float32 clipped to [0, 255]. Returns H×W×3, or, with a `where`
    mask, only the transferred pixels `source[where]` (N×3)."""
    src_mean, src_std = _channel_stats(source)
    tgt_mean, tgt_std = _channel_stats(target, target_mask)
    gain = tgt_std / np.maximum(src_std, 1e-6)
    pixels = source.reshape(-1, 3) if where is None else source[where]
    out = np.clip((pixels.astype(np.float32) - src_mean) * gain + tgt_mean, 0, 255)
    return out.reshape(source.shape) if where is None else out


def fill_random(image: np.ndarray, holes: np.ndarray, background: np.ndarray) -> np.ndarray:
    """Hole pixels from `background` (resized to the image), colour-matched to the image's non-hole pixels."""
    if background.shape[:2] != image.shape[:2]:
        background = cv2.resize(background, (image.shape[1], image.shape[0]), interpolation=cv2.INTER_LINEAR)
    out = image.copy()
    if holes.any():
        out[holes] = (colour_transfer(background, image, ~holes, where=holes) + 0.5).astype(np.uint8)
    return out


def fill_inpaint(image: np.ndarray, holes: np.ndarray, method: str = "telea", radius: int = INPAINT_RADIUS
                 ) -> np.ndarray:
    """OpenCV inpainting (Telea or Navier-Stokes) of the hole pixels."""
    flag = {"telea": cv2.INPAINT_TELEA, "ns": cv2.INPAINT_NS}[method]
    if not holes.any():
        return image.copy()
    painted = cv2.inpaint(np.ascontiguousarray(image), holes.astype(np.uint8) * 255, radius, flag)
    out = image.copy()
    out[holes] = painted[holes]
    return out


def _command_argv(command: Sequence[str], image: Path, mask: Path, output: Path) -> list[str]:
    """`{image}`, `{mask}`, `{output}` in the arguments are replaced; without any, the three are appended."""
    fields = {"image": str(image), "mask": str(mask), "output": str(output)}
    if any("{" + k + "}" in arg for arg in command for k in fields):
        return [arg.format(**fields) for arg in command]
    return [*command, *fields.values()]


def fill_command(image: np.ndarray, holes: np.ndarray, command: Sequence[str], name: str = "image",
                 timeout: float = COMMAND_TIMEOUT_S) -> np.ndarray:
    """Run an external inpainting program on the image and its hole mask; only hole pixels are taken from it.

    The program gets the paths of an RGB PNG, a mask PNG (255 = hole) and an output PNG to write (same size).
    A non-zero exit, a missing, unreadable or mis-sized output is a FillError quoting the end of its stderr.
    """
    if not command:
        raise FillError("fill 'command' needs a command (--fill-command PROGRAM [ARGS...])")
    with tempfile.TemporaryDirectory(prefix="stereo-fill-") as tmp:
        tmp = Path(tmp)
        image_path, mask_path, out_path = tmp / "image.png", tmp / "mask.png", tmp / "output.png"
        cv2.imwrite(str(image_path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(mask_path), holes.astype(np.uint8) * 255)
        argv = _command_argv(command, image_path, mask_path, out_path)
        try:
            proc = subprocess.run(argv, capture_output=True, timeout=timeout)
        except FileNotFoundError:
            raise FillError(f"fill command not found: {argv[0]!r}") from None
        except subprocess.TimeoutExpired:
            raise FillError(f"fill command {argv[0]!r} took longer than {timeout:.0f} s on image {name!r}") from None
        tail = proc.stderr.decode(errors="replace").strip()[-800:]
        if proc.returncode != 0:
            raise FillError(f"fill command {' '.join(argv)!r} failed on image {name!r} with exit status "
                            f"{proc.returncode}: {tail or '(no stderr)'}")
        if not out_path.is_file():
            raise FillError(f"fill command {argv[0]!r} wrote no output for image {name!r} "
                            f"(expected {out_path}): {tail or '(no stderr)'}")
        try:
            filled = read_image(out_path)
        except StereoError as exc:
            raise FillError(f"fill command {argv[0]!r} wrote an unreadable output for image {name!r}: {exc}") from None
    if filled.shape != image.shape:
        raise FillError(f"fill command {argv[0]!r} returned a {filled.shape[1]}x{filled.shape[0]} image for "
                        f"{name!r}, expected {image.shape[1]}x{image.shape[0]}")
    out = image.copy()
    out[holes] = filled[holes]
    return out


def fill_holes(image: np.ndarray, holes: np.ndarray, method: str, *, background: np.ndarray | None = None,
               command: Sequence[str] | None = None, name: str = "image") -> np.ndarray:
    """Fill `holes` (H×W bool) of `image` with `method` (one of FILL_METHODS)."""
    if method == "none":
        return image
    if method == "random":
        if background is None:
            raise FillError(f"fill 'random' needs another image of the collection for {name!r} "
                            f"(a collection of one image cannot use it)")
        return fill_random(image, holes, background)
    if method in ("telea", "ns"):
        return fill_inpaint(image, holes, method)
    if method == "command":
        return fill_command(image, holes, command or (), name=name)
    raise FillError(f"unknown fill method {method!r} (expected one of {', '.join(FILL_METHODS)})")
