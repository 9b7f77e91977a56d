"""The recipe's trainer options: gradient clipping by value or by norm, and a model's own optimizer groups."""
from __future__ import annotations

import json

import pytest
import torch

from stereo.errors import TrainingError
from stereo.train import TrainConfig, clip_gradients, optimizer_step, parameter_groups, train

from train_toys import GroupedTiny, one_torch_thread, shift_and_gain, synthetic_dataset  # noqa: F401


def _params_with_grads(*grads):
    out = []
    for g in grads:
        p = torch.nn.Parameter(torch.zeros(len(g)))
        p.grad = torch.tensor(g, dtype=torch.float32)
        out.append(p)
    return out


def test_clip_by_value_clamps_each_element():
    params = _params_with_grads([0.5, -0.05, -3.0], [0.1, 0.2])
    clip_gradients(params, "value", clip_value=0.1)
    assert params[0].grad.tolist() == pytest.approx([0.1, -0.05, -0.1])
    assert params[1].grad.tolist() == pytest.approx([0.1, 0.1])


def test_clip_by_norm_rescales_the_total_norm():
    params = _params_with_grads([3.0, 0.0], [0.0, 4.0])       # total 2-norm 5 → scaled by 1/5
    clip_gradients(params, "norm", max_norm=1.0)
    assert params[0].grad.tolist() == pytest.approx([0.6, 0.0], abs=1e-6)
    assert params[1].grad.tolist() == pytest.approx([0.0, 0.8], abs=1e-6)
    small = _params_with_grads([0.3, 0.4])                     # norm 0.5 < 1: untouched
    clip_gradients(small, "norm", max_norm=1.0)
    assert small[0].grad.tolist() == pytest.approx([0.3, 0.4])
    none = _params_with_grads([30.0])
    clip_gradients(none, "none")
    assert none[0].grad.tolist() == [30.0]


@pytest.mark.parametrize("mode,expected", [("value", [-0.1, -0.1]), ("norm", [-0.6, -0.8])])
def test_optimizer_step_applies_the_configured_clipping(mode, expected):
    w = torch.nn.Parameter(torch.zeros(2))
    model = torch.nn.Module()
    model.w = w
    optimizer = torch.optim.SGD([w], lr=1.0)
    loss = (w * torch.tensor([3.0, 4.0])).sum()                # gradient (3, 4): by value (0.1, 0.1), by norm (0.6, 0.8)
    optimizer_step(loss, model, optimizer, torch.amp.GradScaler("cuda", enabled=False), clip_value=0.1,
                   clip_mode=mode, max_norm=1.0)
    assert w.detach().tolist() == pytest.approx(expected, abs=1e-6)


def test_bad_clip_mode_is_refused_before_training(tmp_path):
    config = TrainConfig(model="train_toys:tiny_stereo", model_args={"max_disp": 8}, iters=1, batch_size=1,
                         crop=(16, 32), workers=0, clip_mode="elementwise")
    with pytest.raises(TrainingError, match="clip_mode"):
        train(config, synthetic_dataset(1, 16, 32, 8), tmp_path, transform=shift_and_gain)
    assert not (tmp_path / "final.pt").exists()


def test_model_param_groups_reach_the_optimizer(tmp_path):
    config = TrainConfig(model="train_toys:grouped_tiny", model_args={"max_disp": 8, "backbone_scale": 0.25},
                         iters=2, batch_size=1, crop=(16, 32), lr=1e-3, weight_decay=1e-5, workers=0,
                         checkpoint_every=0, clip_mode="norm")
    train(config, synthetic_dataset(2, 16, 32, 8), tmp_path, transform=shift_and_gain)
    groups = torch.load(tmp_path / "final.pt", weights_only=True)["optimizer"]["param_groups"]
    assert [g["max_lr"] for g in groups] == pytest.approx([2.5e-4, 1e-3])   # OneCycle peaks per group
    assert [g["weight_decay"] for g in groups] == [0.0, 1e-5]
    model = GroupedTiny(max_disp=8)
    assert [len(g["params"]) for g in groups] == [len(list(model.features.parameters())),
                                                  len(list(model.refine.parameters()))]


def test_models_without_groups_get_one_group_and_incomplete_groups_are_refused():
    plain = torch.nn.Linear(2, 2)
    (group,) = parameter_groups(plain, 1e-3, 1e-5)
    assert len(group["params"]) == 2 and "lr" not in group     # the optimizer's own lr and weight decay apply
    with pytest.raises(TrainingError, match="leaves trainable parameters out: refine"):
        parameter_groups(GroupedTiny(max_disp=8, drop=True), 1e-3, 1e-5)


@pytest.mark.shared_data
def test_train_command_clips_as_asked(shared_data, tmp_path, capsys):
    from orchestrator.cli import main

    args = ["train", "--format", "middlebury", "--root", str(shared_data / "MiddEval3"), "--resolution", "Q",
            "--subset", "--model", "train_toys:tiny_stereo", "--model-args", '{"max_disp": 8}', "--iters", "1",
            "--batch-size", "1", "--crop", "32x48", "--workers", "0", "--json"]
    assert main(args + ["--clip", "norm", "--clip-max", "2.5", "--out", str(tmp_path / "norm")]) == 0
    saved = torch.load(json.loads(capsys.readouterr().out)["checkpoint"], weights_only=True)["config"]
    assert (saved["clip_mode"], saved["max_norm"], saved["clip_value"]) == ("norm", 2.5, 0.1)
    assert main(args + ["--clip", "none", "--clip-max", "1", "--out", str(tmp_path / "bad")]) == 2
    assert "--clip-max needs --clip value or --clip norm" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()
