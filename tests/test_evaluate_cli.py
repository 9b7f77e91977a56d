"""`orchestrate evaluate`: JSON shape, the predictions round trip, the table, and bad input (exit status 2)."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from orchestrator.cli import main
from stereo.io import write_pfm


def make_middeval3(root, scenes=("Alpha", "Beta"), size=(40, 56)):
    """A MiddEval3-layout folder (trainingQ) with a textured scene shifted by a constant 4 px disparity."""
    h, w = size
    rng = np.random.default_rng(0)
    for i, scene in enumerate(scenes):
        folder = root / "MiddEval3" / "trainingQ" / scene
        folder.mkdir(parents=True)
        shift = 4 + i
        right = rng.integers(0, 256, (h, w + shift, 3), dtype=np.uint8)
        cv2.imwrite(str(folder / "im1.png"), right[:, shift:])    # im0(x) = im1(x - shift)
        cv2.imwrite(str(folder / "im0.png"), right[:, :w])
        disp = np.full((h, w), 4.0 + i, np.float32)
        disp[0, 0] = np.inf                                  # one pixel without GT
        write_pfm(folder / "disp0GT.pfm", disp)
        mask = np.full((h, w), 255, np.uint8)
        mask[:, :4] = 128                                    # occluded left border
        cv2.imwrite(str(folder / "mask0nocc.png"), mask)
    return root / "MiddEval3"


def run_cli(capsys, *argv):
    code = main(["evaluate", *map(str, argv)])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture
def midd(tmp_path):
    return make_middeval3(tmp_path / "data")


def dataset_args(root):
    return ["--format", "middlebury", "--root", root, "--subset", "--resolution", "Q"]


def gt_predictions(midd, folder, offset=0.0):
    for scene in ("Alpha", "Beta"):
        disp = np.full((40, 56), 4.0 + (scene == "Beta") + offset, np.float32)
        write_pfm(folder / f"{scene}.pfm", disp)
    return folder


def test_json_is_one_object_with_the_documented_shape(capsys, midd, tmp_path):
    preds = gt_predictions(midd, tmp_path / "preds", offset=1.5)
    code, out, err = run_cli(capsys, *dataset_args(midd), "--predictions", preds, "--json")
    assert code == 0, err
    assert out.count("\n") == 1
    result = json.loads(out)
    assert list(result) == ["benchmark", "protocol", "metric", "value", "mean", "images"]
    assert (result["benchmark"], result["protocol"], result["metric"]) == ("middlebury", "stereo-anything", "bad2")
    assert result["value"] == 0 and result["mean"]["bad1"] == 100 and result["mean"]["epe"] == pytest.approx(1.5)
    n_scored = 40 * 52  # non-occluded columns 4..55; the no-GT pixel (0, 0) lies in the occluded border
    assert [im["valid_pixels"] for im in result["images"]] == [n_scored, n_scored]
    assert [im["name"] for im in result["images"]] == ["Alpha", "Beta"]


def test_table_without_json_and_protocol_choice(capsys, midd, tmp_path):
    preds = gt_predictions(midd, tmp_path / "preds")
    code, out, _ = run_cli(capsys, *dataset_args(midd), "--predictions", preds, "--protocol", "raft-stereo",
                           "--benchmark", "middlebury")
    assert code == 0
    assert "Alpha" in out and "mean" in out and "middlebury (raft-stereo): bad2 = 0.0000 over 2 images" in out
    assert f"{40 * 56 - 1:>8}" in out                          # raft-stereo scores occluded pixels too


def test_an_untrained_baseline_and_a_checkpoint_evaluate(capsys, midd, tmp_path):
    from stereo.models import create_model, save_checkpoint

    code, out, err = run_cli(capsys, *dataset_args(midd), "--model", "sgbm", "--model-args",
                             '{"max_disp": 16, "block_size": 3}', "--json", "--device", "cpu")
    assert code == 0, err
    assert json.loads(out)["value"] < 50
    ckpt = save_checkpoint(tmp_path / "net.pt", create_model("corr2d-s"))
    code, out, err = run_cli(capsys, *dataset_args(midd), "--checkpoint", ckpt, "--model", "corr2d-s", "--json")
    assert code == 0, err
    assert all(np.isfinite(v) for v in json.loads(out)["mean"].values())


@pytest.mark.parametrize("extra,message", [
    (["--model", "sgbm", "--protocol", "paper"], "unknown protocol 'paper'"),
    (["--model", "nonet"], "unknown model 'nonet'"),
    (["--model", "corr2d-s"], "has learned weights: give --checkpoint"),
    (["--model", "sgbm", "--model-args", "{bad"], "not valid JSON"),
    (["--model", "sgbm", "--benchmark", "sintel"], "unknown benchmark 'sintel'"),
    (["--predictions", "PREDS", "--model", "sgbm"], "not both"),
    ([], "--checkpoint C, --model sgbm or --predictions DIR"),
    (["--checkpoint", "MISSING.pt"], "does not exist"),
    (["--predictions", "PREDS"], "no prediction for sample 'Beta'"),
    (["--predictions", "SMALL"], "is 55x40, but sample 'Alpha' is 56x40"),
])
def test_bad_input_exits_2_with_a_clear_message(capsys, midd, tmp_path, extra, message):
    preds = tmp_path / "preds"
    write_pfm(preds / "Alpha.pfm", np.zeros((40, 56), np.float32))
    write_pfm(tmp_path / "small" / "Alpha.pfm", np.zeros((40, 55), np.float32))
    extra = [{"PREDS": preds, "SMALL": tmp_path / "small", "MISSING.pt": tmp_path / "none.pt"}.get(a, a) for a in extra]
    code, out, err = run_cli(capsys, *dataset_args(midd), *extra)
    assert code == 2 and out == ""
    assert message in err


def test_checkpoint_of_another_model_exits_2(capsys, midd, tmp_path):
    from stereo.models import create_model, save_checkpoint

    ckpt = save_checkpoint(tmp_path / "net.pt", create_model("corr2d-s"))
    code, _, err = run_cli(capsys, *dataset_args(midd), "--checkpoint", ckpt, "--model", "gwcnet")
    assert code == 2 and "holds model 'corr2d-s', not 'gwcnet'" in err


@pytest.mark.shared_data
def test_non_benchmark_format_needs_benchmark(capsys, shared_data):
    code, _, err = run_cli(capsys, "--format", "sceneflow", "--root", shared_data / "SceneFlow", "--model", "sgbm")
    assert code == 2 and "give --benchmark" in err


@pytest.mark.shared_data
def test_sgbm_then_its_saved_predictions_give_identical_json(capsys, shared_data, tmp_path):
    kitti = ["--format", "kitti15", "--root", shared_data / "KITTI2015", "--subset"]
    code, first, err = run_cli(capsys, *kitti, "--model", "sgbm", "--json", "--save-predictions", tmp_path)
    assert code == 0, err
    assert (tmp_path / "000046_10.pfm").is_file()
    code, second, err = run_cli(capsys, *kitti, "--predictions", tmp_path, "--json")
    assert code == 0, err
    assert json.loads(first) == json.loads(second)
    result = json.loads(first)
    assert result["benchmark"] == "kitti15" and result["metric"] == "d1" and 0 < result["value"] < 30


@pytest.mark.shared_data
def test_a_configured_name_brings_its_benchmark_and_the_configured_protocol(capsys, shared_data, tmp_path):
    from pathlib import Path

    from stereo.datasets import build_dataset

    kitti = build_dataset("kitti15", shared_data / "KITTI2015", subset=True)
    write_pfm(tmp_path / "000046_10.pfm", kitti[0]["disp"] + 4)
    config = Path(__file__).resolve().parents[1] / "experiments.yaml"
    code = main(["--config", str(config), "--set", f"benchmarks.K15.root={shared_data / 'KITTI2015'}",
                 "--set", "protocol=igev", "evaluate", "K15", "--subset", "--predictions", str(tmp_path), "--json"])
    out, err = capsys.readouterr()
    assert code == 0, err
    result = json.loads(out)
    assert (result["benchmark"], result["protocol"], result["metric"], result["value"]) == ("kitti15", "igev", "bad3", 100)
