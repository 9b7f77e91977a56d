"""Readers (and the writers the project needs) for every image and disparity encoding of the stereo datasets.

Decoding goes through OpenCV (`cv2.imread`, which expands palette PNGs itself), except for the PNG kinds
every training sample is made of, 8-bit RGB(A) images and single-channel grey disparities: those go through
`stereo.png_decoder` (libdeflate and a compiled unfilter, or imagecodecs' libpng), measured up to twice as fast
as OpenCV's (benchmarks/loader.py). PNG is lossless, so both give the same pixels (tested against OpenCV); a
file the fast path does not take is handed to OpenCV, which keeps today's messages. Only the file-level checks (missing, truncated JPEG, bad PFM
header) are done here.
Every failure raises `FormatError(path, ...)`; readers return raw decoded values, and the dataset families
apply their own invalid-value conventions on top.
"""
from __future__ import annotations

import os
import threading
from pathlib import Path

import cv2
import numpy as np

from stereo.errors import FormatError
from stereo.png_decoder import AVAILABLE as PNG_FAST, GREY8, GREY16, RGB8, RGBA8, decode_png, png_kind

__all__ = ["read_image", "read_gray", "read_png16", "write_png16", "read_pfm", "write_pfm",
           "read_sintel_disparity", "read_fsd_disparity", "read_npy", "read_dsp5", "read_float16_png",
           "read_raw"]

_JPEG_SUFFIXES = {".jpg", ".jpeg"}


def _existing(path) -> Path:
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, "file not found" if not path.exists() else "not a regular file")
    return path


def _check_jpeg_complete(path: Path) -> None:
    """OpenCV returns a half-grey image for a truncated JPEG (only a warning): insist on the end marker."""
    with open(path, "rb") as fh:
        fh.seek(0, 2)
        size = fh.tell()
        fh.seek(max(0, size - 64))
        tail = fh.read()
    if b"\xff\xd9" not in tail:
        raise FormatError(path, "truncated JPEG (no end-of-image marker)")


def _imread(path, flags: int) -> np.ndarray:
    path = _existing(path)
    if path.suffix.lower() in _JPEG_SUFFIXES:
        _check_jpeg_complete(path)
    try:
        img = cv2.imread(str(path), flags)
    except cv2.error as exc:  # e.g. an image header claiming an absurd size
        raise FormatError(path, f"cannot be decoded as an image ({exc.msg if hasattr(exc, 'msg') else exc})") from None
    if img is None:
        raise FormatError(path, "cannot be decoded as an image (truncated, corrupt or not an image)")
    return img


_RGB_DIRECT = cv2.IMREAD_COLOR_RGB | cv2.IMREAD_IGNORE_ORIENTATION if hasattr(cv2, "IMREAD_COLOR_RGB") else None


def _png_kind(path: Path) -> tuple[int, int] | None:
    """(bit depth, colour type) of a non-interlaced PNG from its header, else None (not a PNG, unreadable)."""
    try:
        with open(path, "rb") as fh:
            return png_kind(fh.read(29))
    except OSError:
        return None


def _is_png_rgb8(path: Path) -> bool:
    """Whether the file is a PNG whose header (IHDR) declares 8-bit truecolour without alpha (colour type 2)."""
    return _png_kind(path) == RGB8


_scratch = threading.local()


def _file_bytes(path: Path) -> memoryview:
    """The file's bytes in this thread's reused buffer (valid until its next call): a fresh megabyte-sized
    `bytes` per image costs page faults that were measured at a tenth of the decode."""
    with open(path, "rb", buffering=0) as fh:
        size = os.fstat(fh.fileno()).st_size
        buf = getattr(_scratch, "buf", None)
        if buf is None or len(buf) < size + 1:
            buf = _scratch.buf = bytearray(max(size + 1, 2 * len(buf or b"")))
        view = memoryview(buf)
        n = 0
        while True:  # until end of file (a file growing meanwhile is read as far as the buffer holds)
            got = fh.readinto(view[n:])
            if not got:
                break
            n += got
    return view[:n]


def _decode_png_fast(path: Path, kinds: tuple[tuple[int, int], ...]) -> np.ndarray | None:
    """The pixels through stereo.png_decoder when the file is a PNG of one of `kinds`, else None (OpenCV's turn)."""
    kind = _png_kind(path) if PNG_FAST else None
    return decode_png(_file_bytes(path), kind, path) if kind in kinds else None


def read_image(path) -> np.ndarray:
    """H×W×3 uint8 RGB from any 8/16-bit PNG or JPEG (grey, RGBA and palette images converted).

    An 8-bit RGB PNG (KITTI, SceneFlow, Middlebury, ETH3D...) is decoded straight into RGB order: the same
    bytes as decoding it unchanged and swapping the channels, without the second image-sized array. Other
    images are decoded unchanged and converted afterwards (measured faster than OpenCV converting them).
    """
    path = _existing(path)
    fast = _decode_png_fast(path, (RGB8, RGBA8))
    if fast is not None:
        return fast if fast.shape[2] == 3 else cv2.cvtColor(fast, cv2.COLOR_RGBA2RGB)  # SceneFlow's are RGBA
    if _RGB_DIRECT is not None and _is_png_rgb8(path):
        return _imread(path, _RGB_DIRECT)
    img = _imread(path, cv2.IMREAD_UNCHANGED)
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise FormatError(path, f"unsupported image sample type {img.dtype}")
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    code = {1: cv2.COLOR_GRAY2RGB, 3: cv2.COLOR_BGR2RGB, 4: cv2.COLOR_BGRA2RGB}.get(img.shape[2])
    if code is None:
        raise FormatError(path, f"unsupported image with {img.shape[2]} channels")
    return cv2.cvtColor(img, code)


def read_gray(path) -> np.ndarray:
    """H×W uint8 grey (masks): colour and palette images are converted to luminance."""
    img = read_raw(path)
    if img.ndim == 3:
        code = cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY
        img = cv2.cvtColor(img, code)
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    return img


def read_raw(path) -> np.ndarray:
    """Decoded pixels as stored (no colour conversion, no depth reduction), channels in BGR(A) order."""
    path = _existing(path)
    fast = _decode_png_fast(path, (GREY8, GREY16))  # one channel: no order to mind
    return fast if fast is not None else _imread(path, cv2.IMREAD_UNCHANGED)


def read_png16(path) -> np.ndarray:
    """H×W uint16 from a single-channel 16-bit PNG (KITTI, InStereo2K, CREStereo, depth maps)."""
    img = read_raw(path)
    if img.ndim != 2 or img.dtype != np.uint16:
        kind = f"{img.shape[2] if img.ndim == 3 else 1}-channel {img.dtype.itemsize * 8}-bit"
        raise FormatError(path, f"expected a single-channel 16-bit PNG, got a {kind} image")
    return img


def write_png16(path, arr: np.ndarray) -> None:
    """Write an H×W uint16 array losslessly (values outside 0..65535 are a caller bug: refused)."""
    arr = np.asarray(arr)
    if arr.ndim != 2 or arr.dtype != np.uint16:
        raise ValueError(f"write_png16 needs an H×W uint16 array, got {arr.shape} {arr.dtype}")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), arr):
        raise FormatError(path, "cannot be written")


def read_float16_png(path) -> np.ndarray:
    """float32 from a uint16 PNG whose pixels are the bits of float16 values (Dynamic Replica depth)."""
    return read_png16(path).view(np.float16).astype(np.float32)


def read_sintel_disparity(path) -> np.ndarray:
    """MPI Sintel RGB disparity: R*4 + G/2**6 + B/2**14 (channels in RGB order)."""
    img = read_raw(path)
    if img.ndim != 3 or img.shape[2] < 3 or img.dtype != np.uint8:
        raise FormatError(path, "expected an 8-bit RGB PNG (Sintel disparity encoding)")
    b, g, r = (img[..., c].astype(np.float32) for c in range(3))
    return r * 4.0 + g / 2 ** 6 + b / 2 ** 14


def read_fsd_disparity(path) -> np.ndarray:
    """FoundationStereo RGB-packed disparity: (R*255*255 + G*255 + B) / 1000 (base 255, not 256)."""
    img = read_raw(path)
    if img.ndim != 3 or img.shape[2] < 3 or img.dtype != np.uint8:
        raise FormatError(path, "expected an 8-bit RGB PNG (FoundationStereo disparity encoding)")
    b, g, r = (img[..., c].astype(np.float32) for c in range(3))
    return (r * (255.0 * 255.0) + g * 255.0 + b) / 1000.0


def read_npy(path) -> np.ndarray:
    """A float32 array from a NumPy .npy file (no pickles)."""
    path = _existing(path)
    try:
        arr = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise FormatError(path, f"not a readable .npy array ({exc})") from None
    if not isinstance(arr, np.ndarray) or arr.dtype.kind not in "fiu":
        raise FormatError(path, "expected a numeric .npy array")
    return np.squeeze(arr).astype(np.float32, copy=False) if arr.ndim > 2 else arr.astype(np.float32, copy=False)


def read_dsp5(path, key: str = "disparity") -> np.ndarray:
    """Spring disparity: HDF5 dataset `key`, float32 at the file's (2x image) resolution."""
    path = _existing(path)
    try:
        import h5py
    except ImportError:
        raise FormatError(path, "reading Spring .dsp5 files needs h5py: pip install h5py "
                                "(or the project's [hdf5] extra)") from None
    try:
        with h5py.File(path, "r") as fh:
            if key not in fh:
                raise FormatError(path, f"HDF5 file has no dataset {key!r} (has {', '.join(fh.keys()) or 'none'})")
            return np.asarray(fh[key], dtype=np.float32)
    except OSError as exc:
        raise FormatError(path, f"not a readable HDF5 file ({exc})") from None


def _pfm_header(path: Path, data: bytes) -> tuple[int, int, int, float, int]:
    """(channels, width, height, scale, data offset): four tokens over newline-ended lines, any spacing."""
    tokens: list[bytes] = []
    offset = 0
    while len(tokens) < 4:
        end = data.find(b"\n", offset, offset + 256)
        if end < 0:
            raise FormatError(path, "bad PFM header (expected 'PF' or 'Pf', width, height and scale)")
        tokens += data[offset:end].split()
        offset = end + 1
    kind, width, height, scale = tokens[:4]
    if len(tokens) != 4 or kind not in (b"PF", b"Pf") or not width.isdigit() or not height.isdigit():
        raise FormatError(path, "bad PFM header (expected 'PF' or 'Pf', width, height and scale)")
    try:
        value = float(scale)
    except ValueError:
        raise FormatError(path, f"bad PFM scale {scale.decode(errors='replace')!r}") from None
    if value == 0 or not int(width) or not int(height):
        raise FormatError(path, "bad PFM header (zero size or zero scale)")
    return (3 if kind == b"PF" else 1), int(width), int(height), value, offset


def read_pfm(path) -> np.ndarray:
    """float32 H×W ("Pf") or H×W×3 ("PF"), top row first; either byte order (negative scale = little-endian).

    Header tokens may be separated by any whitespace, including trailing spaces (SceneFlow).
    """
    path = _existing(path)
    with open(path, "rb") as fh:
        data = fh.read()
    channels, width, height, scale, offset = _pfm_header(path, data)
    count = width * height * channels
    if len(data) - offset < count * 4:
        raise FormatError(path, f"truncated PFM: {width}x{height}x{channels} needs {count * 4} bytes, "
                                f"has {len(data) - offset}")
    dtype = np.dtype("<f4" if scale < 0 else ">f4")
    arr = np.frombuffer(data, dtype=dtype, count=count, offset=offset)
    shape = (height, width, channels) if channels == 3 else (height, width)
    return np.flipud(arr.reshape(shape)).astype(np.float32)


def write_pfm(path, arr: np.ndarray) -> None:
    """Write H×W (or H×W×3) float32 as little-endian PFM, rows bottom-to-top as the format stores them."""
    arr = np.asarray(arr, dtype=np.float32)
    if arr.ndim not in (2, 3) or (arr.ndim == 3 and arr.shape[2] != 3):
        raise ValueError(f"write_pfm needs H×W or H×W×3, got {arr.shape}")
    kind = b"PF" if arr.ndim == 3 else b"Pf"
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as fh:
        fh.write(kind + b"\n%d %d\n-1.0\n" % (arr.shape[1], arr.shape[0]))
        fh.write(np.ascontiguousarray(np.flipud(arr)).astype("<f4").tobytes())
