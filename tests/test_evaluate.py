"""The evaluator: protocols' masks, padding and averaging; prediction folders; error cases; sgbm on real data."""
from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from torch import nn

from stereo.datasets import build_dataset
from stereo.datasets.base import DatasetOptions, Family, SampleFiles, StereoDataset
from stereo.errors import EvaluationError, StereoError
from stereo.evaluate import PredictionFolder, evaluate
from stereo.io import read_pfm, write_pfm, write_png16
from stereo.protocols import BENCHMARKS, get_protocol, list_protocols
from stereo.transforms import normalize

KEYS = {"benchmark", "protocol", "metric", "value", "mean", "images"}
IMAGE_KEYS = {"name", "valid_pixels", "epe", "d1", "bad1", "bad2", "bad3"}


class ArrayFamily(Family):
    """Samples held in memory (a test family: the evaluator only sees the loader's sample contract)."""

    id = "test-arrays"
    description = "in-memory samples"

    def __init__(self, samples):
        self.samples = {s["name"]: s for s in samples}

    def discover(self, root, options):
        return [SampleFiles(name=n, left=Path(root) / f"{n}_l.png", right=Path(root) / f"{n}_r.png")
                for n in self.samples]

    def decode(self, files, options):
        return {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in self.samples[files.name].items()}


def dataset_of(samples, root="."):
    family = ArrayFamily(samples)
    return StereoDataset(family, Path(root), family.discover(root, DatasetOptions()), DatasetOptions(), name="synthetic")


def make_sample(name, h, w, seed=0, gt_range=(1.0, 150.0)):
    rng = np.random.default_rng(seed)
    disp = rng.uniform(*gt_range, (h, w)).astype(np.float32)
    valid = rng.random((h, w)) < 0.8
    disp[~valid] = 0
    nocc = valid & (rng.random((h, w)) < 0.7)
    return {"name": name, "left": rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
            "right": rng.integers(0, 256, (h, w, 3), dtype=np.uint8), "disp": disp, "valid": valid, "nocc": nocc}


def save_folder(folder: Path, samples, offset=0.0):
    for s in samples:
        write_pfm(folder / f"{s['name']}.pfm", s["disp"] + np.float32(offset))
    return PredictionFolder(folder)


@pytest.mark.parametrize("benchmark", BENCHMARKS)
def test_ground_truth_scores_zero_and_a_1_5_px_shift_scores_bad1_100_bad2_0(tmp_path, benchmark):
    samples = [make_sample("a", 20, 30, 1), make_sample("b", 25, 31, 2)]
    ds = dataset_of(samples)
    exact = evaluate(save_folder(tmp_path / "gt", samples), ds, benchmark).to_dict()
    assert set(exact) == KEYS and set(exact["mean"]) == {"epe", "d1", "bad1", "bad2", "bad3"}
    assert [set(im) for im in exact["images"]] == [IMAGE_KEYS, IMAGE_KEYS]
    assert exact["protocol"] == "stereo-anything" and exact["metric"] == get_protocol("stereo-anything").headline(benchmark)
    assert exact["value"] == 0 and all(v == 0 for v in exact["mean"].values())
    shifted = evaluate(save_folder(tmp_path / "shift", samples, 1.5), ds, benchmark).to_dict()
    assert shifted["mean"]["bad1"] == 100 and shifted["mean"]["bad2"] == 0 and shifted["mean"]["d1"] == 0
    assert shifted["mean"]["epe"] == pytest.approx(1.5, abs=1e-5)


def test_png_predictions_are_16_bit_disparity_times_256(tmp_path):
    s = make_sample("000001_10", 12, 17, 3)
    write_png16(tmp_path / "000001_10.png", np.round(s["disp"] * 256).astype(np.uint16))
    r = evaluate(PredictionFolder(tmp_path), dataset_of([s]), "kitti15")
    assert 0 < r.mean["epe"] <= 1 / 512 + 1e-6 and r.value == 0


def test_each_protocol_scores_its_own_pixels(tmp_path):
    s = make_sample("m", 30, 40, 4, gt_range=(1.0, 300.0))
    ds, gt, valid, nocc = dataset_of([s]), s["disp"], s["valid"], s["nocc"]
    folder = save_folder(tmp_path, [s])

    def pixels(benchmark, protocol):
        return evaluate(folder, ds, benchmark, protocol).images[0].valid_pixels

    capped = (gt > 0) & (gt < 192)
    assert pixels("kitti15", "stereo-anything") == (valid & capped).sum()
    assert pixels("middlebury", "stereo-anything") == (nocc & capped).sum()
    assert pixels("eth3d", "stereo-anything") == (nocc & capped).sum()
    assert pixels("kitti15", "raft-stereo") == valid.sum()
    assert pixels("middlebury", "raft-stereo") == valid.sum()
    assert pixels("eth3d", "igev") == nocc.sum()
    assert pixels("middlebury", "igev") == (nocc & capped).sum()
    assert (nocc & capped).sum() < (valid & capped).sum() < valid.sum()


def test_pooled_protocol_weighs_pixels_and_per_image_weighs_images(tmp_path):
    big = make_sample("000000_10", 40, 60, 5)
    small = make_sample("000001_10", 8, 10, 6)
    wrong_small = small["disp"] + np.where(small["valid"], 5.0, 0).astype(np.float32)  # every pixel > 3 px off
    folder_preds = {"000000_10": big["disp"], "000001_10": wrong_small}

    ds = dataset_of([big, small])
    for n, d in folder_preds.items():
        write_pfm(tmp_path / f"{n}.pfm", d)
    paper = evaluate(PredictionFolder(tmp_path), ds, "kitti15", "stereo-anything")
    igev = evaluate(PredictionFolder(tmp_path), ds, "kitti15", "igev")
    n_big, n_small = (big["valid"] & (big["disp"] < 192)).sum(), (small["valid"] & (small["disp"] < 192)).sum()
    bad_small = ((np.abs(wrong_small - small["disp"]) > 3) & small["valid"] & (small["disp"] < 192)).sum()
    assert bad_small == n_small
    assert paper.metric == "d1" and igev.metric == "bad3"
    assert paper.mean["bad3"] == pytest.approx(50.0)                        # (0 % + 100 %) / 2
    assert igev.value == pytest.approx(100.0 * n_small / (n_big + n_small))  # pooled over pixels
    assert igev.images[1].bad3 == 100 and igev.images[0].bad3 == 0


def test_image_without_scored_pixel_is_reported_and_left_out(tmp_path):
    good, empty = make_sample("a", 10, 12, 7), make_sample("b", 10, 12, 8)
    empty["nocc"][:] = False
    ds = dataset_of([good, empty])
    r = evaluate(save_folder(tmp_path, [good, empty], 1.5), ds, "middlebury")
    assert r.empty_images == ("b",)
    assert r.images[1].valid_pixels == 0 and math.isnan(r.images[1].bad2)
    assert r.value == 0 and r.mean["bad1"] == 100          # the mean of image a only, not (100 + 0) / 2
    good["nocc"][:] = False
    with pytest.raises(EvaluationError, match="no image has a pixel scored"):
        evaluate(save_folder(tmp_path / "2", [good, empty]), dataset_of([good, empty]), "middlebury")


class PositionModel(nn.Module):
    """Returns 10000 * row + column of the padded input and records what it was given."""

    def __init__(self):
        super().__init__()
        self.weight = nn.Parameter(torch.zeros(1))
        self.seen = []

    def forward(self, left, right):
        assert not self.training and torch.is_inference_mode_enabled()
        self.seen.append((left.clone(), right.clone()))
        h, w = left.shape[2:]
        rows = torch.arange(h, dtype=torch.float32)[:, None] * 10000
        return (rows + torch.arange(w, dtype=torch.float32)[None, :])[None, None]


@pytest.mark.parametrize("benchmark,protocol,size,padded,offset", [
    ("kitti15", "stereo-anything", (370, 1226), (384, 1248), (14, 0)),
    ("kitti12", "stereo-anything", (390, 1250), (416, 1280), (26, 0)),
    ("middlebury", "stereo-anything", (100, 150), (128, 160), (28, 0)),
    ("eth3d", "igev", (100, 150), (128, 160), (14, 5)),
    ("middlebury", "raft-stereo", (64, 96), (64, 96), (0, 0)),
])
def test_padding_and_cropping_are_exact(tmp_path, benchmark, protocol, size, padded, offset):
    h, w = size
    s = make_sample("p", h, w, 9)
    model = PositionModel().train()
    evaluate(model, dataset_of([s]), benchmark, protocol, save_predictions=tmp_path)
    assert model.training                                               # mode restored
    (left, right), = model.seen
    assert tuple(left.shape) == (1, 3, *padded)
    top, lft = offset
    ph, pw = padded
    pads = ((top, ph - h - top), (lft, pw - w - lft), (0, 0))
    assert torch.equal(left, normalize(np.pad(s["left"], pads, mode="edge")))
    assert torch.equal(right, normalize(np.pad(s["right"], pads, mode="edge")))
    pred = read_pfm(tmp_path / "p.pfm")
    rows, cols = np.mgrid[0:h, 0:w]
    np.testing.assert_array_equal(pred, ((rows + top) * 10000 + cols + lft).astype(np.float32))


def test_missing_and_mis_sized_predictions_name_the_file(tmp_path):
    a, b = make_sample("a", 10, 12, 1), make_sample("b", 10, 12, 2)
    write_pfm(tmp_path / "a.pfm", a["disp"])
    with pytest.raises(EvaluationError, match=r"b\.pfm"):
        evaluate(PredictionFolder(tmp_path), dataset_of([a, b]), "eth3d")
    write_pfm(tmp_path / "b.pfm", np.zeros((10, 11), np.float32))
    with pytest.raises(EvaluationError, match=r"b\.pfm is 11x10, but sample 'b' is 12x10"):
        evaluate(PredictionFolder(tmp_path), dataset_of([a, b]), "eth3d")
    (tmp_path / "b.pfm").write_bytes(b"Pf\n12 10\n-1\n" + b"\0" * 8)
    with pytest.raises(EvaluationError, match="truncated"):
        evaluate(PredictionFolder(tmp_path), dataset_of([a, b]), "eth3d")
    with pytest.raises(EvaluationError, match="does not exist"):
        PredictionFolder(tmp_path / "nowhere")


class CostVolumeModel(nn.Module):
    """Allocates a (real, far too large) cost volume for the image: a genuine allocation failure."""

    def forward(self, left, right):
        h, w = left.shape[2:]
        volume = torch.empty((h * w, 1 << 30), dtype=torch.uint8)
        return volume[:1, :1].float().expand(1, 1, h, w)


def test_out_of_memory_becomes_a_clear_error_with_the_image_size():
    s = make_sample("huge", 70, 90, 3)
    with pytest.raises(EvaluationError, match=r"out of memory evaluating sample 'huge': image 90x70 \(padded to 96x96\)"):
        evaluate(CostVolumeModel(), dataset_of([s]), "middlebury")


def test_model_breaking_the_output_contract_and_unknown_names():
    s = make_sample("x", 10, 12, 1)

    class Wrong(nn.Module):
        def forward(self, left, right):
            return left[:, :1, :5]

    with pytest.raises(EvaluationError, match="contract"):
        evaluate(Wrong(), dataset_of([s]), "middlebury")
    with pytest.raises(EvaluationError, match="unknown protocol 'paper'.*igev, raft-stereo, stereo-anything"):
        evaluate(Wrong(), dataset_of([s]), "middlebury", protocol="paper")
    with pytest.raises(EvaluationError, match="unknown benchmark"):
        evaluate(Wrong(), dataset_of([s]), "sintel")
    assert issubclass(EvaluationError, StereoError)
    assert set(list_protocols()) == {"stereo-anything", "igev", "raft-stereo"}


@pytest.mark.shared_data
def test_sgbm_on_real_samples_and_its_saved_predictions_score_identically(shared_data, tmp_path):
    from stereo.models import create_model

    sgbm = create_model("sgbm")
    cases = [("middlebury", build_dataset("middlebury", shared_data / "MiddEval3", subset=True, resolution="Q"), 50),
             ("kitti15", build_dataset("kitti15", shared_data / "KITTI2015", subset=True), 30)]
    for benchmark, ds, ceiling in cases:
        out, colour = tmp_path / benchmark / "pred", tmp_path / benchmark / "colour"
        direct = evaluate(sgbm, ds, benchmark, save_predictions=out, save_colour=colour)
        d = direct.to_dict()
        assert all(math.isfinite(v) for v in d["mean"].values())
        assert 0 < d["value"] < ceiling, d
        assert d["mean"]["epe"] < 5
        name = d["images"][0]["name"]
        assert name == {"middlebury": "Motorcycle", "kitti15": "000046_10"}[benchmark]
        assert d["images"][0]["valid_pixels"] > {"middlebury": 250_000, "kitti15": 50_000}[benchmark]
        again = evaluate(PredictionFolder(out), ds, benchmark).to_dict()
        assert again == d
        image = cv2.imread(str(colour / f"{name}.png"))
        assert image.shape == (*ds[0]["disp"].shape, 3) and image.std() > 10


def test_padding_on_the_device_gives_the_same_input_as_padding_on_the_host():
    from stereo.evaluate import model_input

    image = make_sample("i", 37, 45, 11)["left"]
    cpu = torch.device("cpu")
    for amounts in [(27, 0, 0, 19), (13, 14, 9, 10), (0, 0, 0, 0)]:
        host = model_input(image, amounts, cpu, on_device=False)
        assert torch.equal(host, model_input(image, amounts, cpu, on_device=True))
        assert tuple(host.shape) == (1, 3, 37 + amounts[0] + amounts[1], 45 + amounts[2] + amounts[3])


def test_protocol_table_matches_the_reference():
    paper, igev, raft = (get_protocol(n) for n in ("stereo-anything", "igev", "raft-stereo"))
    assert [paper.headline(b) for b in BENCHMARKS] == ["d1", "d1", "bad2", "bad1"]
    assert [igev.headline(b) for b in BENCHMARKS] == ["bad3", "bad3", "bad2", "bad1"]
    assert [(r.mask, r.aggregation, r.min_disp, r.max_disp) for r in map(paper.rule, BENCHMARKS)] == [
        ("valid", "per-image", 0.0, 192.0), ("valid", "per-image", 0.0, 192.0),
        ("nocc", "per-image", 0.0, 192.0), ("nocc", "per-image", 0.0, 192.0)]
    assert igev.rule("kitti12").aggregation == "pooled" and igev.rule("eth3d").max_disp is None
    assert all(raft.rule(b).max_disp is None and raft.rule(b).mask == "valid" for b in BENCHMARKS)
    assert paper.rule("kitti15").padding.amounts(375, 1242) == (9, 0, 0, 6)      # top/right to 384x1248
    assert paper.rule("middlebury").padding.amounts(497, 741) == (15, 0, 0, 27)  # to 512x768
    assert raft.rule("kitti15").padding.amounts(375, 1242) == (4, 5, 3, 3)       # centred, to 384x1248
    with pytest.raises(EvaluationError, match="no benchmark 'sintel'"):
        paper.rule("sintel")


def test_a_training_transform_on_the_dataset_is_not_applied(tmp_path):
    s = make_sample("t", 16, 20, 12)

    def shift_everything(sample, rng):
        return {**sample, "disp": sample["disp"] + 7}

    ds = dataset_of([s]).with_transform(shift_everything)
    assert ds[0]["disp"][s["valid"]].min() >= 7
    assert evaluate(save_folder(tmp_path, [s]), ds, "kitti12").value == 0
