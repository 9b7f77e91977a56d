"""How long one training step and one evaluation forward of a model take on a device: the figures a dry run
turns into hours (`orchestrate models bench`).

A training step is the trainer's own (`stereo.train.compute_loss` under the schedule's autocast, then
`optimizer_step`: backward, clipping, AdamW), on a fixed synthetic batch of the given size; an evaluation is one
pair through `stereo.evaluate.predict` (pad, normalise, infer) at the same size. The data loader is not timed.
Warm-up steps first (allocator, cuDNN/oneDNN choices), then the median of the timed ones (synchronised on CUDA).
"""
from __future__ import annotations

import os
import platform
import statistics
import time
from contextlib import nullcontext

import numpy as np
import torch

from stereo.errors import StereoError
from stereo.models import create_model

PRECISIONS = ("fp32", "bf16", "fp16")


def resolve_device(device: str | None) -> torch.device:
    """`device` (default: cuda when available, else cpu) as a torch device; a StereoError when it is absent."""
    name = device or ("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(name)
    except (RuntimeError, ValueError):
        raise StereoError(f"--device {name!r} is not a device name (cpu, cuda, cuda:1, ...)") from None
    if dev.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0:
            raise StereoError(f"--device {name}: no CUDA device on this machine (torch.cuda.is_available() is "
                              f"False); measure on the CPU with --device cpu, or run this where the GPU is")
        if dev.index is not None and dev.index >= count:
            raise StereoError(f"--device {name}: this machine has {count} CUDA device(s) (cuda:0..cuda:{count - 1})")
    elif dev.type != "cpu":
        raise StereoError(f"--device {name}: only cpu and cuda[:N] are measured")
    return dev


def device_name(device: torch.device) -> str:
    """A stable human name of the device: the GPU's model, or the CPU's model with the torch thread count
    (the figure that sets CPU speed)."""
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{cpu} ({torch.get_num_threads()} threads)"


def synthetic_sample(height: int, width: int, max_disp: float, superpixels: bool, seed: int = 0) -> dict:
    """A fixed random sample of the sample contract (disparities inside the supervised range); with
    `superpixels` a 10-pixel grid of labels stands in for LSC's (the same shape and label density)."""
    rng = np.random.default_rng(seed)
    sample = {"left": rng.integers(0, 256, (height, width, 3), dtype=np.uint8),
              "right": rng.integers(0, 256, (height, width, 3), dtype=np.uint8),
              "disp": rng.uniform(1, max(2.0, float(max_disp) - 1), (height, width)).astype(np.float32),
              "name": "synthetic"}
    sample["valid"] = sample["nocc"] = np.ones((height, width), bool)
    if superpixels:
        from stereo.superpixels import LABEL_KEY
        rows, cols = np.mgrid[0:height, 0:width]
        sample[LABEL_KEY] = ((rows // 10) * ((width + 9) // 10) + cols // 10).astype(np.int32)
    return sample


def measure_step(model_name: str, model_args: dict | None = None, *, device: str | None = None, batch: int = 2,
                 crop: tuple[int, int] = (256, 512), precision: str = "fp32", steps: int = 5, warmup: int = 2,
                 eval_repeats: int = 3) -> dict:
    """Median seconds of one training step (batch × crop) and of one evaluation forward (one pair at crop
    size) of `model_name` on `device`. Returns {"model", "model_args", "device", "device_name", "batch", "crop",
    "precision", "steps", "train_step_s", "eval_s", "torch"}; "train_step_s" is None for an untrainable model."""
    from stereo.evaluate import predict
    from stereo.protocols import Padding
    from stereo.train import compute_loss, optimizer_step, parameter_groups
    from stereo.transforms import collate

    if precision not in PRECISIONS:
        raise StereoError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    if batch < 1 or steps < 1 or min(crop) < 1:
        raise StereoError(f"need batch >= 1, steps >= 1 and a positive crop, got batch {batch}, steps {steps}, "
                          f"crop {crop[0]}x{crop[1]}")
    dev = resolve_device(device)
    if precision != "fp32" and dev.type != "cuda":
        raise StereoError(f"precision {precision} is measured on CUDA only (the trainer's amp needs a CUDA device)")
    height, width = int(crop[0]), int(crop[1])
    torch.manual_seed(0)
    model = create_model(model_name, **dict(model_args or {})).to(dev)
    sync = (lambda: torch.cuda.synchronize(dev)) if dev.type == "cuda" else (lambda: None)
    dtype = {"bf16": torch.bfloat16, "fp16": torch.float16}.get(precision)
    sample = synthetic_sample(height, width, getattr(model, "max_disp", 192),
                              getattr(model, "needs_superpixels", False))
    out = {"model": model_name, "model_args": dict(model_args or {}), "device": str(dev),
           "device_name": device_name(dev), "batch": batch, "crop": [height, width], "precision": precision,
           "steps": steps, "torch": torch.__version__, "train_step_s": None, "eval_s": None}

    trainable = getattr(model, "trainable", True) and any(p.requires_grad for p in model.parameters())
    if trainable:
        channels_last = dev.type == "cuda"
        if channels_last:
            model.to(memory_format=torch.channels_last)
        optimizer = torch.optim.AdamW(parameter_groups(model, 5e-4, 1e-5), lr=5e-4, weight_decay=1e-5, eps=1e-8)
        scaler = torch.amp.GradScaler("cuda", enabled=precision == "fp16")
        autocast = torch.autocast("cuda", dtype=dtype) if dtype is not None else nullcontext()
        data = collate([sample] * batch)
        model.train()
        times = []
        for i in range(warmup + steps):
            sync()
            t0 = time.perf_counter()
            loss = compute_loss(model, model, data, dev, getattr(model, "max_disp", 192), autocast, channels_last)
            optimizer_step(loss, model, optimizer, scaler, 0.1)
            sync()
            if i >= warmup:
                times.append(time.perf_counter() - t0)
        out["train_step_s"] = statistics.median(times)
        del optimizer, data

    model.eval()
    padding = Padding()
    times = []
    for i in range(1 + eval_repeats):
        sync()
        t0 = time.perf_counter()
        predict(model, sample["left"], sample["right"], padding, device=dev, precision=precision)
        sync()
        if i >= 1:
            times.append(time.perf_counter() - t0)
    out["eval_s"] = statistics.median(times)
    out["threads"] = torch.get_num_threads() if dev.type == "cpu" else None
    out["cpus"] = os.cpu_count()
    return out
