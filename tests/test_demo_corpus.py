"""The demo corpus: stand-ins written in native layouts, read back through the real loaders, rendered once."""
from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from orchestrator.demo.corpus import (BENCHMARKS, PRETRAIN, STAMP, TRAIN, _render_set, _seed, _spec,
                                      build_demo_corpus, written_format)
from stereo.datasets import build_dataset
from stereo.datasets.synthetic import render_scene

STANDINS = {s.name: s for s in (PRETRAIN, *TRAIN, *BENCHMARKS)}
# how exactly each encoding keeps a disparity: (absolute px, relative)
TOLERANCE = {"kitti12": (1 / 512, 0), "kitti15": (1 / 512, 0), "instereo2k": (1 / 200, 0), "dynamicreplica": (1 / 200, 0), "crestereo": (1 / 64, 0),
             "fsd": (1 / 2000, 0), "sintel": (1 / 16384, 0), "stereocarla": (1e-3, 0.004),
             "fallingthings": (1e-3, 1e-3), "vkitti2": (1e-3, 0.002)}


def _build(spec: dict):
    return build_dataset(spec["format"], spec["root"], name=spec["name"], **spec["options"])


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    root = tmp_path_factory.mktemp("demo")
    return root, build_demo_corpus(root, quick=True)


def test_corpus_shape_and_stand_in_labels(corpus):
    _, c = corpus
    assert c["pretrain"]["label"] == "SF" and c["pretrain"]["format"] == "sceneflow"
    assert [s["label"] for s in c["train"]] == ["FSD", "SC", "Tar", "CRE", "SP", "ST", "DR", "FT", "I2K", "VK2", "U4K"]
    assert [s["benchmark"] for s in c["benchmarks"]] == ["kitti12", "kitti15", "middlebury", "eth3d"]
    assert [s["metric"] for s in c["benchmarks"]] == ["d1", "d1", "bad2", "bad1"]
    assert [s["format"] for s in c["benchmarks"]] == ["kitti12", "kitti15", "middlebury", "eth3d"]
    for spec in [c["pretrain"], *c["train"], *c["benchmarks"]]:
        meta = spec["metadata"]
        assert meta["standin_for"] and "NOT the real" in meta["note"]
        assert set(spec) >= {"name", "label", "format", "root", "options", "metadata"}
        json.dumps(spec)  # plain data


def test_every_stand_in_reads_back_through_its_loader(corpus):
    _, c = corpus
    for spec in [c["pretrain"], *c["train"], *c["benchmarks"]]:
        standin = STANDINS[spec["name"]]
        ds = _build(spec)
        assert len(ds) == standin.quick_count, spec["name"]
        sample = ds[0]
        params = standin.params(0)
        assert sample["left"].shape == (params.height, params.width, 3)
        assert spec["format"] == written_format(standin)


def test_decoded_ground_truth_equals_the_render(corpus):
    """Each native encoding (16-bit /256, RGB packing, depth maps, PFM, HDF5 at 2x) gives back the rendered
    disparity within its quantisation, with the same GT mask; non-occluded masks survive too."""
    _, c = corpus
    for spec in [c["pretrain"], *c["train"], *c["benchmarks"]]:
        standin = STANDINS[spec["name"]]
        ds = _build(spec)
        for i in (0, len(ds) - 1):
            scene = render_scene(standin.params(i), _seed(0, standin.name, i))
            sample = ds[i]
            np.testing.assert_array_equal(sample["valid"], scene.valid, err_msg=spec["name"])
            atol, rtol = TOLERANCE.get(spec["format"], (1e-5, 0))
            np.testing.assert_allclose(sample["disp"][scene.valid], scene.disparity[scene.valid], atol=atol,
                                       rtol=rtol, err_msg=spec["name"])
            if spec["format"] in ("middlebury", "eth3d", "kitti12", "kitti15", "sintel"):
                np.testing.assert_array_equal(sample["nocc"], scene.nocc, err_msg=spec["name"])
            if ds.files[i].left.suffix != ".jpg":  # PNG layouts are lossless; the formats' own JPEGs nearly
                np.testing.assert_array_equal(sample["left"], scene.left, err_msg=spec["name"])
                np.testing.assert_array_equal(sample["right"], scene.right, err_msg=spec["name"])
            else:
                assert np.abs(sample["left"].astype(int) - scene.left).mean() < 3, spec["name"]


def test_benchmark_stand_ins_have_their_benchmark_character(corpus):
    _, c = corpus
    by_id = {s["benchmark"]: _build(s) for s in c["benchmarks"]}
    kitti = [by_id["kitti15"][i] for i in range(len(by_id["kitti15"]))]
    share = np.mean([s["valid"].mean() for s in kitti])
    assert 0.15 < share < 0.3                                       # sparse, LiDAR-like
    assert not any(s["valid"][:20].any() for s in kitti)            # nothing at the top
    midd = [by_id["middlebury"][i] for i in range(len(by_id["middlebury"]))]
    assert all(s["valid"].mean() == 1.0 for s in midd)              # dense
    assert 0.03 < np.mean([1 - s["nocc"].mean() for s in midd]) < 0.4  # with occlusions masked
    eth = np.concatenate([by_id["eth3d"][i]["disp"][by_id["eth3d"][i]["valid"]] for i in range(len(by_id["eth3d"]))])
    assert eth.max() <= 15.5 and eth.mean() < 5                      # small disparities


def test_statistics_follow_the_paper_table_scaled(corpus):
    _, c = corpus
    for spec in [*c["train"], *c["benchmarks"]]:
        ds = _build(spec)
        values = np.concatenate([ds[i]["disp"][ds[i]["valid"]] for i in range(len(ds))])
        meta = spec["metadata"]
        assert abs(values.mean() - meta["average"]) / meta["average"] < 0.2, spec["name"]
        lo, hi = (float(x) for x in meta["range"].split("-"))
        assert values.min() >= lo - 0.01 and values.max() <= hi + 0.5, spec["name"]
        assert meta["average"] == pytest.approx(meta["native_average"] * meta["disparity_scale"], rel=1e-3)


def test_rebuild_reuses_what_is_complete(corpus, tmp_path):
    root, first = corpus
    fingerprints = {s["name"]: _build(s).fingerprint() for s in first["train"]}
    contents = {s["name"]: _build(s).fingerprint("content") for s in first["train"]}
    mtimes = {p: p.stat().st_mtime_ns for p in root.rglob("*.png")}
    rendered = []
    again = build_demo_corpus(root, quick=True, progress=lambda it, total, desc: rendered.append(desc) or it)
    assert again == first and rendered == []
    assert {p: p.stat().st_mtime_ns for p in root.rglob("*.png")} == mtimes
    # a set whose stamp is gone (an interrupted render) is rendered again, identically; the others are untouched
    target = next(s for s in first["train"] if s["label"] == "CRE")
    (root / "quick" / target["name"] / STAMP).unlink()
    build_demo_corpus(root, quick=True, progress=lambda it, total, desc: rendered.append(desc) or it)
    assert rendered == [f"render {target['name']}"]
    assert not list(root.glob("quick/*.partial-*"))
    # the re-rendered set holds the same bytes in new files: its fingerprints (by content) stay, in every mode;
    # every other set is untouched
    assert {s["name"]: _build(s).fingerprint("content") for s in first["train"]} == contents
    assert {s["name"]: _build(s).fingerprint() for s in first["train"]} == fingerprints
    changed = {p for p, t in mtimes.items() if p.exists() and p.stat().st_mtime_ns != t}
    assert changed and all(target["name"] in str(p) for p in changed)


def test_a_format_without_writer_falls_back_to_the_list_format(tmp_path):
    standin = replace(TRAIN[0], name="Custom-like", format="middlebury2014")  # a loader, but no writer here
    assert written_format(standin) == "list"
    folder = tmp_path / standin.name
    _render_set(standin, folder, "list", 2, 0, {"recipe": 1}, None)
    spec = _spec(standin, folder, "list", 2)
    ds = _build(spec)
    assert spec["format"] == "list" and len(ds) == 2
    scene = render_scene(standin.params(1), _seed(0, standin.name, 1))
    np.testing.assert_array_equal(ds[1]["left"], scene.left)
    np.testing.assert_allclose(ds[1]["disp"][scene.valid], scene.disparity[scene.valid], atol=1e-6)
