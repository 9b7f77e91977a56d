"""Model registry, plug-in loading, the built-in networks' contract, the default loss, SGBM and checkpoints."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from stereo.errors import ModelError
from stereo.models import create_model, list_models, load_model, save_checkpoint
from stereo.models.layers import convex_upsample, correlation_volume, groupwise_correlation_volume, soft_argmin
from stereo.models.loss import sequence_loss
from stereo.models.sgbm import fill_invalid_rows
from stereo.transforms import normalize

from train_toys import one_torch_thread, synthetic_dataset  # noqa: F401 (autouse fixture)

TINY = {
    "corr2d-s": dict(max_disp=32, stem=8, feat=16, width=8),
    "corr2d-l": dict(max_disp=32, stem=8, feat=16, width=8),
    "gwcnet": dict(max_disp=32, base=8, groups=8, volume_channels=8, hourglasses=1),
}


def test_registry_lists_builtin_models_with_descriptions():
    models = list_models()
    for name in ("sgbm", "corr2d-s", "corr2d-l", "gwcnet"):
        assert name in models and models[name]
    assert list(models) == sorted(models)


def test_unknown_model_names_the_known_ones():
    with pytest.raises(ModelError, match=r"unknown model 'nope'.*corr2d-s"):
        create_model("nope")


def test_bad_arguments_are_model_errors():
    with pytest.raises(ModelError, match="bad arguments"):
        create_model("corr2d-s", colour="red")
    with pytest.raises(ModelError, match="multiple of 4"):
        create_model("corr2d-s", max_disp=30)


def test_plugin_by_import_path_and_target_spelling():
    a = create_model("train_toys:tiny_stereo", max_disp=8)
    b = create_model("target", target="train_toys:tiny_stereo", max_disp=8)
    assert a.model_name == b.model_name == "train_toys:tiny_stereo"
    assert a.model_args == b.model_args == {"max_disp": 8}
    assert a.max_disp == 8
    x = torch.zeros(1, 3, 8, 12)
    assert a.eval()(x, x).shape == (1, 1, 8, 12)


@pytest.mark.parametrize("path, message", [
    ("no_such_module_xyz:Net", "cannot import module"),
    ("train_toys:NoSuchThing", "has no attribute"),
    ("train_toys:not_a_module", "not a torch.nn.Module"),
])
def test_bad_plugins_are_model_errors(path, message):
    with pytest.raises(ModelError, match=message):
        create_model(path)


@pytest.mark.parametrize("name", sorted(TINY))
def test_networks_honour_the_contract_at_odd_sizes(name):
    torch.manual_seed(0)
    model = create_model(name, **TINY[name])
    left, right = torch.randn(2, 3, 45, 70), torch.randn(2, 3, 45, 70)
    model.train()
    out = model(left, right)
    assert isinstance(out, list) and len(out) == len(model.loss_weights)
    assert all(o.shape == (2, 1, 45, 70) for o in out)
    loss = sequence_loss(out, torch.full((2, 1, 45, 70), 5.0), torch.ones(2, 1, 45, 70, dtype=torch.bool),
                         weights=model.loss_weights)
    loss.backward()
    assert all(p.grad is not None for p in model.parameters() if p.requires_grad)
    model.eval()
    with torch.no_grad():
        pred = model(left, right)
    assert pred.shape == (2, 1, 45, 70)
    assert torch.isfinite(pred).all() and pred.min() >= 0 and pred.max() <= model.max_disp


def test_sequence_loss_by_hand():
    gt = torch.tensor([[[[1.0, 4.0, 0.0, 300.0]]]])          # 0 and 300 are unsupervised (max_disp 192)
    valid = torch.tensor([[[[True, True, True, True]]]])
    p1 = torch.tensor([[[[1.5, 7.0, 9.0, 9.0]]]])            # errors 0.5 (→ 0.125), 3 (→ 2.5)
    p2 = torch.tensor([[[[1.0, 4.0, 9.0, 9.0]]]])            # zero error
    # pytest.approx's default rel 1e-6: float32 sums of a few dyadic values (exact or within one rounding)
    assert sequence_loss(p1, gt, valid).item() == pytest.approx((0.125 + 2.5) / 2)
    assert sequence_loss([p1, p2], gt, valid, weights=[0.5, 1.0]).item() == pytest.approx(0.5 * 1.3125)
    assert sequence_loss([p1, p2], gt, valid).item() == pytest.approx(0.9 * 1.3125)   # gamma^(n-1-i)
    valid[..., 1] = False
    assert sequence_loss(p1, gt, valid).item() == pytest.approx(0.125)
    assert sequence_loss(p1, gt, torch.zeros_like(valid)).item() == 0.0     # exact: nothing supervised


def test_cost_volumes_and_regression_by_hand():
    left = torch.arange(2 * 4 * 5, dtype=torch.float32).view(1, 2, 4, 5)
    right = torch.ones(1, 2, 4, 5) * 2
    vol = correlation_volume(left, right, 3)
    # approx (rel 1e-6) for the float32 means of small integers; exact zeros where nothing is summed
    assert vol[0, 2, 1, 3].item() == pytest.approx((left[0, 0, 1, 3] * 2 + left[0, 1, 1, 3] * 2).item() / 2)
    assert vol[0, 2, :, :2].abs().sum() == 0                 # x - d outside the right image
    gwc = groupwise_correlation_volume(left, right, 3, groups=2)
    assert gwc[0, 1, 2, 1, 3].item() == pytest.approx(left[0, 1, 1, 3].item() * 2)
    cost = torch.tensor([0.0, 0.0, 100.0, 0.0]).view(1, 4, 1, 1)
    assert soft_argmin(cost).item() == pytest.approx(2.0)
    flat = torch.full((1, 1, 3, 4), 7.0)
    up = convex_upsample(flat, torch.randn(1, 9 * 16, 3, 4), 4)
    # allclose's defaults (rtol 1e-5, atol 1e-8): a convex combination of equal values differs by rounding only
    assert up.shape == (1, 1, 12, 16) and torch.allclose(up, torch.full_like(up, 7.0))


def test_fill_invalid_rows_takes_the_farther_neighbour():
    disp = np.array([[0, 5, 0, 0, 2, 0], [0, 0, 0, 0, 0, 0]], np.float32)
    valid = disp > 0
    out = fill_invalid_rows(disp, valid)
    np.testing.assert_array_equal(out[0], [5, 5, 2, 2, 2, 2])    # exact: values are copied, not computed
    np.testing.assert_array_equal(out[1], [0, 0, 0, 0, 0, 0])    # no valid pixel in the row


def test_sgbm_recovers_synthetic_disparity():
    sample = synthetic_dataset(1, 96, 160, 32)[0]
    model = create_model("sgbm", max_disp=32, block_size=5)
    assert not any(True for _ in model.parameters())
    pred = model(normalize(sample["left"]), normalize(sample["right"]))
    assert pred.shape == (1, 1, 96, 160) and pred.dtype == torch.float32
    err = (pred[0, 0].numpy() - sample["disp"])[:, 40:]         # leave out the left border SGBM cannot match
    assert np.mean(np.abs(err) > 1) < 0.10


@pytest.mark.shared_data
def test_sgbm_on_middlebury_motorcycle(shared_data):
    import cv2
    from stereo.io import read_pfm
    scene = shared_data / "MiddEval3" / "trainingQ" / "Motorcycle"
    left = cv2.imread(str(scene / "im0.png"))[:, :, ::-1].copy()
    right = cv2.imread(str(scene / "im1.png"))[:, :, ::-1].copy()
    gt = read_pfm(scene / "disp0GT.pfm")
    mask = (cv2.imread(str(scene / "mask0nocc.png"), 0) == 255) & np.isfinite(gt) & (gt > 0) & (gt < 192)
    pred = create_model("sgbm", max_disp=96)(normalize(left), normalize(right))[0, 0].numpy()
    bad2 = np.mean(np.abs(pred - gt)[mask] > 2) * 100
    assert np.isfinite(pred).all() and bad2 < 15, bad2


def test_checkpoint_round_trip(tmp_path):
    torch.manual_seed(1)
    model = create_model("corr2d-s", **TINY["corr2d-s"]).eval()
    path = save_checkpoint(tmp_path / "m.pt", model, extra_info="kept")
    loaded = load_model(path)
    assert loaded.model_name == "corr2d-s" and loaded.model_args == TINY["corr2d-s"]
    assert not loaded.training
    x = torch.randn(1, 3, 32, 64)
    with torch.no_grad():
        assert torch.equal(model(x, x), loaded(x, x))     # exact: the same weights, ops and input in one process
    assert torch.load(path, weights_only=True)["extra_info"] == "kept"
    assert not list(tmp_path.glob("*.tmp"))
    with pytest.raises(ModelError, match="holds model 'corr2d-s', not 'gwcnet'"):
        load_model(path, model_name="gwcnet")


def test_bad_checkpoints_are_model_errors(tmp_path):
    with pytest.raises(ModelError, match="does not exist"):
        load_model(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint at all")
    with pytest.raises(ModelError, match="cannot be read"):
        load_model(tmp_path / "junk.pt")
    torch.save({"epoch": 3, "notes": "no tensors"}, tmp_path / "foreign.pt")
    with pytest.raises(ModelError, match=r"foreign.pt holds no model weights in a known layout.*\['epoch', 'notes'\]"):
        load_model(tmp_path / "foreign.pt", model_name="corr2d-s")
    torch.save({"weights": torch.zeros(1)}, tmp_path / "bare.pt")
    with pytest.raises(ModelError, match=r"bare.pt \(state_dict layout\) does not say which model"):
        load_model(tmp_path / "bare.pt")
    small = create_model("corr2d-s", **TINY["corr2d-s"])
    state = small.state_dict()
    state.pop(next(iter(state)))
    torch.save({"model_name": "corr2d-s", "model_args": {**TINY["corr2d-s"], "feat": 24},
                "model_state": state}, tmp_path / "mismatch.pt")
    with pytest.raises(ModelError, match=r"does not match model 'corr2d-s'.*missing keys.*shape mismatches"):
        load_model(tmp_path / "mismatch.pt")
