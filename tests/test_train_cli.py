"""`orchestrate train`: one dataset by --format/--root or configured names, JSON output, resume, bad input → 2."""
from __future__ import annotations

import json

import pytest
import torch

from orchestrator.cli import main

from train_toys import one_torch_thread  # noqa: F401 (autouse fixture)

TINY = json.dumps({"max_disp": 32, "stem": 8, "feat": 16, "width": 8})


def common(out, iters=2):
    return ["--model", "corr2d-s", "--model-args", TINY, "--iters", str(iters), "--batch-size", "1",
            "--crop", "64x96", "--workers", "0", "--log-every", "1", "--out", str(out)]


@pytest.mark.shared_data
def test_train_one_real_dataset_then_rerun_resumes(shared_data, tmp_path, capsys):
    args = ["train", "--format", "middlebury", "--root", str(shared_data / "MiddEval3"), "--resolution", "Q",
            "--subset", "--json", "--checkpoint-every", "1"] + common(tmp_path / "run")
    assert main(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["iters"] == 2 and out["checkpoint"] == str(tmp_path / "run" / "final.pt")
    ckpt = torch.load(out["checkpoint"], weights_only=True)
    assert ckpt["model_name"] == "corr2d-s" and ckpt["config"]["crop"] == [64, 96]
    assert len((tmp_path / "run" / "log.jsonl").read_text().splitlines()) == 2
    mtime = (tmp_path / "run" / "final.pt").stat().st_mtime_ns
    assert main(args) == 0                                   # complete: returns the same checkpoint
    assert json.loads(capsys.readouterr().out) == out
    assert (tmp_path / "run" / "final.pt").stat().st_mtime_ns == mtime


@pytest.mark.shared_data
def test_train_configured_datasets_concatenated(shared_data, tmp_path, capsys):
    config = tmp_path / "exp.yaml"
    config.write_text(f"""
experiment: cli-test
model: {{name: corr2d-s}}
pretrain: {{checkpoint: sf.pt}}
train:
  - {{name: Moto, format: middlebury, root: {shared_data / 'MiddEval3'}, options: {{resolution: Q, subset: true}}}}
  - {{name: K15, format: kitti15, root: {shared_data / 'KITTI2015'}, options: {{subset: true}}}}
benchmarks:
  - {{name: KITTI15, format: kitti15, root: {shared_data / 'KITTI2015'}, benchmark: kitti15}}
schedule: {{finetune: {{iters: 1}}, mix: {{iters: 1}}}}
""")
    assert main(["--config", str(config), "train", "--datasets", "Moto,K15", "--json"] + common(tmp_path / "mix")) == 0
    assert json.loads(capsys.readouterr().out)["iters"] == 2
    assert main(["--config", str(config), "train", "--datasets", "Nope"] + common(tmp_path / "x")) == 2
    assert "Nope" in capsys.readouterr().err


@pytest.mark.parametrize("extra, message", [
    (["--model", "no-such-model"], "unknown model 'no-such-model'"),
    (["--model", "sgbm", "--model-args", "{}"], "no trainable parameters"),
    (["--crop", "64by96"], "--crop"),
    (["--model-args", "{not json"], "--model-args is not valid JSON"),
    (["--format", "middlebury"], "--format needs --root"),
    ([], "name the training data"),
])
def test_bad_input_exits_2_with_a_message(tmp_path, capsys, extra, message):
    assert main(["train"] + common(tmp_path / "bad") + extra) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "bad" / "final.pt").exists()
