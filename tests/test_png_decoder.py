"""stereo.png_decoder against OpenCV and against PNGs filtered by hand here (every filter, edge sizes, damage)."""
from __future__ import annotations

import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from stereo import io, png_decoder
from stereo.errors import FormatError

pytestmark = pytest.mark.skipif(not png_decoder.AVAILABLE, reason="imagecodecs is not installed")
SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
RNG = np.random.default_rng(7)


def _paeth(a: int, b: int, c: int) -> int:
    p = a + b - c
    pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
    return a if pa <= pb and pa <= pc else (b if pb <= pc else c)


def _filter_row(kind: int, row: bytes, above: bytes, bpp: int) -> bytes:
    """One scanline filtered as the PNG specification writes it, byte by byte (slow and plain on purpose)."""
    out = bytearray()
    for x, value in enumerate(row):
        a = row[x - bpp] if x >= bpp else 0
        b = above[x]
        c = above[x - bpp] if x >= bpp else 0
        pred = (0, a, b, (a + b) // 2, _paeth(a, b, c))[kind]
        out.append((value - pred) % 256)
    return bytes([kind]) + bytes(out)


def _chunk(kind: bytes, payload: bytes) -> bytes:
    return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", zlib.crc32(kind + payload))


def encode_png(img: np.ndarray, filters) -> bytes:
    """A PNG of `img` (H×W×3|4 uint8 RGB(A), H×W uint8 or uint16 grey) whose row y uses filters[y % len]."""
    height, width = img.shape[:2]
    depth = 16 if img.dtype == np.uint16 else 8
    channels = img.shape[2] if img.ndim == 3 else 1
    colour = {1: 0, 3: 2, 4: 6}[channels]
    rows = img.astype(">u2" if depth == 16 else np.uint8).reshape(height, -1).view(np.uint8)
    bpp = channels * depth // 8
    above = bytes(rows.shape[1])
    stream = bytearray()
    for y in range(height):
        row = rows[y].tobytes()
        stream += _filter_row(filters[y % len(filters)], row, above, bpp)
        above = row
    ihdr = struct.pack(">IIBBBBB", width, height, depth, colour, 0, 0, 0)
    return png_decoder.SIGNATURE + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", zlib.compress(bytes(stream), 6)) + \
        _chunk(b"IEND", b"")


def _image(kind, height, width):
    if kind in (png_decoder.RGB8, png_decoder.RGBA8):
        return RNG.integers(0, 256, (height, width, 3 if kind == png_decoder.RGB8 else 4), dtype=np.uint8)
    return RNG.integers(0, 256 if kind == png_decoder.GREY8 else 65536, (height, width),
                        dtype=np.uint8 if kind == png_decoder.GREY8 else np.uint16)


def _opencv(path: Path, kind) -> np.ndarray:
    """OpenCV's pixels in the decoder's channel order (RGB, RGBA, grey)."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if kind == png_decoder.RGBA8:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGBA)
    return img[..., ::-1] if kind == png_decoder.RGB8 else img


@pytest.mark.parametrize("kind", [png_decoder.RGB8, png_decoder.RGBA8, png_decoder.GREY8, png_decoder.GREY16])
@pytest.mark.parametrize("filters", [[0], [1], [2], [3], [4], [4, 3, 2, 1, 0, 1]])
@pytest.mark.parametrize("size", [(1, 1), (2, 3), (7, 1), (5, 17)])
def test_every_filter_gives_the_pixels_and_opencvs(tmp_path, monkeypatch, kind, filters, size):
    monkeypatch.setattr(png_decoder, "_SEQUENTIAL_SHARE", 1.0)   # every row through our own unfilter
    img = _image(kind, *size)
    path = tmp_path / "a.png"
    path.write_bytes(encode_png(img, filters))
    ours = png_decoder._decode_simple(path.read_bytes(), kind)
    np.testing.assert_array_equal(ours, img)
    assert ours.dtype == img.dtype and ours.shape == img.shape
    np.testing.assert_array_equal(_opencv(path, kind), img)          # the encoder above is a valid PNG writer
    if kind == png_decoder.RGBA8:   # read_image drops the alpha, as OpenCV's BGRA2RGB does
        np.testing.assert_array_equal(io.read_image(path), img[..., :3])
        np.testing.assert_array_equal(png_decoder.decode_png(path.read_bytes(), kind), img)
    else:
        np.testing.assert_array_equal(io.read_image(path) if kind == png_decoder.RGB8 else io.read_raw(path), img)


def test_paeth_heavy_files_go_to_libpng_and_their_folder_after_them(tmp_path):
    img = _image(png_decoder.RGB8, 40, 33)
    (tmp_path / "paeth.png").write_bytes(encode_png(img, [4]))
    (tmp_path / "sub.png").write_bytes(encode_png(img, [1]))
    data = (tmp_path / "paeth.png").read_bytes()
    assert png_decoder._decode_simple(data, png_decoder.RGB8) is False            # 100 % Paeth rows > 10 %
    np.testing.assert_array_equal(io.read_image(tmp_path / "paeth.png"), img)     # libpng's pixels
    assert str(tmp_path) in png_decoder._libpng_folders
    np.testing.assert_array_equal(io.read_image(tmp_path / "sub.png"), img)
    png_decoder._libpng_folders.discard(str(tmp_path))


def test_damaged_files_are_left_to_opencv_and_refused(tmp_path):
    img = _image(png_decoder.GREY16, 30, 20)
    good = encode_png(img, [1, 2])
    idat = good.index(b"IDAT")
    bad_crc = bytearray(good)
    bad_crc[idat + 10] ^= 0xFF                                  # a payload byte: the chunk CRC no longer holds
    cases = {"crc.png": bytes(bad_crc), "trunc.png": good[: len(good) // 2], "noend.png": good[:-12]}
    for name, data in cases.items():
        assert png_decoder.decode_png(data, png_decoder.GREY16) is None, name
        (tmp_path / name).write_bytes(data)
    for name in ("crc.png", "trunc.png"):
        with pytest.raises(FormatError, match=f"{name}: cannot be decoded"):
            io.read_png16(tmp_path / name)
    # a wrong Adler-32 inside a chunk whose CRC is right: libdeflate refuses the stream
    ihdr_end = good.index(b"IDAT") - 4
    length = struct.unpack(">I", good[ihdr_end:ihdr_end + 4])[0]
    payload = bytearray(good[ihdr_end + 8:ihdr_end + 8 + length])
    payload[-1] ^= 0x01
    forged = good[:ihdr_end] + _chunk(b"IDAT", bytes(payload)) + _chunk(b"IEND", b"")
    assert png_decoder._decode_simple(forged, png_decoder.GREY16) is None


@pytest.mark.skipif(not SHARED.is_dir(), reason="../shared/data is absent (a user's clone)")
def test_every_shared_png_decodes_as_opencv_decodes_it():
    checked = 0
    for path in sorted(SHARED.rglob("*.png")):
        kind = io._png_kind(path)
        if kind == png_decoder.RGBA8:      # SceneFlow: read_image against OpenCV's unchanged decode + BGRA2RGB
            ours = io.read_image(path)
            ref = cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_UNCHANGED), cv2.COLOR_BGRA2RGB)
            assert ours.dtype == ref.dtype and np.array_equal(ours, ref), path
            checked += 1
            continue
        if kind == png_decoder.RGB8:
            ours = io.read_image(path)
        elif kind in (png_decoder.GREY8, png_decoder.GREY16):
            ours = io.read_raw(path)
        else:
            continue
        ref = _opencv(path, kind)
        assert ours.dtype == ref.dtype and np.array_equal(ours, ref), path
        checked += 1
    assert checked >= 10
