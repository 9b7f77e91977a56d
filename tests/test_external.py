"""External trainers: a foreign training/prediction script driven through command templates, scored by our evaluator."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from orchestrator.demo.corpus import WRITERS
from orchestrator.running.external import (expand_command, run_external_predictions, run_external_training,
                                   write_train_list)
from stereo.datasets import build_dataset
from stereo.datasets.families.decoders import DECODERS
from stereo.datasets.mixing import concat
from stereo.datasets.synthetic import DisparityDistribution, SceneParams, render_scene
from stereo.errors import EvaluationError, StereoError, TrainingError
from stereo.evaluate import PredictionFolder, evaluate

EXAMPLE = str(Path(__file__).with_name("external_trainer_example.py"))
TRAIN = [sys.executable, EXAMPLE, "train", "--list", "{train_list}", "--meta", "{train_meta}", "--iters", "{iters}",
         "--out", "{out}", "--seed", "{seed}", "--init", "{init}"]
PREDICT = [sys.executable, EXAMPLE, "predict", "--images", "{images_list}", "--checkpoint", "{checkpoint}",
           "--out", "{pred_dir}"]


def _write(root: Path, fmt: str, count: int, seed: int, style: str = "outdoor", **scene) -> Path:
    params = SceneParams(disparity=DisparityDistribution(1.0, 30.0, 9.0, 7.0), height=32, width=64, style=style,
                         **scene)
    for i in range(count):
        WRITERS[fmt](root, i, render_scene(params, [seed, i]), params)
    return root


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    base = tmp_path_factory.mktemp("external")
    kitti = build_dataset("kitti15", _write(base / "kitti", "kitti15", 3, 1, gt_density=0.3, gt_top=0.3),
                          name="kitti-like", subset=True)
    tartan = build_dataset("tartanair", _write(base / "tartan", "tartanair", 2, 2, style="indoor"), name="tartan-like")
    return base, kitti, tartan


def _pooled_mean(*datasets) -> float:
    values = [ds[i]["disp"][ds[i]["valid"] & (ds[i]["disp"] < 192)] for ds in datasets for i in range(len(ds))]
    return float(np.concatenate(values).astype(np.float64).mean())


def test_train_list_points_at_native_files_or_converted_ground_truth(data, tmp_path):
    _, kitti, tartan = data
    list_path, meta_path = write_train_list(concat([kitti, tartan]), tmp_path, iters=5, seed=3, init=None)
    meta = json.loads(meta_path.read_text())
    lines = list_path.read_text().splitlines()
    assert meta["samples"] == len(lines) == 5 and meta["iters"] == 5 and meta["seed"] == 3
    g_kitti, g_tartan = meta["groups"]
    assert (g_kitti["decoder"], g_kitti["scale"], g_kitti["converted"]) == ("kitti", 256.0, False)
    assert (g_tartan["decoder"], g_tartan["converted"]) == ("pfm", True)  # depth maps: converted once to PFM
    assert lines[0].split()[2] == str(kitti.files[0].disp.resolve())
    assert Path(lines[3].split()[2]).is_relative_to(tmp_path / "train_gt")
    for group, ds in ((g_kitti, kitti), (g_tartan, tartan)):
        for k in range(group["count"]):
            left, right, disp = lines[group["first_line"] - 1 + k].split()
            assert left == str(ds.files[k].left.resolve()) and right == str(ds.files[k].right.resolve())
            decoded, valid = DECODERS[group["decoder"]](Path(disp), group["scale"])
            np.testing.assert_array_equal(valid, ds[k]["valid"])
            np.testing.assert_allclose(decoded[valid], ds[k]["disp"][valid], atol=1e-5)


def test_external_training_and_predictions_are_scored_by_our_evaluator(data, tmp_path):
    _, kitti, tartan = data
    model = {"name": "example", "train_command": TRAIN, "predict_command": PREDICT}
    ckpt = run_external_training(model, concat([kitti, tartan]), None, 12, tmp_path / "run1", seed=4)
    state = json.loads(ckpt.read_text())
    expected = _pooled_mean(kitti, tartan)  # computed from our loaders, independently of the external script
    assert state["disparity"] == pytest.approx(expected, rel=1e-6)
    assert (state["iters"], state["seed"], state["init_disparity"]) == (12, 4, None)
    log = (tmp_path / "run1" / "external_train.log").read_text()
    assert "iter 12/12" in log and "read 3 samples of kitti-like (kitti / 256)" in log

    # fine-tune from that checkpoint on one set; the checkpoint is named through OUT/CHECKPOINT
    pointer_model = {**model, "train_command": TRAIN + ["--pointer"]}
    ckpt2 = run_external_training(pointer_model, kitti, ckpt, 3, tmp_path / "run2", seed=0)
    assert ckpt2.name == "final.json"
    assert json.loads(ckpt2.read_text())["disparity"] == pytest.approx(0.5 * (_pooled_mean(kitti) + expected))

    pred_dir = run_external_predictions(model, ckpt, kitti, tmp_path / "eval" / "preds")
    result = evaluate(PredictionFolder(pred_dir), kitti, "kitti15")
    c = state["disparity"]
    per_image = [float(np.abs(kitti[i]["disp"][m] - c).mean())
                 for i in range(len(kitti)) if (m := kitti[i]["valid"] & (kitti[i]["disp"] < 192)).any()]
    assert result.mean["epe"] == pytest.approx(np.mean(per_image), rel=1e-4)
    assert (tmp_path / "eval" / "preds_images.txt").read_text().split()[0] == kitti.files[0].name


def test_a_failing_train_command_raises_with_the_log_tail(data, tmp_path):
    _, kitti, _ = data
    crash = [sys.executable, "-c", "import sys; print('loss exploded at iter 7'); sys.exit(3)"]
    with pytest.raises(TrainingError) as err:
        run_external_training({"train_command": crash}, kitti, None, 5, tmp_path, seed=0)
    message = str(err.value)
    assert "exit status 3" in message and "loss exploded at iter 7" in message
    assert str(tmp_path / "external_train.log") in message
    killed = [sys.executable, "-c", "import os, signal; os.kill(os.getpid(), signal.SIGKILL)"]
    with pytest.raises(TrainingError, match="killed by signal 9"):
        run_external_training({"train_command": killed}, kitti, None, 5, tmp_path)
    with pytest.raises(TrainingError, match="cannot start"):
        run_external_training({"train_command": [str(tmp_path / "no-such-trainer")]}, kitti, None, 5, tmp_path)
    silent = [sys.executable, "-c", "print('done')"]
    with pytest.raises(TrainingError, match="left no checkpoint"):
        run_external_training({"train_command": silent}, kitti, None, 5, tmp_path)


def test_missing_predictions_and_bad_templates_are_named(data, tmp_path):
    _, kitti, _ = data
    lazy = {"predict_command": [sys.executable, "-c", "print('nothing to see')"]}
    with pytest.raises(EvaluationError, match=r"no prediction for 3 of 3 samples .*000000_10"):
        run_external_predictions(lazy, None, kitti, tmp_path / "preds")
    with pytest.raises(StereoError, match=r"unknown placeholder \{bogus\}"):
        expand_command(["train", "--x", "{bogus}"], {"iters": 1}, "train_command")
    assert expand_command(["--init={init}", "{{literal}}", "{iters}"], {"init": None, "iters": 7}, "train_command") \
        == ["--init=", "{literal}", "7"]
    with pytest.raises(StereoError, match="list of arguments"):
        expand_command("python train.py", {}, "train_command")
