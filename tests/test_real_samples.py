"""The real samples in ../shared/data through the project's loaders; expected values computed here directly
with OpenCV/NumPy (and checked against the figures SOURCES.md states)."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from stereo.datasets import build_dataset
from stereo.errors import DatasetError

pytestmark = pytest.mark.shared_data


def raw_pfm(path):
    """Independent PFM decode: split the header on whitespace, then rows bottom-to-top."""
    data = path.read_bytes()
    parts = data.split(b"\n", 3)
    kind, (w, h), scale = parts[0].strip(), map(int, parts[1].split()), float(parts[2])
    assert kind == b"Pf"
    arr = np.frombuffer(parts[3], "<f4" if scale < 0 else ">f4", count=w * h).reshape(h, w)
    return arr[::-1]


def test_kitti15_000046(shared_data):
    root = shared_data / "KITTI2015"
    ds = build_dataset("kitti15", root, subset=True)
    assert [f.name for f in ds.files] == ["000046_10"]
    s = ds[0]
    raw = cv2.imread(str(root / "training" / "disp_occ_0" / "000046_10.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.shape == (375, 1242)
    assert s["disp"].shape == (375, 1242)
    assert int(s["valid"].sum()) == int((raw > 0).sum()) == 55068
    mean = raw[raw > 0].astype(np.float64).mean() / 256.0
    assert float(s["disp"][s["valid"]].astype(np.float64).mean()) == pytest.approx(mean, abs=1e-4)
    assert mean == pytest.approx(31.094, abs=1e-3)
    np.testing.assert_array_equal(s["nocc"], s["valid"])  # no disp_noc_0 in the sample
    left = cv2.cvtColor(cv2.imread(str(root / "training" / "image_2" / "000046_10.png")), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(s["left"], left)
    with pytest.raises(DatasetError, match="1 of 200"):
        build_dataset("kitti15", root)


def test_middeval3_quarter_motorcycle(shared_data):
    root = shared_data / "MiddEval3"
    s = build_dataset("middlebury", root, resolution="Q", subset=True)[0]
    scene = root / "trainingQ" / "Motorcycle"
    gt = raw_pfm(scene / "disp0GT.pfm")
    mask = cv2.imread(str(scene / "mask0nocc.png"), cv2.IMREAD_GRAYSCALE)
    assert s["name"] == "Motorcycle" and s["disp"].shape == gt.shape == (497, 741)
    finite = np.isfinite(gt)
    np.testing.assert_array_equal(s["valid"], finite)
    assert finite.mean() == pytest.approx(0.9791, abs=1e-4)
    assert set(np.unique(mask).tolist()) == {0, 128, 255}
    np.testing.assert_array_equal(s["nocc"], finite & (mask == 255))
    np.testing.assert_array_equal(s["disp"][finite], gt[finite])
    assert float(gt[finite].mean()) == pytest.approx(36.432, abs=1e-3)
    assert (s["disp"][~finite] == 0).all()


def test_sceneflow_rgba_and_trailing_space_pfm(shared_data):
    root = shared_data / "SceneFlow"
    png = root / "FlyingThings3D" / "frames_cleanpass" / "TEST" / "A" / "0032" / "left" / "0006.png"
    rgba = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
    assert rgba.shape == (540, 960, 4)
    pfm = root / "FlyingThings3D" / "disparity" / "TEST" / "A" / "0032" / "left" / "0006.pfm"
    assert pfm.read_bytes().startswith(b"Pf \n960 540 \n")  # the trailing spaces this sample is known for
    ds = build_dataset("sceneflow", root)
    assert [f.name for f in ds.files] == ["FlyingThings3D/TEST/A/0032/0006"]
    s = ds[0]
    np.testing.assert_array_equal(s["left"], cv2.cvtColor(rgba, cv2.COLOR_BGRA2RGB))
    gt = raw_pfm(pfm)
    np.testing.assert_array_equal(s["disp"], gt)
    assert s["valid"].all()
    assert float(gt.min()) == pytest.approx(1.206, abs=1e-3) and float(gt.max()) == pytest.approx(130.365, abs=1e-3)


def test_middlebury2003_teddy_through_list(shared_data, tmp_path):
    teddy = shared_data / "Middlebury2003" / "teddy"
    listed = tmp_path / "teddy.txt"
    listed.write_text(f"{teddy / 'im2.png'} {teddy / 'im6.png'} {teddy / 'disp2.png'}\n")
    s = build_dataset("list", listed, decoder="png8", scale=4)[0]
    raw = cv2.imread(str(teddy / "disp2.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint8 and raw.ndim == 2
    np.testing.assert_array_equal(s["valid"], raw > 0)
    np.testing.assert_array_equal(s["disp"], raw.astype(np.float32) / 4)
    assert s["left"].shape == (*raw.shape, 3)
