"""LightStereo S/M/L/LX against OpenStereo's reference: state-dict entries, outputs under the weight rule, the
loss, the padding contract, and timm without torchvision."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from conftest import REPO, require
from openstereo_reference import (REFERENCE, apply_rule, difference, manifest, manifest_entries, reference_inputs,
                                  reference_output, state_dict_entries, write_reference_crop)
from stereo.errors import ModelError
from stereo.models import create_model
from train_toys import one_torch_thread  # noqa: F401 (autouse fixture)

VARIANTS = {"lightstereo-s": "lightstereo_s", "lightstereo-m": "lightstereo_m", "lightstereo-l": "lightstereo_l",
            "lightstereo-lx": "lightstereo_lx"}
# The README's pass marks for LightStereo (px): about 4× the worst max and 3× the worst mean self-variation of
# upstream itself (2 threads, oneDNN off, 1e-6 input noise), so they hold on any CPU (AVX2 or AVX-512) and thread
# count, while a wrong layer moves the output by far more than 1e-2 px.
MAX_MARK, MEAN_MARK = 1e-2, 5e-4


@pytest.fixture(scope="module", autouse=True)
def reference_present():
    require(REFERENCE.is_dir(), f"OpenStereo reference files at {REFERENCE}")


@pytest.mark.parametrize("name", list(VARIANTS))
def test_state_dict_is_upstreams_and_outputs_meet_the_pass_marks(name):
    stem = VARIANTS[name]
    model = create_model(name)
    facts = manifest(stem)
    assert state_dict_entries(model) == manifest_entries(stem)      # names, shapes, dtypes, order
    assert sum(p.numel() for p in model.parameters()) == facts["total_parameter_count"]
    apply_rule(model, stem).eval()
    left, right = reference_inputs()
    with torch.no_grad():
        pred = model(left, right)
    assert pred.shape == (1, 1, 256, 512)
    diff = difference(pred.numpy(), reference_output(stem))
    assert diff["max"] <= MAX_MARK and diff["mean"] <= MEAN_MARK, diff


def test_any_input_size_is_padded_inside_and_cropped_back():
    model = create_model("lightstereo-s").eval()
    left, right = reference_inputs()
    crop_l, crop_r = left[..., :200, :300], right[..., :200, :300]
    with torch.no_grad():
        out = model(crop_l, crop_r)
        padded = model(F.pad(crop_l, (0, 20, 0, 24), mode="replicate"), F.pad(crop_r, (0, 20, 0, 24), mode="replicate"))
    assert out.shape == (1, 1, 200, 300)
    # exact: the same replicate padding to 224×320, cropped back; one process, the same ops on the same tensor
    assert torch.equal(out, padded[..., :200, :300])


def test_training_output_and_upstreams_loss():
    torch.manual_seed(0)
    model = create_model("lightstereo-s").train()
    left, right = reference_inputs()
    left, right = left[..., :64, :128], right[..., :64, :128]
    disp_4, disp_pred = model(left, right)
    assert disp_4.shape == disp_pred.shape == (1, 1, 64, 128)
    gt = torch.linspace(-5.0, 250.0, 64 * 128).reshape(1, 1, 64, 128)    # some pixels outside (0, 192)
    valid = torch.ones_like(gt, dtype=torch.bool)
    valid[..., :8, :] = False
    loss = model.loss([disp_4, disp_pred], gt, valid)
    keep = valid & (gt > 0) & (gt < 192)
    def smooth_l1(a):                                             # by hand: 0.5 d² below 1 px, |d| − 0.5 above
        d = (a - gt)[keep].abs().double()
        return torch.where(d < 1, 0.5 * d * d, d - 0.5).mean()
    expected = smooth_l1(disp_pred.detach()) + 0.3 * smooth_l1(disp_4.detach())
    # rel 1e-5: the model sums in float32 (≈1e-7 relative per op over 8k pixels), the check in float64
    assert float(loss.detach()) == pytest.approx(float(expected), rel=1e-5)
    loss.backward()
    assert all(p.grad is not None for p in model.parameters())
    nothing = model.loss([disp_4, disp_pred], torch.zeros_like(gt), valid)
    assert float(nothing) == 0.0 and nothing.requires_grad       # exact: no pixel supervised, nothing summed


def test_bad_arguments_and_backbone_weights(tmp_path):
    with pytest.raises(ModelError, match="max_disp must be 192"):
        create_model("lightstereo-s", max_disp=96)
    from stereo.models.timm_import import import_timm
    timm = import_timm()
    trunk = timm.create_model("mobilenetv2_100", pretrained=False)
    torch.manual_seed(3)
    for p in trunk.parameters():
        p.data.normal_()
    good = tmp_path / "mobilenetv2_100.pth"
    torch.save(trunk.state_dict(), good)                 # a timm ImageNet file: head entries included
    model = create_model("lightstereo-s", pretrained_backbone=str(good))
    # exact: loading copies tensors, no arithmetic
    assert torch.equal(model.backbone.conv_stem.weight, trunk.conv_stem.weight)
    assert torch.equal(model.backbone.block4[0].conv_pwl.weight, trunk.blocks[5][0].conv_pwl.weight)
    from stereo.models import load_model, save_checkpoint
    saved = save_checkpoint(tmp_path / "s.pt", model)
    good.unlink()                          # a checkpoint's weights replace the backbone's: the file is not needed
    assert torch.equal(load_model(saved).backbone.conv_stem.weight, trunk.conv_stem.weight)
    effnet = timm.create_model("efficientnetv2_rw_s", pretrained=False, features_only=True)
    bad = tmp_path / "effnet.pth"
    torch.save(effnet.state_dict(), bad)
    with pytest.raises(ModelError, match=r"ImageNet weights .*effnet.pth do not fit timm mobilenetv2_100: .*"
                                         r"unexpected keys.*shape mismatches \(conv_stem.weight"):
        create_model("lightstereo-s", pretrained_backbone=str(bad))


def _python(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120,
                          env={"PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"})


def test_timm_imports_without_torchvision_and_placeholders_say_so():
    result = _python(
        "import importlib.util, sys\n"
        "assert importlib.util.find_spec('torchvision') is None, 'this test needs a machine without torchvision'\n"
        "from stereo.models.timm_import import import_timm\n"
        "timm = import_timm()\n"
        "from timm.layers import create_norm\n"
        "try:\n"
        "    create_norm.FrozenBatchNorm2d(3)\n"
        "except ImportError as exc:\n"
        "    print('refused:', exc)\n"
        "print('afterwards:', importlib.util.find_spec('torchvision'), 'torchvision' in sys.modules)\n"
        "print(type(timm.create_model('mobilenetv2_100', pretrained=False)).__name__)\n")
    if "needs a machine without torchvision" in result.stderr:
        pytest.skip("torchvision is installed here: timm imports it directly")
    assert result.returncode == 0, result.stderr
    assert "refused: torchvision.ops.misc.FrozenBatchNorm2d needs torchvision, which is not installed" in result.stdout
    # the placeholders served timm's import only: the rest of the process still sees no torchvision
    assert "afterwards: None False" in result.stdout
    assert "EfficientNet" in result.stdout


def test_timm_leaves_transformers_seeing_no_torchvision():
    result = _python("from stereo.models import create_model\n"
                     "create_model('lightstereo-s')\n"
                     "from transformers.utils import is_torchvision_available\n"
                     "print('torchvision available:', is_torchvision_available())\n")
    if result.returncode != 0 and "No module named 'transformers'" in result.stderr:
        pytest.skip("transformers (the hf extra) is not installed")
    assert result.returncode == 0, result.stderr
    assert "torchvision available: False" in result.stdout


def test_missing_timm_is_a_model_error_saying_how_to_install_it():
    result = _python("import sys; sys.modules['timm'] = None\n"
                     "from stereo.models import create_model\n"
                     "create_model('lightstereo-s')\n")
    assert result.returncode == 1
    assert "ModelError: this model needs the timm package: pip install --no-deps timm" in result.stderr


# --- the user's path: an OpenStereo checkpoint file → `orchestrate evaluate` / the jobs of pretrain.checkpoint ---

@pytest.fixture(scope="module")
def openstereo_checkpoint(tmp_path_factory):
    """LightStereo-S's rule weights saved the way OpenStereo's trainer saves them."""
    from openstereo_reference import rule_state_dict
    path = tmp_path_factory.mktemp("ckpt") / "checkpoint_epoch_89.pth"
    state = rule_state_dict(create_model("lightstereo-s"), "lightstereo_s")
    torch.save({"epoch": 89, "model_state": state, "optimizer_state": {}, "scheduler_state": {},
                "scaler_state": None}, path)
    return path


@pytest.mark.shared_data
def test_reference_crop_through_orchestrate_evaluate(shared_data, tmp_path, openstereo_checkpoint, capsys):
    from orchestrator.cli import main
    from stereo.io import read_image, read_pfm
    from stereo.transforms import normalize
    root = write_reference_crop(shared_data, tmp_path / "data")
    left, _ = reference_inputs()
    # exact: the same float32 ops in the same order as the README's normalisation (PNG round trip is lossless)
    assert torch.equal(normalize(read_image(root / "trainingQ" / "Motorcycle" / "im0.png")), left)
    preds = tmp_path / "preds"
    code = main(["evaluate", "--format", "middlebury", "--root", str(root), "--resolution", "Q", "--subset",
                 "--checkpoint", str(openstereo_checkpoint), "--model", "lightstereo-s", "--device", "cpu",
                 "--save-predictions", str(preds), "--json"])
    assert code == 0, capsys.readouterr().err
    diff = difference(read_pfm(preds / "Motorcycle.pfm"), reference_output("lightstereo_s"))
    assert diff["max"] <= MAX_MARK and diff["mean"] <= MEAN_MARK, diff


@pytest.mark.shared_data
def test_pretrain_checkpoint_feeds_evaluation_jobs_with_the_configured_model(shared_data, tmp_path,
                                                                             openstereo_checkpoint):
    from orchestrator.running.jobs import run_node
    from stereo.io import read_pfm
    root = write_reference_crop(shared_data, tmp_path / "data")
    spec = {"kind": "evaluate", "model": {"name": "lightstereo-s", "args": {}}, "model_node": "pretrain:SF",
            "inputs": {"pretrain:SF": {"checkpoint": str(openstereo_checkpoint), "iters": 0}},
            "dataset": {"name": "Midd", "format": "middlebury", "root": str(root),
                        "options": {"resolution": "Q", "subset": True}},
            "benchmark": "middlebury", "protocol": "stereo-anything", "save_predictions": True}
    out = run_node(spec, tmp_path / "run")
    diff = difference(read_pfm(out["evaluation"]["predictions"]["Motorcycle"]), reference_output("lightstereo_s"))
    assert diff["max"] <= MAX_MARK and diff["mean"] <= MEAN_MARK, diff
    spec["model"] = {"name": "lightstereo-m", "args": {}}          # the configured model is another variant
    with pytest.raises(ModelError, match=r"checkpoint_epoch_89.pth \(openstereo layout\) does not match model "
                                         r"'lightstereo-m'"):
        run_node(spec, tmp_path / "run2")


@pytest.mark.slow
@pytest.mark.shared_data
def test_a_few_training_steps_on_real_sceneflow_lower_the_loss(shared_data):
    from contextlib import nullcontext
    from stereo.datasets import build_dataset
    from stereo.train import compute_loss, optimizer_step
    from stereo.transforms import collate
    sample = build_dataset("sceneflow", shared_data / "SceneFlow")[0]
    crop = {k: (v[150:342, 300:684] if isinstance(v, np.ndarray) and v.ndim >= 2 else v) for k, v in sample.items()}
    batch = collate([crop])
    torch.manual_seed(0)
    model = create_model("lightstereo-s").train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3)
    scaler = torch.amp.GradScaler("cuda", enabled=False)
    losses = []
    for _ in range(6):
        loss = compute_loss(model, model, batch, torch.device("cpu"), 192, nullcontext(), False)
        losses.append(float(loss.detach()))
        optimizer_step(loss, model, optimizer, scaler, clip_value=0.1)
    assert all(np.isfinite(losses)) and losses[-1] < 0.8 * losses[0], losses
