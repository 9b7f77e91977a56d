"""A fast path for the PNGs every training sample is made of, with libpng (through imagecodecs) behind it.

KITTI's images and disparities (and many encoders') filter (almost) every row with None, Sub or Up. For those
the pixels are one libdeflate inflate plus a running sum per row, which a small compiled loop does in a fraction
of libpng's time. Average and Paeth rows are sequential per pixel, where libpng's SIMD code is faster: a file
with more than a tenth of such rows goes to libpng (and the folder it lives in goes there directly from then on:
the files of one dataset folder share their encoder). PNG is lossless: each path gives the same pixels as OpenCV (tested).

`decode_png(data)` returns None for anything it does not take or cannot decode (other kinds, interlaced,
corrupt, imagecodecs absent); the caller then decodes through OpenCV, which keeps its error messages.
"""
from __future__ import annotations

import struct
from pathlib import Path

import numba
import numpy as np

try:
    from imagecodecs import deflate_crc32, deflate_decode, png_decode
except ImportError:  # optional speed: OpenCV decodes the same pixels
    deflate_crc32 = deflate_decode = png_decode = None

__all__ = ["AVAILABLE", "RGB8", "RGBA8", "GREY8", "GREY16", "png_kind", "decode_png"]

AVAILABLE = png_decode is not None
SIGNATURE = b"\x89PNG\r\n\x1a\n"
# (bit depth, colour type) of the kinds taken here: 8-bit RGB(A) images, 8/16-bit grey disparities and masks
RGB8, RGBA8, GREY8, GREY16 = (8, 2), (8, 6), (8, 0), (16, 0)
_CHANNELS = {0: 1, 2: 3, 6: 4}
_MAX_PIXELS = 1 << 30                       # OpenCV's own limit on a decoded image
_SEQUENTIAL_SHARE = 0.1                 # above this share of Average/Paeth rows libpng's SIMD code is faster
_libpng_folders: set[str] = set()         # folders whose files had Average/Paeth rows: libpng first


def png_kind(head: bytes) -> tuple[int, int] | None:
    """(bit depth, colour type) of a non-interlaced PNG from its first 29 bytes (signature + IHDR), else None."""
    if len(head) < 29 or head[:8] != SIGNATURE or head[12:16] != b"IHDR" or head[28] != 0:
        return None
    return head[24], head[25]


@numba.njit(nogil=True, cache=True)
def _sequential_rows(raw: np.ndarray, height: int, stride: int) -> int:
    """How many rows use Average (3) or Paeth (4), the filters that run pixel by pixel; -1 if a filter is unknown."""
    count = 0
    for y in range(height):
        kind = raw[y * (stride + 1)]
        if kind > 4:
            return -1
        count += kind >= 3
    return count


@numba.njit(nogil=True, cache=True)
def _unfilter(raw: np.ndarray, height: int, stride: int, bpp: int, out: np.ndarray) -> None:
    """Undo each row's PNG filter (0 None, 1 Sub, 2 Up, 3 Average, 4 Paeth) into `out` (byte arithmetic modulo
    256; the row above the first and the pixel left of the first count as zeros)."""
    for y in range(height):
        src = y * (stride + 1)
        kind = raw[src]
        src += 1
        o = y * stride
        up = o - stride                      # the row above (only read when y > 0)
        if kind == 0 or (kind == 2 and y == 0):
            for x in range(stride):
                out[o + x] = raw[src + x]
        elif kind == 1 or (kind == 4 and y == 0):   # Paeth on the first row predicts from the left only
            for x in range(min(bpp, stride)):
                out[o + x] = raw[src + x]
            for x in range(bpp, stride):
                out[o + x] = (raw[src + x] + out[o + x - bpp]) & 0xFF
        elif kind == 2:
            for x in range(stride):
                out[o + x] = (raw[src + x] + out[up + x]) & 0xFF
        elif kind == 3:
            for x in range(stride):
                left = np.int32(out[o + x - bpp]) if x >= bpp else np.int32(0)
                above = np.int32(out[up + x]) if y > 0 else np.int32(0)
                out[o + x] = (raw[src + x] + ((left + above) >> 1)) & 0xFF
        else:
            for x in range(min(bpp, stride)):   # no left neighbour: the prediction is the byte above
                out[o + x] = (raw[src + x] + out[up + x]) & 0xFF
            for x in range(bpp, stride):
                a = np.int32(out[o + x - bpp])
                b = np.int32(out[up + x])
                c = np.int32(out[up + x - bpp])
                pa, pb, pc = abs(b - c), abs(a - c), abs(a + b - 2 * c)
                pred = a if pa <= pb and pa <= pc else (b if pb <= pc else c)
                out[o + x] = (raw[src + x] + pred) & 0xFF


def _chunks(data) -> tuple[bytes, list] | None:
    """IHDR's 13 bytes and the IDAT chunks' payloads (memoryviews), CRCs checked; None if malformed."""
    view = memoryview(data)
    pos, ihdr, idat = 8, None, []
    while pos + 12 <= len(view):
        (length,) = struct.unpack_from(">I", view, pos)
        kind = bytes(view[pos + 4:pos + 8])
        end = pos + 8 + length
        if end + 4 > len(view):
            return None
        if kind in (b"IHDR", b"IDAT"):
            (crc,) = struct.unpack_from(">I", view, end)
            if deflate_crc32(view[pos + 4:end]) != crc:
                return None
            if kind == b"IHDR":
                ihdr = bytes(view[pos + 8:end])
            else:
                idat.append(view[pos + 8:end])
        elif kind == b"IEND":
            return (ihdr, idat) if ihdr and idat else None
        pos = end + 4
    return None  # no IEND: truncated


def _decode_simple(data, kind: tuple[int, int]) -> np.ndarray | bool | None:
    """The pixels, unfiltered here; False when too many rows are Average/Paeth (libpng's turn); None if malformed."""
    parsed = _chunks(data)
    if parsed is None:
        return None
    ihdr, idat = parsed
    width, height, depth, colour, compression, filtering, interlace = struct.unpack(">IIBBBBB", ihdr)
    if (depth, colour) != kind or compression or filtering or interlace or not 0 < width * height <= _MAX_PIXELS:
        return None
    channels = _CHANNELS[colour]
    bpp = channels * depth // 8
    stride = width * bpp
    size = height * (stride + 1)
    stream = idat[0] if len(idat) == 1 else b"".join(idat)
    try:
        raw = deflate_decode(stream, out=size)   # zlib stream: libdeflate checks its Adler-32
    except Exception:
        return None
    if len(raw) != size:
        return None
    raw = np.frombuffer(raw, np.uint8)
    sequential = _sequential_rows(raw, height, stride)
    if sequential < 0:
        return None
    if sequential > height * _SEQUENTIAL_SHARE:
        return False
    out = np.empty(height * stride, np.uint8)
    _unfilter(raw, height, stride, bpp, out)
    if depth == 16:
        return out.view(">u2").astype(np.uint16).reshape(height, width)
    return out.reshape(height, width, channels) if channels > 1 else out.reshape(height, width)


def decode_png(data, kind: tuple[int, int], path: Path | None = None) -> np.ndarray | None:
    """Pixels of a PNG of `kind` (RGB(A) in RGB(A) order, grey as H×W, native byte order), or None (see module)."""
    if not AVAILABLE:
        return None
    folder = str(path.parent) if path is not None else None
    if folder not in _libpng_folders:
        img = _decode_simple(data, kind)
        if img is None:
            return None
        if img is not False:
            return img
        if folder is not None:
            _libpng_folders.add(folder)
    try:
        img = png_decode(data)
    except Exception:  # corrupt or unusual: OpenCV's decode (and its error message) decides
        return None
    depth, colour = kind
    shape_ok = img.ndim == 3 and img.shape[2] == _CHANNELS[colour] if colour else img.ndim == 2
    return img if shape_ok and img.dtype == (np.uint8 if depth == 8 else np.uint16) else None
