"""benchmarks/gpu_check.py: without CUDA it says so and exits 0; its logic runs on the CPU at tiny sizes (the real
model, real training steps under bf16 autocast, channels-last, torch.compile) and its marks flag what they should."""
from __future__ import annotations

import importlib.util
import json

import pytest
import torch

from conftest import REPO


def _gpu_check():
    spec = importlib.util.spec_from_file_location("gpu_check", REPO / "benchmarks" / "gpu_check.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_without_cuda_it_says_so_and_exits_0(capsys):
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    assert _gpu_check().main([]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["ran"] is False and out["cuda_available"] is False and "no CUDA device" in out["message"]


def test_the_marks():
    check = _gpu_check()
    base = torch.zeros(1, 1, 10, 10)

    def with_pixels(*values):
        t = base.clone()
        t.view(-1)[:len(values)] = torch.tensor(values)
        return t
    assert check.compare(with_pixels(0.04), base)["ok"]                       # ≤ 0.05 px, 1 % of pixels > 1e-2
    assert check.compare(with_pixels(0.04), base)["frac_gt_1e-2"] == pytest.approx(0.01)
    assert not check.compare(with_pixels(0.06), base)["ok"]                   # one pixel past 0.05 px
    assert not check.compare(with_pixels(0.02, 0.02), base)["ok"]            # 2 % of pixels > 1e-2 px
    assert check.compare(with_pixels(*[0.009] * 100), base)["ok"]             # everywhere, but under 1e-2 px
    nan = base.clone()
    nan[0, 0, 3, 3] = float("nan")
    assert check.compare(nan, base) == {"max_abs_px": None, "frac_gt_1e-2": 0.0, "finite": False, "ok": False}


@pytest.mark.slow
def test_the_logic_on_the_cpu_at_tiny_sizes(shared_data, tmp_path, capsys):
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    out_file = tmp_path / "gpu_check.json"
    try:
        code = _gpu_check().main(["--device", "cpu", "--tiny", "--models", "lightstereo-s", "--steps", "2",
                                  "--repeats", "1", "--compile-backend", "aot_eager", "--budget-s", "3000",
                                  "--out", str(out_file)])
    finally:
        torch.set_num_threads(threads)
    result = json.loads(capsys.readouterr().out)
    assert json.loads(out_file.read_text()) == result
    assert code == 0 and result["ran"] and result["ok"], result
    m = result["models"]["lightstereo-s"]
    assert m["weights"] == "upstream weight rule"
    assert m["reference"]["device_vs_cpu"]["max_abs_px"] == 0.0                # the CPU against itself
    bf16 = m["autocast"]["bf16"]
    assert bf16["finite"] and 0 < bf16["max_abs_px"] < 10                      # bf16 rounds: differs, finitely
    assert set(m["autocast"]) == {"bf16", "ok", "seconds"}                     # no fp16 on the CPU
    train = m["train"]["bf16"]
    assert train["steps"] == 2 and train["finite"] and train["params_finite"]  # bf16 autocast training: NaN-free
    assert m["channels_last"]["ok"] and m["channels_last"]["max_abs_px"] < 1e-3
    assert m["compile"]["ok"] and m["compile"]["backend"] == "aot_eager"
    for dtype in ("fp32", "bf16"):
        speed = m["throughput"][dtype]
        assert speed["size"] == [64, 128] and speed["train_steps_per_s"] > 0 and speed["eval_pairs_per_s"] > 0
