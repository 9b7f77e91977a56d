"""Exporting a trained model for deployment: ONNX (checked with onnxruntime on CPU) or TorchScript.

The exported network takes `left`, `right` (float32 1×3×H×W: batch 1, ImageNet-normalised RGB, as `stereo.transforms.
normalize` makes them) and returns `disparity` (float32 1×1×H×W, px of the left view) — the eval contract of
`stereo.models`. Height and width are dynamic in multiples of the model's divisor (32 for the built-in networks:
their internal padding is then a no-op); the example size (`height`, `width`) must be such a multiple too, else
ModelError and nothing is written. Pad other images bottom/right by edge replication to the next multiple and crop
the output back, as `orchestrate evaluate` does. Files are written atomically (a temporary file beside the target,
then renamed): an export that fails leaves nothing.

ONNX needs the optional packages of the `onnx` extra (`pip install 'stereo-anything-orchestrator[onnx]'`: onnx,
onnxruntime, onnxscript for torch's exporter).
"""
from __future__ import annotations

import json
import logging
import os
import re
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from stereo.errors import ModelError
from stereo.export_formats import DEFAULT_SIZE, FORMATS, SUFFIX, export_refusal
from stereo.models.checkpoint import load_model
from stereo.transforms import IMAGENET_MEAN, IMAGENET_STD

DEFAULT_DIVISOR = 32
MAX_BLOCKS = 256                 # dynamic sizes up to 256 × divisor px per side (8192 px for /32)
CHECK_TOLERANCE_PX = 1e-2        # an export whose output differs more from PyTorch's is removed, not kept: a
# few times float32's spread (LightStereo-LX: 1.6e-3 px against PyTorch; PyTorch on AVX2 against AVX-512 2.2e-3)
ONNX_EXTRA = "pip install 'stereo-anything-orchestrator[onnx]' (onnx, onnxruntime, onnxscript)"


class DisparityNet(nn.Module):
    """The deployable graph: (left, right) → B×1×H×W disparity, the model in eval mode."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model
        self.eval()

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        return self.model(left, right)


def divisor_of(model: nn.Module) -> int:
    """The size multiple a model computes at without internal padding (`divis_by` where it has one, else 32)."""
    return int(getattr(model, "divis_by", None) or getattr(model, "size_divisor", None) or DEFAULT_DIVISOR)


def check_size(height: int, width: int, divisor: int) -> None:
    bad = [f"{name} {v}" for name, v in (("height", height), ("width", width)) if v < divisor or v % divisor]
    if bad:
        up = [-(-v // divisor) * divisor for v in (height, width)]
        raise ModelError(f"export size {height}x{width} (HxW): {' and '.join(bad)} not a positive multiple of "
                         f"the model's divisor {divisor}; use e.g. --height {up[0]} --width {up[1]} (pad images "
                         f"bottom/right to a multiple, as `orchestrate evaluate` does)")


def example_pair(height: int, width: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """A normalised random pair (right = left shifted by 4 px, plus noise) for tracing and checking."""
    gen = torch.Generator().manual_seed(seed)
    left = torch.rand(1, 3, height, width + 4, generator=gen)
    right = left[..., 4:] + 0.02 * torch.randn(1, 3, height, width, generator=gen)
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    return ((left[..., :width] - mean) / std).contiguous(), ((right.clamp(0, 1) - mean) / std).contiguous()


def _atomic(out: Path, write) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent)
    os.close(fd)
    try:
        write(Path(tmp))
        os.replace(tmp, out)
    except BaseException:
        for leftover in (Path(tmp), Path(tmp + ".data")):
            if leftover.exists():
                leftover.unlink()
        raise


def _import_onnx():
    try:
        import onnx  # noqa: F401
        import onnxscript  # noqa: F401
    except ImportError as exc:
        raise ModelError(f"ONNX export needs the onnx extra: {ONNX_EXTRA}; importing failed: {exc}") from None
    return onnx


def export_onnx(net: DisparityNet, out: Path, example: tuple[torch.Tensor, torch.Tensor], divisor: int,
                metadata: dict[str, str]) -> None:
    """torch.export → ONNX (opset of torch's dynamo exporter), H and W symbolic multiples of `divisor`."""
    onnx = _import_onnx()
    hb = torch.export.Dim("height_blocks", min=1, max=MAX_BLOCKS)
    wb = torch.export.Dim("width_blocks", min=1, max=MAX_BLOCKS)
    size = {2: divisor * hb, 3: divisor * wb}

    def write(tmp: Path) -> None:
        quiet = logging.getLogger("torch.onnx._internal.exporter._registration")   # "torchvision is not
        level = quiet.level                                                          # installed" per op, noise
        quiet.setLevel(logging.ERROR)
        try:
            with warnings.catch_warnings():    # torch's own deprecations inside torch.export: not the user's to fix
                warnings.simplefilter("ignore", FutureWarning)
                warnings.simplefilter("ignore", DeprecationWarning)
                program = torch.onnx.export(net, example, None, dynamo=True, verbose=False,
                                            dynamic_shapes={"left": size, "right": size},
                                            input_names=["left", "right"], output_names=["disparity"])
        except Exception as exc:
            raise ModelError(f"ONNX export of {metadata['model']} failed: {_onnx_failure(exc)}") from None
        finally:
            quiet.setLevel(level)
        model_proto = program.model_proto
        for key, value in metadata.items():
            model_proto.metadata_props.add(key=key, value=value)
        onnx.save(model_proto, str(tmp))   # one file (weights inside: every model here is < 2 GB)

    _atomic(out, write)


def export_torchscript(net: DisparityNet, out: Path, example: tuple[torch.Tensor, torch.Tensor],
                       metadata: dict[str, str]) -> None:
    """`torch.jit.trace` of the eval graph, metadata as the archive's `extra_files` (metadata.json)."""
    with torch.no_grad():
        try:
            traced = torch.jit.trace(net, example, check_trace=False)
        except Exception as exc:
            raise ModelError(f"TorchScript export of {metadata['model']} failed: {_first_line(exc)}") from None
    _atomic(out, lambda tmp: torch.jit.save(traced, str(tmp), _extra_files={"metadata.json": json.dumps(metadata)}))


def _first_line(exc: Exception) -> str:
    text = ANSI.sub("", str(exc)).strip()
    return f"{type(exc).__name__}: {text.splitlines()[0] if text else ''}"


ANSI = re.compile(r"\x1b\[[0-9;]*m")                   # the exporter colours its messages
UNSUPPORTED_OP = re.compile(r"No ONNX function found for <OpOverload\(op='([^']+)'")


def _onnx_failure(exc: BaseException) -> str:
    """torch's exporter in one line: the operator it found no ONNX function for where that is the cause (the
    innermost of its chained errors), else the first line of the first error."""
    chain, seen = [], set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        chain.append(exc)
        exc = exc.__cause__ or exc.__context__
    for err in reversed(chain):
        found = UNSUPPORTED_OP.search(str(err))
        if found:
            return f"the operator {found.group(1)} has no ONNX equivalent in this torch ({torch.__version__})"
    return _first_line(chain[0])


def onnx_session(path: Path):
    """An onnxruntime CPU session of the exported file, with onnxruntime's default settings (graph optimisation
    ORT_ENABLE_ALL, its own thread count): what a deployment gets. The other optimisation levels change the
    output by float32 rounding only (LightStereo-L on the reference crop: max |ORT - PyTorch| 1.02e-3 px with
    ORT_DISABLE_ALL, 1.28e-3 with ORT_ENABLE_BASIC, 1.22e-3 by default), so none is chosen over the default."""
    try:
        import onnxruntime as ort
    except ImportError:
        raise ModelError(f"checking an ONNX export needs onnxruntime: {ONNX_EXTRA}") from None
    return ort.InferenceSession(str(path), ort.SessionOptions(), providers=["CPUExecutionProvider"])


def run_onnx(path: Path, left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """The exported file through onnxruntime's CPU provider (`onnx_session`)."""
    return onnx_session(path).run(["disparity"], {"left": left, "right": right})[0]


def run_torchscript(path: Path, left: np.ndarray, right: np.ndarray) -> np.ndarray:
    loaded = torch.jit.load(str(path), map_location="cpu")
    with torch.no_grad():
        return loaded(torch.from_numpy(left), torch.from_numpy(right)).numpy()


def check_export(path: Path, fmt: str, net: DisparityNet, sizes: list[tuple[int, int]]) -> list[dict[str, Any]]:
    """Max |exported − PyTorch| (px) per size, on example pairs: the export at the size it was traced at, and
    at other multiples of the divisor (the dynamic sizes)."""
    run = run_onnx if fmt == "onnx" else run_torchscript
    rows = []
    for h, w in sizes:
        left, right = example_pair(h, w, seed=h * 7919 + w)
        with torch.no_grad():
            ref = net(left, right).numpy()
        got = run(path, left.numpy(), right.numpy())
        if got.shape != ref.shape:
            rows.append({"size": [h, w], "shape": list(got.shape), "expected_shape": list(ref.shape),
                         "max_abs_diff_px": None})
            continue
        rows.append({"size": [h, w], "max_abs_diff_px": float(np.abs(got.astype(np.float64) - ref).max())})
    return rows


def export_model(model: nn.Module, fmt: str, out: str | Path, height: int = DEFAULT_SIZE[0],
                 width: int = DEFAULT_SIZE[1], check: bool = True) -> dict[str, Any]:
    """Export `model` (built by `create_model`/`load_model`) to `out`; returns a summary (format, sizes, checks).

    `check`: run the file at the export size and at one other size (the dynamic shapes) against PyTorch.
    """
    if fmt not in FORMATS:
        raise ModelError(f"export format {fmt!r} unknown; choose {' or '.join(FORMATS)}")
    divisor = divisor_of(model)
    check_size(height, width, divisor)
    out = Path(out)
    if out.is_dir():
        raise ModelError(f"--out {out} is a folder; name the file to write")
    name = getattr(model, "model_name", type(model).__name__)
    refusal = export_refusal(name, fmt)
    if refusal:
        raise ModelError(refusal)
    net = DisparityNet(model)
    example = example_pair(height, width)
    metadata = {"model": name, "model_args": json.dumps(getattr(model, "model_args", {}), sort_keys=True),
                "inputs": "left, right: float32 1x3xHxW RGB, (x/255 - mean)/std",
                "mean": json.dumps(list(IMAGENET_MEAN)), "std": json.dumps(list(IMAGENET_STD)),
                "output": "disparity: float32 Bx1xHxW, px of the left view",
                "size_divisor": str(divisor), "exported_at": f"{height}x{width}"}
    start = time.perf_counter()
    if fmt == "onnx":
        export_onnx(net, out, example, divisor, metadata)
    else:
        export_torchscript(net, out, example, metadata)
    summary: dict[str, Any] = {"out": str(out), "format": fmt, "model": name, "size": [height, width],
                               "size_divisor": divisor, "seconds": round(time.perf_counter() - start, 2)}
    if check:
        other = (height + divisor, width - divisor if width > divisor else width + divisor)
        summary["checks"] = check_export(out, fmt, net, [(height, width), other])
        bad = [c for c in summary["checks"] if c["max_abs_diff_px"] is None
               or not c["max_abs_diff_px"] <= CHECK_TOLERANCE_PX]
        if bad:
            out.unlink()
            c = bad[0]
            found = (f"output shape {c['shape']} instead of {c['expected_shape']}" if c["max_abs_diff_px"] is None
                     else f"a largest difference of {c['max_abs_diff_px']:.3g} px")
            raise ModelError(f"the {fmt} export of {name} does not reproduce PyTorch at {c['size'][0]}x{c['size'][1]}:"
                             f" {found} (tolerance {CHECK_TOLERANCE_PX} px); nothing was kept")
    return summary


def export_checkpoint(model_name: str, checkpoint: str | Path, fmt: str, out: str | Path | None = None,
                      height: int = DEFAULT_SIZE[0], width: int = DEFAULT_SIZE[1], model_args: dict | None = None,
                      check: bool = True) -> dict[str, Any]:
    """`orchestrate models export`: the checkpoint loaded strictly into `model_name` (a checkpoint of another
    model is refused before anything is written), then `export_model`. `out` defaults to the checkpoint's path
    with the format's suffix."""
    if fmt not in FORMATS:
        raise ModelError(f"export format {fmt!r} unknown; choose {' or '.join(FORMATS)}")
    refusal = export_refusal(model_name, fmt)
    if refusal:
        raise ModelError(refusal)
    checkpoint = Path(checkpoint)
    target = Path(out) if out else checkpoint.with_suffix(SUFFIX[fmt])
    if target.resolve() == checkpoint.resolve():
        raise ModelError(f"--out {target} is the checkpoint itself")
    model = load_model(checkpoint, model_name=model_name, model_args=model_args)
    check_size(height, width, divisor_of(model))
    if fmt == "onnx":
        _import_onnx()
        if check:
            try:
                import onnxruntime  # noqa: F401
            except ImportError:
                raise ModelError(f"checking an ONNX export needs onnxruntime: {ONNX_EXTRA} (or --no-check)") from None
    return {**export_model(model, fmt, target, height, width, check=check), "checkpoint": str(checkpoint)}
