"""Every dataset format, read from a tiny tree in its native layout that encodes a known disparity."""
from __future__ import annotations

import numpy as np
import pytest

from native_writers import FORMAT_WRITERS, H, W, write_list_sample, write_kitti15, write_middlebury, write_sceneflow
from stereo.datasets import build_dataset, get_family, list_formats
from stereo.errors import DatasetError

NATIVE_FORMATS = sorted({k.split("-")[0] for k in FORMAT_WRITERS} - {"list"})


def assert_sample(sample, expected):
    assert sample["name"] == expected.name
    assert sample["left"].shape == (H, W, 3) and sample["left"].dtype == np.uint8
    assert sample["right"].shape == (H, W, 3)
    assert sample["disp"].dtype == np.float32
    np.testing.assert_array_equal(sample["valid"], expected.valid)
    np.testing.assert_array_equal(sample["nocc"], expected.nocc)
    v = expected.valid
    err = np.abs(sample["disp"] - expected.disp)
    atol = np.broadcast_to(expected.atol, err.shape)
    assert (err[v] <= atol[v]).all(), f"max error {err[v].max()} (allowed {atol[v].min()}..{atol[v].max()})"
    assert (sample["disp"][~v] == 0).all()


@pytest.mark.parametrize("key", sorted(FORMAT_WRITERS))
def test_native_layout_decodes_known_disparity(tmp_path, key):
    writer, options = FORMAT_WRITERS[key]
    expected = writer(tmp_path)
    if key == "middlebury":
        expected = [e for e in expected if e.name == "Motorcycle"]  # resolution H only
    ds = build_dataset(key.split("-")[0], tmp_path, **options)
    assert [f.name for f in ds.files] == sorted(e.name for e in expected)
    by_name = {e.name: e for e in expected}
    for i in range(len(ds)):
        assert_sample(ds[i], by_name[ds.files[i].name])


def test_every_native_format_has_a_writer():
    others = {"stereo.datasets.families.pseudo", "stereo.datasets.families.synthetic",
              "stereo.datasets.families.listfile"}
    mine = {f for f in list_formats() if type(get_family(f)).__module__ not in others}
    assert mine == set(NATIVE_FORMATS)


def test_sceneflow_final_pass_reads_the_final_images(tmp_path):
    write_sceneflow(tmp_path)
    clean = build_dataset("sceneflow", tmp_path, pass_="clean")[0]
    final = build_dataset("sceneflow", tmp_path, pass_="final")[0]
    assert not np.array_equal(clean["left"], final["left"])
    np.testing.assert_array_equal(clean["disp"], final["disp"])
    only = build_dataset("sceneflow", tmp_path, params={"subsets": ["Monkaa"]})
    assert [f.name for f in only.files] == ["Monkaa/a_rain_of_stones_x2/0006"]
    with pytest.raises(DatasetError, match="pass"):
        build_dataset("sceneflow", tmp_path, pass_="albedo")


def test_middlebury_resolution_selects_the_folder(tmp_path):
    write_middlebury(tmp_path)
    quarter = build_dataset("middlebury", tmp_path / "MiddEval3", resolution="Q", subset=True)
    assert [f.name for f in quarter.files] == ["Piano"]
    assert quarter.files[0].left.parent.parent.name == "trainingQ"


def test_incomplete_benchmark_names_what_is_missing(tmp_path):
    write_kitti15(tmp_path)
    with pytest.raises(DatasetError, match=r"1 of 200 samples, missing 000000_10"):
        build_dataset("kitti15", tmp_path)


def test_split_file_accepts_names_and_relative_left_paths(tmp_path):
    write_sceneflow(tmp_path)
    split = tmp_path / "split.txt"
    split.write_text("Monkaa/a_rain_of_stones_x2/0006\n")
    assert [f.name for f in build_dataset("sceneflow", tmp_path, split=split).files] == ["Monkaa/a_rain_of_stones_x2/0006"]
    split.write_text("FlyingThings3D/frames_cleanpass/TRAIN/A/0000/left/0006.png x y\n")
    assert [f.name for f in build_dataset("sceneflow", tmp_path, split=split).files] == ["FlyingThings3D/TRAIN/A/0000/0006"]
    split.write_text("FlyingThings3D/TRAIN/A/0000/0007\n")
    with pytest.raises(DatasetError, match="0007"):
        build_dataset("sceneflow", tmp_path, split=split)


@pytest.mark.parametrize("decoder", ["png16", "kitti", "png8", "pfm", "npy", "float16png", "sintel", "fsd", "dsp5"])
def test_list_format_decoders(tmp_path, decoder):
    listed, expected, scale = write_list_sample(tmp_path, decoder)
    ds = build_dataset("list", listed, decoder=decoder, scale=scale)
    assert len(ds) == 1
    assert_sample(ds[0], expected)


def test_list_format_params_list_is_relative_to_the_root_folder(tmp_path):
    listed, expected, _ = write_list_sample(tmp_path, "pfm")
    listed.write_text("img/l.png img/r.png gt/d.pfm\n")
    ds = build_dataset("list", tmp_path, decoder="pfm", params={"list": "lists/train.txt"})
    assert ds.files[0].name == "img/l"
    np.testing.assert_array_equal(ds[0]["valid"], expected.valid)


def test_list_format_requires_decoder_and_png_scale(tmp_path):
    listed, _, _ = write_list_sample(tmp_path, "png8")
    with pytest.raises(DatasetError, match="needs a decoder"):
        build_dataset("list", listed)
    with pytest.raises(DatasetError, match="needs a scale"):
        build_dataset("list", listed, decoder="png8")
    with pytest.raises(DatasetError, match="unknown decoder 'exr'"):
        build_dataset("list", listed, decoder="exr")
    listed.write_text("only-one-field.png\n")
    with pytest.raises(DatasetError, match=r"train.txt:1: expected"):
        build_dataset("list", listed, decoder="png8", scale=4)
