"""stereo.io: every reader against files written independently (OpenCV, Pillow, NumPy, hand-made bytes)."""
from __future__ import annotations

import sys

import cv2
import numpy as np
import pytest
from PIL import Image

from native_writers import _fsd_rgb, _sintel_rgb, pfm
from stereo import io
from stereo.errors import FormatError

RNG = np.random.default_rng(0)
ARR = RNG.uniform(0.5, 200.0, (7, 5)).astype(np.float32)


@pytest.mark.parametrize("big_endian", [False, True])
@pytest.mark.parametrize("trailing", [False, True])
def test_pfm_byte_orders_and_header_spacing(tmp_path, big_endian, trailing):
    path = tmp_path / "d.pfm"
    pfm(path, ARR, big_endian=big_endian, trailing_spaces=trailing)
    out = io.read_pfm(path)
    assert out.dtype == np.float32 and out.shape == (7, 5)
    np.testing.assert_array_equal(out, ARR)  # top row first


def test_pfm_colour_and_round_trip(tmp_path):
    rgb = RNG.normal(size=(3, 4, 3)).astype(np.float32)
    header = b"PF\n4 3\n1.0\n"
    (tmp_path / "c.pfm").write_bytes(header + np.ascontiguousarray(rgb[::-1]).astype(">f4").tobytes())
    np.testing.assert_array_equal(io.read_pfm(tmp_path / "c.pfm"), rgb)
    with_inf = ARR.copy()
    with_inf[0, 0] = np.inf
    io.write_pfm(tmp_path / "w.pfm", with_inf)
    raw = (tmp_path / "w.pfm").read_bytes()
    assert raw.startswith(b"Pf\n5 7\n-1")
    # last stored row is the top row: check the bytes directly
    np.testing.assert_array_equal(np.frombuffer(raw[-5 * 4:], "<f4"), with_inf[0])
    np.testing.assert_array_equal(io.read_pfm(tmp_path / "w.pfm"), with_inf)


@pytest.mark.parametrize("content", [b"P6\n5 7\n255\n" + b"\0" * 105, b"Pf\n5 x\n-1.0\n" + b"\0" * 140,
                                     b"Pf\n5 7\n0\n" + b"\0" * 140, b"not a pfm at all"])
def test_bad_pfm_header(tmp_path, content):
    (tmp_path / "bad.pfm").write_bytes(content)
    with pytest.raises(FormatError, match="bad.pfm: bad PFM"):
        io.read_pfm(tmp_path / "bad.pfm")


def test_truncated_pfm(tmp_path):
    (tmp_path / "t.pfm").write_bytes(b"Pf\n5 7\n-1.0\n" + b"\0" * 100)
    with pytest.raises(FormatError, match="truncated PFM"):
        io.read_pfm(tmp_path / "t.pfm")


def test_read_image_converts_rgba_palette_grey_and_16bit(tmp_path):
    rgb = RNG.integers(0, 256, (6, 9, 3), dtype=np.uint8)
    Image.fromarray(np.dstack([rgb, np.full((6, 9), 255, np.uint8)]), "RGBA").save(tmp_path / "rgba.png")
    np.testing.assert_array_equal(io.read_image(tmp_path / "rgba.png"), rgb)
    pal = Image.fromarray(rgb).quantize(16)
    pal.save(tmp_path / "pal.png")
    np.testing.assert_array_equal(io.read_image(tmp_path / "pal.png"), np.asarray(pal.convert("RGB")))
    grey = rgb[..., 0]
    Image.fromarray(grey).save(tmp_path / "grey.png")
    np.testing.assert_array_equal(io.read_image(tmp_path / "grey.png"), np.dstack([grey] * 3))
    cv2.imwrite(str(tmp_path / "c16.png"), (rgb[..., ::-1].astype(np.uint16) * 257))
    np.testing.assert_array_equal(io.read_image(tmp_path / "c16.png"), rgb)


def test_read_gray_of_palette_and_colour_masks(tmp_path):
    mask = np.array([[0, 128, 255], [255, 0, 128]], np.uint8)
    img = Image.fromarray(mask).convert("P")
    img.save(tmp_path / "m.png")
    assert Image.open(tmp_path / "m.png").mode == "P"
    np.testing.assert_array_equal(io.read_gray(tmp_path / "m.png"), mask)
    cv2.imwrite(str(tmp_path / "m3.png"), np.dstack([mask] * 3))
    np.testing.assert_array_equal(io.read_gray(tmp_path / "m3.png"), mask)


def test_png16_and_float16(tmp_path):
    arr = RNG.integers(0, 65536, (4, 6), dtype=np.uint16)
    io.write_png16(tmp_path / "a.png", arr)
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "a.png"), cv2.IMREAD_UNCHANGED), arr)
    np.testing.assert_array_equal(io.read_png16(tmp_path / "a.png"), arr)
    cv2.imwrite(str(tmp_path / "b8.png"), arr.astype(np.uint8))
    with pytest.raises(FormatError, match="expected a single-channel 16-bit PNG, got a 1-channel 8-bit"):
        io.read_png16(tmp_path / "b8.png")
    depth = np.array([[0.25, 1.5], [3.0, 1000.0]], np.float16)
    cv2.imwrite(str(tmp_path / "f16.png"), depth.view(np.uint16))
    np.testing.assert_array_equal(io.read_float16_png(tmp_path / "f16.png"), depth.astype(np.float32))


def test_sintel_and_fsd_packing(tmp_path):
    disp = np.array([[0.0, 1.25, 33.015625], [100.5, 250.75, 1020.0]], np.float32)
    cv2.imwrite(str(tmp_path / "s.png"), _sintel_rgb(disp))
    np.testing.assert_allclose(io.read_sintel_disparity(tmp_path / "s.png"), disp, atol=2 ** -14)
    bgr = np.zeros((1, 1, 3), np.uint8)
    bgr[0, 0] = (128, 65, 8)  # B=128, G=65, R=8 -> 8*4 + 65/64 + 128/16384
    cv2.imwrite(str(tmp_path / "s1.png"), bgr)
    assert io.read_sintel_disparity(tmp_path / "s1.png")[0, 0] == pytest.approx(32 + 65 / 64 + 128 / 16384)
    bgr = np.zeros((1, 1, 3), np.uint8)
    bgr[0, 0] = (7, 3, 2)  # B=7, G=3, R=2 -> (2*65025 + 3*255 + 7) / 1000
    cv2.imwrite(str(tmp_path / "f1.png"), bgr)
    assert io.read_fsd_disparity(tmp_path / "f1.png")[0, 0] == pytest.approx((2 * 65025 + 3 * 255 + 7) / 1000)
    cv2.imwrite(str(tmp_path / "f.png"), _fsd_rgb(disp))
    np.testing.assert_allclose(io.read_fsd_disparity(tmp_path / "f.png"), disp, atol=5e-4)


def test_npy_and_dsp5(tmp_path):
    np.save(tmp_path / "a.npy", ARR.astype(np.float64)[..., None])
    out = io.read_npy(tmp_path / "a.npy")
    assert out.dtype == np.float32 and out.shape == (7, 5)
    np.save(tmp_path / "o.npy", np.array(["x"], dtype=object), allow_pickle=True)
    with pytest.raises(FormatError, match="o.npy"):
        io.read_npy(tmp_path / "o.npy")
    import h5py
    with h5py.File(tmp_path / "d.dsp5", "w") as fh:
        fh.create_dataset("disparity", data=ARR)
    np.testing.assert_array_equal(io.read_dsp5(tmp_path / "d.dsp5"), ARR)
    (tmp_path / "x.dsp5").write_bytes(b"garbage")
    with pytest.raises(FormatError, match="x.dsp5: not a readable HDF5"):
        io.read_dsp5(tmp_path / "x.dsp5")


def test_dsp5_without_h5py_says_how_to_install(tmp_path, monkeypatch):
    (tmp_path / "d.dsp5").write_bytes(b"x")
    monkeypatch.setitem(sys.modules, "h5py", None)
    with pytest.raises(FormatError, match="needs h5py"):
        io.read_dsp5(tmp_path / "d.dsp5")


@pytest.mark.parametrize("reader", [io.read_image, io.read_gray, io.read_png16, io.read_sintel_disparity])
def test_missing_truncated_and_non_image_files(tmp_path, reader):
    with pytest.raises(FormatError, match="nope.png: file not found"):
        reader(tmp_path / "nope.png")
    cv2.imwrite(str(tmp_path / "full.png"), RNG.integers(0, 65535, (40, 40), dtype=np.uint16))
    data = (tmp_path / "full.png").read_bytes()
    (tmp_path / "trunc.png").write_bytes(data[: len(data) // 2])
    with pytest.raises(FormatError, match="trunc.png: cannot be decoded"):
        reader(tmp_path / "trunc.png")
    (tmp_path / "text.png").write_text("this is not an image\n")
    with pytest.raises(FormatError, match="text.png: cannot be decoded"):
        reader(tmp_path / "text.png")


def test_truncated_jpeg(tmp_path):
    cv2.imwrite(str(tmp_path / "a.jpg"), RNG.integers(0, 256, (64, 64, 3), dtype=np.uint8))
    assert io.read_image(tmp_path / "a.jpg").shape == (64, 64, 3)
    data = (tmp_path / "a.jpg").read_bytes()
    (tmp_path / "t.jpg").write_bytes(data[: len(data) // 2])
    with pytest.raises(FormatError, match="t.jpg: truncated JPEG"):
        io.read_image(tmp_path / "t.jpg")


def test_rgb_png_decoded_straight_to_rgb_equals_swapping_the_channels(tmp_path):
    """8-bit RGB PNGs take the direct RGB decode; the pixels equal an unchanged decode with channels swapped,
    with or without a transparent-colour (tRNS) chunk."""
    rgb = np.random.default_rng(4).integers(0, 256, (37, 53, 3), dtype=np.uint8)
    Image.fromarray(rgb).save(tmp_path / "plain.png")
    Image.fromarray(rgb).save(tmp_path / "trns.png", transparency=tuple(int(v) for v in rgb[0, 0]))
    for name in ("plain.png", "trns.png"):
        assert io._is_png_rgb8(tmp_path / name)
        np.testing.assert_array_equal(io.read_image(tmp_path / name), rgb)
    Image.fromarray(rgb).convert("RGBA").save(tmp_path / "rgba.png")
    assert not io._is_png_rgb8(tmp_path / "rgba.png")   # other kinds keep the unchanged decode
    np.testing.assert_array_equal(io.read_image(tmp_path / "rgba.png"), rgb)
