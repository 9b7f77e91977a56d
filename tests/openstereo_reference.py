"""OpenStereo's reference facts for the re-implemented models (../shared/reference/openstereo-weights).

One place for the deterministic weight rule, the reference input pair, upstream's outputs and the comparison
figures, so every model test (LightStereo S/M/L/LX, NMRF-SwinT) checks equality the same way. The rule is written
from the words of the reference README (section 2); it reproduces upstream's outputs bit for bit when a port
calls the same operations.
"""
from __future__ import annotations

import json
import math
import zlib
from pathlib import Path

import numpy as np
import torch

from conftest import SHARED_DATA

REFERENCE = SHARED_DATA.parent / "reference" / "openstereo-weights"
OUTPUTS = REFERENCE / "outputs"

# The one constant per model (README section 2): the fan-in gain.
GAINS = {"lightstereo_s": 1.0, "lightstereo_m": 1.0, "lightstereo_l": 1.0, "lightstereo_lx": 1.0, "nmrf_swint": 0.3}


def manifest(stem: str) -> dict:
    """The state-dict manifest of one upstream model (names, shapes, dtypes in order; counts; contracts)."""
    return json.loads((REFERENCE / f"{stem}.json").read_text())


def rule_value(name: str, tensor: torch.Tensor, gain: float) -> torch.Tensor:
    """The value the weight rule gives one state-dict entry (integer/bool entries keep their built value)."""
    if not tensor.is_floating_point():
        return tensor.clone()
    shape = tuple(tensor.shape)
    g = torch.Generator().manual_seed(zlib.crc32(name.encode("utf-8")))
    if name.endswith("running_var"):
        value = 0.5 + torch.rand(shape, generator=g)
    elif name.endswith("running_mean"):
        value = 0.1 * torch.randn(shape, generator=g)
    elif len(shape) == 1 and name.endswith("weight"):
        value = 1.0 + 0.1 * torch.randn(shape, generator=g)
    elif len(shape) == 1 and name.endswith("bias"):
        value = 0.05 * torch.randn(shape, generator=g)
    elif len(shape) >= 2:
        fan_in = math.prod(shape[1:])
        value = torch.randn(shape, generator=g) * (gain / math.sqrt(fan_in))
    else:
        value = 0.02 * torch.randn(shape, generator=g)
    return value.to(torch.float32)


def rule_state_dict(model: torch.nn.Module, stem: str) -> dict[str, torch.Tensor]:
    """The whole state dict under the rule, in the model's own state-dict order."""
    gain = GAINS[stem]
    return {name: rule_value(name, t, gain) for name, t in model.state_dict().items()}


def apply_rule(model: torch.nn.Module, stem: str) -> torch.nn.Module:
    """Load the rule's weights strictly (the model must have exactly upstream's entries)."""
    model.load_state_dict(rule_state_dict(model, stem), strict=True)
    return model


def reference_inputs() -> tuple[torch.Tensor, torch.Tensor]:
    """The exact normalised [1,3,256,512] float32 input pair upstream was run on."""
    left = torch.from_numpy(np.load(OUTPUTS / "input_left.npy"))
    right = torch.from_numpy(np.load(OUTPUTS / "input_right.npy"))
    return left, right


def reference_output(stem: str) -> np.ndarray:
    """Upstream's full-resolution disparity (256×512 float32) under the rule."""
    return np.load(OUTPUTS / f"{stem}.npy")


def difference(pred: np.ndarray, ref: np.ndarray) -> dict[str, float]:
    """The figures the pass marks are stated in (px): max, mean, 99th percentile, share of pixels > 1e-3, 1e-2
    and 1 px."""
    d = np.abs(np.asarray(pred, np.float64).reshape(ref.shape) - ref.astype(np.float64))
    return {"max": float(d.max()), "mean": float(d.mean()), "p99": float(np.percentile(d, 99)),
            "frac_gt_1e-2": float((d > 1e-2).mean()), "frac_gt_1e-3": float((d > 1e-3).mean()),
            "frac_gt_1": float((d > 1).mean())}


# NMRF's pass mark (README section 6, revised 2026-12-19). Not a max-abs mark: a port that is not bit-exact flips
# discrete choices (seed top-k, argmax over candidate labels) on isolated pixels, and which ones flip depends on
# the CPU's vector width (upstream itself, on an AVX2-only EPYC: 0.35 % > 1e-2 px, 0.07 % > 1 px, p99 1.4e-3).
# A wrong layer shows as 0.1 px and more nearly everywhere, which every one of the three bounds catches.
NMRF_MARK = {"frac_gt_1e-2": 0.01, "frac_gt_1": 0.0025, "p99": 5e-3}


def meets_nmrf_mark(d: dict[str, float]) -> bool:
    """`difference` figures within NMRF's revised pass mark."""
    return all(d[key] <= bound for key, bound in NMRF_MARK.items())


def state_dict_entries(model: torch.nn.Module) -> list[tuple[str, list[int], str]]:
    """(name, shape, dtype) of every state-dict entry in order, in the manifest's spelling."""
    return [(k, list(v.shape), str(v.dtype).replace("torch.", "")) for k, v in model.state_dict().items()]


def manifest_entries(stem: str) -> list[tuple[str, list[int], str]]:
    return [(e["name"], list(e["shape"]), e["dtype"]) for e in manifest(stem)["state_dict"]]


ROWS, COLS = slice(120, 376), slice(114, 626)       # the README's reference crop of MiddEval3-Q Motorcycle


def write_reference_crop(shared_data, root):
    """A one-scene MiddEval3 (trainingQ) holding the reference crop: 256×512 needs no padding under the
    stereo-anything protocol, so the pair reaches the model unchanged."""
    import cv2
    from stereo.io import read_gray, read_image, read_pfm, write_pfm
    scene = shared_data / "MiddEval3" / "trainingQ" / "Motorcycle"
    out = root / "MiddEval3" / "trainingQ" / "Motorcycle"
    out.mkdir(parents=True)
    for name in ("im0.png", "im1.png"):
        cv2.imwrite(str(out / name), cv2.cvtColor(read_image(scene / name)[ROWS, COLS], cv2.COLOR_RGB2BGR))
    write_pfm(out / "disp0GT.pfm", np.ascontiguousarray(read_pfm(scene / "disp0GT.pfm")[ROWS, COLS]))
    cv2.imwrite(str(out / "mask0nocc.png"), read_gray(scene / "mask0nocc.png")[ROWS, COLS])
    return root / "MiddEval3"
