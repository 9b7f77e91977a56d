"""NMRF-SwinT (`nmrf-swint`) against OpenStereo's facts: the state-dict manifest and upstream's disparities under
the deterministic weight rule (../shared/reference/openstereo-weights)."""
from __future__ import annotations

import pytest
import torch

from openstereo_reference import (REFERENCE, apply_rule, difference, manifest, manifest_entries, meets_nmrf_mark,
                                  reference_inputs, reference_output, rule_state_dict, state_dict_entries,
                                  write_reference_crop)
from conftest import require
from stereo.errors import ModelError
from stereo.models import create_model, load_weights

STEM = "nmrf_swint"


@pytest.fixture(scope="module")
def model():
    require(REFERENCE.is_dir(), f"OpenStereo reference facts at {REFERENCE}")
    return create_model("nmrf-swint")


def test_state_dict_is_upstreams(model):
    assert state_dict_entries(model) == manifest_entries(STEM)
    facts = manifest(STEM)
    assert sum(p.numel() for p in model.parameters()) == facts["total_parameter_count"] == 32_548_116
    assert [k for k, _ in model.named_buffers()] == facts["buffer_keys"]


def test_reference_disparity_meets_the_pass_mark(model):
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        net = apply_rule(model, STEM).eval()
        left, right = reference_inputs()
        with torch.no_grad():
            pred = net(left, right)
    finally:
        torch.set_num_threads(threads)
    assert pred.shape == (1, 1, 256, 512) and pred.dtype == torch.float32
    d = difference(pred[0, 0].numpy(), reference_output(STEM))
    # the revised mark (NMRF_MARK): float32 across CPU types (AVX-512 vs AVX2) moves isolated pixels, not the bulk
    assert meets_nmrf_mark(d), d


def test_eval_accepts_any_size_and_crops_back(model):
    net = model.eval()
    g = torch.Generator().manual_seed(0)
    left, right = torch.randn(1, 3, 70, 100, generator=g), torch.randn(1, 3, 70, 100, generator=g)
    with torch.no_grad():
        out = net(left, right)
        padded = net.predict(torch.nn.functional.pad(left, (0, 28, 0, 26), mode="replicate"),
                             torch.nn.functional.pad(right, (0, 28, 0, 26), mode="replicate"))["disp"]
    assert out.shape == (1, 1, 70, 100)
    # eval pads right/bottom by replication to /32 itself: the same as padding by hand and cropping. Exact, no
    # tolerance: both calls run the same operations on the same padded tensor in one process.
    assert torch.equal(out[0, 0], padded[0, :70, :100])


def test_wrong_state_dict_is_refused_naming_keys(model):
    state = {k: v.clone() for k, v in model.state_dict().items()}
    state["dpn.mlp.0.weight"] = torch.zeros(8, 4, 3)
    del state["refine_head.layers.2.bias"]
    state["backbone.extra"] = torch.zeros(1)
    with pytest.raises(ModelError, match=r"refine_head\.layers\.2\.bias.*backbone\.extra.*dpn\.mlp\.0\.weight"):
        load_weights(model, state, source="test state")


def _openstereo_file(path, model):
    """The rule weights as OpenStereo's trainer saves them, here under DDP's `module.` prefix."""
    state = {f"module.{k}": v for k, v in rule_state_dict(model, STEM).items()}
    torch.save({"epoch": 89, "model_state": state, "optimizer_state": {}, "scheduler_state": {},
                "scaler_state": None}, path)
    return path


@pytest.mark.slow
@pytest.mark.shared_data
def test_reference_crop_through_orchestrate_evaluate(shared_data, tmp_path, model, capsys):
    from orchestrator.cli import main
    from stereo.io import read_pfm
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        root = write_reference_crop(shared_data, tmp_path / "data")
        ckpt = _openstereo_file(tmp_path / "checkpoint_epoch_89.pth", model)
        preds = tmp_path / "preds"
        code = main(["evaluate", "--format", "middlebury", "--root", str(root), "--resolution", "Q", "--subset",
                     "--checkpoint", str(ckpt), "--model", "nmrf-swint", "--device", "cpu",
                     "--save-predictions", str(preds), "--json"])
    finally:
        torch.set_num_threads(threads)
    assert code == 0, capsys.readouterr().err
    d = difference(read_pfm(preds / "Motorcycle.pfm"), reference_output(STEM))
    assert meets_nmrf_mark(d), d          # the same revised mark as above: the CLI path must not add error

    # a wrongly shaped entry: refused naming the file and the key, exit 2, nothing predicted
    state = torch.load(ckpt, weights_only=True)
    state["model_state"]["module.infer_score_head.weight"] = torch.zeros(32, 128)
    bad = tmp_path / "bad.pth"
    torch.save(state, bad)
    code = main(["evaluate", "--format", "middlebury", "--root", str(root), "--resolution", "Q", "--subset",
                 "--checkpoint", str(bad), "--model", "nmrf-swint", "--device", "cpu",
                 "--save-predictions", str(tmp_path / "bad_preds"), "--json"])
    err = capsys.readouterr().err
    assert code == 2 and "bad.pth" in err and "infer_score_head.weight (32, 128) vs model (64, 128)" in err, err
    assert not (tmp_path / "bad_preds").exists()
