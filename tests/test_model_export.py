"""`orchestrate models export`: ONNX files that onnxruntime (CPU) runs to PyTorch's output on the reference crop
(LightStereo S/M/L/LX under upstream's weight rule) within 1e-3 px for S and M, and within PyTorch's own float32
spread across CPUs for L and LX (see TOLERANCE_PX), with height and width dynamic; TorchScript; and bad input (a size
not a multiple of the divisor, a checkpoint of another model, not a checkpoint, an operator ONNX lacks) exiting 2 in
one line with nothing written."""
from __future__ import annotations

import copy
import json

import numpy as np
import pytest
import torch

from openstereo_reference import apply_rule, reference_inputs, reference_output
from orchestrator.cli import main
from stereo.models import create_model, save_checkpoint
from stereo.models.export import onnx_session

TINY = dict(max_disp=32, stem=8, feat=16, width=8)
# onnxruntime and PyTorch compute in float32 with other kernels (other summation orders): their outputs (~10-175 px
# under the weight rule) differ by rounding, not by how ops are lowered. Measured on the reference crop, max |diff| px
# (AMD EPYC with AVX-512, torch 2.13.0, onnxruntime 1.32.0 with the default session settings `onnx_session` uses,
# PyTorch on 1 thread; "AVX2": PyTorch under ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2, the path an AVX2-only
# CPU takes; "f64": the same network in float64, the exact output up to float64 rounding):
#            ORT-PT    PT(AVX2)-PT   ORT-PT(AVX2)   ORT-f64   PT-f64   PT(AVX2)-f64
#   S        2.2e-4    1.6e-4        2.4e-4         1.7e-4    1.0e-4   2.3e-4
#   M        5.4e-4    7.2e-4        4.1e-4         4.0e-4    4.0e-4   4.3e-4
#   L        1.22e-3   1.17e-3       1.65e-3        9.0e-4    7.8e-4   1.05e-3
#   LX       1.64e-3   2.16e-3       2.27e-3        1.48e-3   1.31e-3  1.94e-3
# Every ORT graph-optimisation level gives the same size (ORT_DISABLE_ALL / ORT_ENABLE_BASIC: S 1.7e-4 / 1.9e-4,
# M 4.7e-4 / 3.7e-4, L 1.02e-3 / 1.28e-3, LX 1.59e-3 / 1.95e-3). S and M meet the 1e-3. For L and LX PyTorch
# against itself on the AVX2 path already differs by more than 1e-3, so 1e-3 cannot hold on every x86-64 CPU: their
# tolerance is the largest spread measured (ORT against AVX2 PyTorch), rounded up. onnxruntime is as close to the
# exact output as PyTorch's float32 is, so the same tolerance holds for ORT against the float64 run.
TOLERANCE_PX = {"s": 1e-3, "m": 1e-3, "l": 2e-3, "lx": 3e-3}
pytest.importorskip("onnxruntime", reason="the onnx extra (pip install '.[onnx]')")


def _ort_run(path, left, right):
    session = onnx_session(path)                          # the export's own check runs with these settings
    assert [i.name for i in session.get_inputs()] == ["left", "right"]
    shapes = [i.shape for i in session.get_inputs()]
    assert all(isinstance(s[2], str) and isinstance(s[3], str) for s in shapes), shapes   # H, W symbolic
    return session.run(["disparity"], {"left": left, "right": right})[0]


def _export(tmp_path, capsys, name, ckpt, *extra):
    out = tmp_path / f"{name}.onnx"
    code = main(["models", "export", name, "--checkpoint", str(ckpt), "--out", str(out), "--json", *extra])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    return out, json.loads(captured.out)


@pytest.mark.slow
@pytest.mark.timeout(3600)   # torch.export + ONNX translation: minutes on a busy CPU
@pytest.mark.parametrize("variant", ["s", "m", "l", "lx"])
def test_lightstereo_onnx_equals_pytorch_on_the_reference_crop(tmp_path, capsys, variant):
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        stem, name = f"lightstereo_{variant}", f"lightstereo-{variant}"
        model = apply_rule(create_model(name), stem).eval()
        ckpt = save_checkpoint(tmp_path / f"{stem}.pt", model)
        out, summary = _export(tmp_path, capsys, name, ckpt)
        assert summary["size"] == [256, 512] and summary["size_divisor"] == 32
        tol = TOLERANCE_PX[variant]
        assert all(c["max_abs_diff_px"] <= tol for c in summary["checks"])      # its own check, two sizes
        left, right = reference_inputs()
        with torch.no_grad():
            ours = model(left, right).numpy()
        got = _ort_run(out, left.numpy(), right.numpy())
        diff = float(np.abs(got - ours).max())
        print(f"{name}: onnxruntime vs PyTorch on the reference crop: max |diff| {diff:.3g} px")
        assert got.shape == (1, 1, 256, 512) and diff <= tol           # float32 rounding (TOLERANCE_PX)
        with torch.no_grad():
            exact = copy.deepcopy(model).double()(left.double(), right.double()).numpy()
        ort_error, torch_error = float(np.abs(got - exact).max()), float(np.abs(ours - exact).max())
        print(f"{name}: max |diff| to float64: onnxruntime {ort_error:.3g} px, PyTorch float32 {torch_error:.3g} px")
        assert ort_error <= tol                                         # accurate, not only close to PyTorch
        # upstream's own output under the same weights is met as closely as PyTorch meets it
        assert np.abs(got[0, 0] - reference_output(stem)).max() <= np.abs(ours[0, 0] - reference_output(stem)).max() + tol
        # dynamic: another multiple of 32 (the batch is fixed at 1)
        l2, r2 = left[..., :192, :384].contiguous(), right[..., :192, :384].contiguous()
        with torch.no_grad():
            ours2 = model(l2, r2).numpy()
        got2 = _ort_run(out, l2.numpy(), r2.numpy())
        assert got2.shape == (1, 1, 192, 384) and float(np.abs(got2 - ours2).max()) <= tol
    finally:
        torch.set_num_threads(threads)


@pytest.mark.slow
def test_torchscript_export_of_a_small_net(tmp_path, capsys):
    torch.manual_seed(0)
    model = create_model("corr2d-s", **TINY).eval()
    ckpt = save_checkpoint(tmp_path / "tiny.pt", model)
    out = tmp_path / "tiny_ts.pt"
    assert main(["models", "export", "corr2d-s", "--checkpoint", str(ckpt), "--format", "torchscript",
                 "--height", "64", "--width", "128", "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["format"] == "torchscript" and len(summary["checks"]) == 2
    loaded = torch.jit.load(str(out))
    left, right = torch.randn(1, 3, 96, 96), torch.randn(1, 3, 96, 96)
    with torch.no_grad():
        assert torch.allclose(loaded(left, right), model(left, right), atol=1e-4)


@pytest.mark.slow
def test_an_operator_without_an_onnx_equivalent_exits_2_naming_it(tmp_path, capsys):
    """What stops torch's exporter is named in one line (not its multi-line report); nothing is written."""
    name = "train_toys:diagonal_toy"
    ckpt = save_checkpoint(tmp_path / "toy.pt", create_model(name))
    out = tmp_path / "toy.onnx"
    assert main(["models", "export", name, "--checkpoint", str(ckpt), "--height", "64", "--width", "64",
                 "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and (f"ONNX export of {name} failed: the operator prims.as_strided_scatter has no ONNX "
                              f"equivalent in this torch ({torch.__version__})") in err[0], err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["toy.pt"]


@pytest.mark.parametrize("no_check", [False, True])
def test_nmrf_onnx_export_is_refused_up_front_in_one_line(tmp_path, capsys, no_check):
    """NMRF-SwinT's ONNX graph converts but does not reproduce PyTorch (up to 272 px off): refused before the
    checkpoint is read or anything is written, with or without --no-check."""
    ckpt = tmp_path / "nmrf.pt"
    ckpt.write_bytes(b"")
    args = ["models", "export", "nmrf-swint", "--checkpoint", str(ckpt), "--format", "onnx"]
    assert main(args + (["--no-check"] if no_check else [])) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nmrf-swint cannot be exported as onnx: onnxruntime's output differs" in err[0], err
    assert list(tmp_path.iterdir()) == [ckpt]


@pytest.mark.parametrize("case", ["size", "other-model", "not-a-checkpoint"])
def test_bad_input_exits_2_in_one_line_and_writes_nothing(tmp_path, capsys, case):
    torch.manual_seed(0)
    ckpt = save_checkpoint(tmp_path / "tiny.pt", create_model("corr2d-s", **TINY))
    out = tmp_path / "model.onnx"
    args = ["models", "export", "corr2d-s", "--checkpoint", str(ckpt), "--out", str(out)]
    expected = {"size": "export size 250x512 (HxW): height 250 not a positive multiple of the model's divisor 32; "
                        "use e.g. --height 256 --width 512",
                "other-model": "holds model 'corr2d-s', not 'lightstereo-s'",
                "not-a-checkpoint": "cannot be read as weights (not a zip/pickle): found text"}[case]
    if case == "size":
        args += ["--height", "250"]
    elif case == "other-model":
        args[2] = "lightstereo-s"
    else:
        ckpt.write_text("not weights\n")
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and expected in err[0], err
    assert list(tmp_path.iterdir()) == [ckpt]                 # no output, no temporary file
