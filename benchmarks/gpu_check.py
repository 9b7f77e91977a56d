"""Is this installation ready for a GPU? One run, under 8 minutes on one CUDA device, printing one JSON object.

Per model (default: nmrf-swint, lightstereo-s, -m, -l, -lx), in this order, each section timed:

- `reference`: the device's float32 output on the reference pair (../shared/reference/openstereo-weights/outputs,
  the 256×512 MiddEval3 crop) against the CPU float32 output of the same weights (upstream's deterministic weight
  rule when tests/openstereo_reference.py and the reference files are present, else seeded random weights), and
  the CPU output against upstream's stored output when the rule was used;
- `autocast`: eval under bf16 (and fp16 on CUDA) autocast: finite, and its difference from float32;
- `channels_last`: model and inputs channels-last against contiguous NCHW;
- `train`: N training steps (default 20: the model's own loss, AdamW, clipping by value 0.1; fp16 with a
  GradScaler) under bf16 (and fp16 on CUDA) autocast on the real SceneFlow crop: every loss and every parameter
  finite;
- `throughput`: training steps/s and inference pairs/s at the paper's crop (352×640) and per-GPU batch (2: 16
  over 8 GPUs), float32 and bf16;
- `compile`: `torch.compile` eval against eager (float32).

Tolerances (float32 across devices, reassociation and TF32 disabled): a section passes when the largest difference
is ≤ 0.05 px and ≤ 1 % of pixels differ by more than 1e-2 px (the CPU-vs-CPU mark of the reference README is 1 %
> 1e-2 px); autocast outputs only need to be finite (their differences are reported). A section that would start
past the time budget (--budget-s, default 450 s) is reported as skipped. Without CUDA (and --device cuda) the
script says so in its JSON and exits 0. `--device cpu --tiny` runs the same logic at tiny sizes on the CPU (the
test suite does, with bf16 autocast).

    python benchmarks/gpu_check.py [--device cuda|cpu] [--models nmrf-swint,lightstereo-s] [--steps 20]
                                   [--budget-s 450] [--tiny] [--compile-backend inductor] [--out FILE]
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import math
import sys
import time
from contextlib import nullcontext
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
DEFAULT_MODELS = ("nmrf-swint", "lightstereo-s", "lightstereo-m", "lightstereo-l", "lightstereo-lx")
PAPER_CROP, PAPER_BATCH = (352, 640), 2
TINY_CROP, TINY_REFERENCE = (64, 128), (64, 128)
MAX_DIFF_PX, MAX_FRAC_1E2 = 0.05, 0.01


def _benchmark_models():
    """benchmarks/models.py (its `real_batch`: the SceneFlow crop with GT and super-pixels, as the trainer sees it)."""
    spec = importlib.util.spec_from_file_location("benchmark_models", Path(__file__).with_name("models.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _reference_tools():
    """tests/openstereo_reference.py (the weight rule and the reference pair), or None where it is absent."""
    tests = REPO / "tests"
    if not (tests / "openstereo_reference.py").is_file():
        return None
    sys.path.insert(0, str(tests))
    try:
        import openstereo_reference as ref
        if not (ref.OUTPUTS / "input_left.npy").is_file():
            return None
        return ref
    except Exception:
        return None
    finally:
        sys.path.remove(str(tests))


def compare(a: torch.Tensor, b: torch.Tensor) -> dict:
    """max |a − b| (px), share of pixels > 1e-2 px, and whether that meets the marks above."""
    d = (a.detach().float().cpu() - b.detach().float().cpu()).abs()
    finite = bool(torch.isfinite(a).all())
    out = {"max_abs_px": float(d.max()) if finite else None, "frac_gt_1e-2": float((d > 1e-2).float().mean()),
           "finite": finite}
    out["ok"] = finite and out["max_abs_px"] <= MAX_DIFF_PX and out["frac_gt_1e-2"] <= MAX_FRAC_1E2
    return out


class Budget:
    def __init__(self, seconds: float):
        self.start, self.seconds = time.perf_counter(), seconds

    def left(self) -> float:
        return self.seconds - (time.perf_counter() - self.start)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _autocast(device: torch.device, dtype: torch.dtype | None):
    return torch.autocast(device.type, dtype=dtype) if dtype is not None else nullcontext()


def _dtypes(device: torch.device) -> dict[str, torch.dtype]:
    return {"bf16": torch.bfloat16, "fp16": torch.float16} if device.type == "cuda" else {"bf16": torch.bfloat16}


def build(name: str, tools):
    """The model with the reference weights (rule) when available, else seeded random weights; and which."""
    from stereo.models import create_model
    torch.manual_seed(0)
    model = create_model(name)
    stem = name.replace("-", "_")
    if tools is not None and stem in getattr(tools, "GAINS", {}):
        tools.apply_rule(model, stem)
        return model.eval(), "upstream weight rule"
    return model.eval(), "seeded random"


def reference_pair(tools, tiny: bool) -> tuple[torch.Tensor, torch.Tensor]:
    if tools is not None:
        left, right = tools.reference_inputs()
    else:                                   # no reference files: a seeded pair, right = left shifted by 4 px
        gen = torch.Generator().manual_seed(0)
        wide = torch.randn(1, 3, 256, 516, generator=gen)
        left, right = wide[..., :512].contiguous(), wide[..., 4:].contiguous()
    if tiny:
        h, w = TINY_REFERENCE
        left, right = left[..., :h, :w].contiguous(), right[..., :h, :w].contiguous()
    return left, right


def eval_output(model, left, right, device, dtype=None, channels_last=False) -> torch.Tensor:
    l, r = left.to(device), right.to(device)
    if channels_last:
        l, r = l.contiguous(memory_format=torch.channels_last), r.contiguous(memory_format=torch.channels_last)
    with torch.no_grad(), _autocast(device, dtype):
        out = model(l, r)
    _sync(device)
    return out.float().cpu()


def train_steps(name: str, tools, batch: dict, device, dtype, steps: int, lr: float = 1e-4) -> dict:
    """`steps` real optimizer steps (the trainer's loss and step) under autocast `dtype`; every loss finite?"""
    from stereo.train import compute_loss, optimizer_step
    model, _ = build(name, tools)
    model.to(device).train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-5, eps=1e-8)
    scaler = torch.amp.GradScaler(device.type, enabled=dtype == torch.float16)
    losses = []
    for _ in range(steps):
        optimizer.zero_grad(set_to_none=True)
        loss = compute_loss(model, model, batch, device, 192, _autocast(device, dtype), False)
        optimizer_step(loss, model, optimizer, scaler, 0.1, "value", 1.0)
        losses.append(float(loss.detach()))
    params_finite = all(bool(torch.isfinite(p).all()) for p in model.parameters())
    finite = all(math.isfinite(v) for v in losses) and params_finite
    return {"steps": steps, "first_loss": losses[0], "last_loss": losses[-1], "finite": finite,
            "params_finite": params_finite, "ok": finite}


def throughput(name: str, tools, batch: dict, device, dtype, repeats: int) -> dict:
    """Training steps/s (forward, loss, backward, AdamW step) and inference pairs/s at `batch`'s size."""
    from stereo.train import compute_loss, optimizer_step
    model, _ = build(name, tools)
    model.to(device)
    if device.type == "cuda":
        model.to(memory_format=torch.channels_last)
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-5)
    scaler = torch.amp.GradScaler(device.type, enabled=dtype == torch.float16)
    n = batch["left"].shape[0]

    def step():
        model.train()
        optimizer.zero_grad(set_to_none=True)
        loss = compute_loss(model, model, batch, device, 192, _autocast(device, dtype), device.type == "cuda")
        optimizer_step(loss, model, optimizer, scaler, 0.1, "value", 1.0)

    def infer():
        model.eval()
        with torch.no_grad(), _autocast(device, dtype):
            model(batch["left"].to(device), batch["right"].to(device))

    out = {"batch": n, "size": list(batch["left"].shape[-2:])}
    for label, fn, unit in (("train", step, "steps_per_s"), ("eval", infer, "pairs_per_s")):
        fn()                                   # warm-up (cuDNN autotuning, allocator)
        _sync(device)
        t0 = time.perf_counter()
        for _ in range(repeats):
            fn()
        _sync(device)
        seconds = (time.perf_counter() - t0) / repeats
        out[f"{label}_{unit}"] = (1.0 / seconds) if label == "train" else (n / seconds)
    if device.type == "cuda":
        out["peak_gib"] = torch.cuda.max_memory_allocated(device) / 2**30
    return out


def check_model(name: str, device: torch.device, tools, args, budget: Budget) -> dict:
    result: dict = {}
    model, weights = build(name, tools)
    result["weights"] = weights
    left, right = reference_pair(tools, args.tiny)
    crop = TINY_CROP if args.tiny else PAPER_CROP
    batch_size = 1 if args.tiny else PAPER_BATCH
    bm = _benchmark_models()
    batch = bm.real_batch(batch_size, crop[0], crop[1], getattr(model, "needs_superpixels", False))

    def section(key: str, fn) -> None:
        if budget.left() <= 0:
            result[key] = {"skipped": "time budget"}
            return
        t0 = time.perf_counter()
        try:
            result[key] = fn()
        except Exception as exc:  # a failure is a finding: report it, go on with the next section
            result[key] = {"ok": False, "error": f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"}
        result[key]["seconds"] = round(time.perf_counter() - t0, 2)

    cpu_out = eval_output(model, left, right, torch.device("cpu"))
    model.to(device)

    def reference():
        out = {"device_vs_cpu": compare(eval_output(model, left, right, device), cpu_out)}
        if weights == "upstream weight rule" and not args.tiny:
            stored = torch.from_numpy(tools.reference_output(name.replace("-", "_"))).view_as(cpu_out)
            out["cpu_vs_upstream"] = compare(cpu_out, stored)
        out["ok"] = all(v["ok"] for v in out.values())
        return out

    def autocast():
        fp32 = eval_output(model, left, right, device)
        out = {}
        for label, dtype in _dtypes(device).items():
            got = eval_output(model, left, right, device, dtype)
            out[label] = {**compare(got, fp32), "ok": bool(torch.isfinite(got).all())}
        out["ok"] = all(v["ok"] for v in out.values())
        return out

    def channels_last():
        model.to(memory_format=torch.channels_last)
        try:
            return compare(eval_output(model, left, right, device, channels_last=True),
                           eval_output(model.to(memory_format=torch.contiguous_format), left, right, device))
        finally:
            model.to(memory_format=torch.contiguous_format)

    def train():
        out = {label: train_steps(name, tools, batch, device, dtype, args.steps)
               for label, dtype in _dtypes(device).items()}
        out["ok"] = all(v["ok"] for v in out.values())
        return out

    def speed():
        reps = 1 if args.tiny else args.repeats
        return {label: throughput(name, tools, batch, device, dtype, reps)
                for label, dtype in (("fp32", None), ("bf16", torch.bfloat16))}

    def compiled():
        runner = torch.compile(model, backend=args.compile_backend)
        eager = eval_output(model, left, right, device)
        first = time.perf_counter()
        got = eval_output(runner, left, right, device)
        return {**compare(got, eager), "compile_and_first_run_s": round(time.perf_counter() - first, 2),
                "backend": args.compile_backend}

    for key, fn in (("reference", reference), ("autocast", autocast), ("channels_last", channels_last),
                    ("train", train), ("throughput", speed), ("compile", compiled)):
        section(key, fn)
    result["ok"] = all(v.get("ok", True) for v in result.values() if isinstance(v, dict) and "skipped" not in v)
    return result


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda", help="cuda (default) or cpu (the logic at --tiny sizes)")
    p.add_argument("--models", default=",".join(DEFAULT_MODELS), help="comma-separated model names")
    p.add_argument("--steps", type=int, default=20, help="training steps per autocast dtype (default 20)")
    p.add_argument("--repeats", type=int, default=5, help="timed iterations per throughput figure (default 5)")
    p.add_argument("--budget-s", type=float, default=450.0, help="sections that would start later are skipped")
    p.add_argument("--tiny", action="store_true", help="tiny sizes (64×128, batch 1) for a CPU check of the logic")
    p.add_argument("--compile-backend", default="inductor", help="torch.compile backend (default inductor)")
    p.add_argument("--out", default=None, help="also write the JSON here")
    return p.parse_args(argv)


def run(args: argparse.Namespace) -> dict:
    info = {"torch": torch.__version__, "device": args.device, "cuda_available": torch.cuda.is_available()}
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        return {**info, "ok": True, "ran": False,
                "message": "no CUDA device here: nothing checked (use --device cpu --tiny for the logic on the CPU)"}
    device = torch.device(args.device)
    if device.type == "cuda":
        torch.backends.cuda.matmul.allow_tf32 = False    # float32 comparisons mean float32
        torch.backends.cudnn.allow_tf32 = False
        info["gpu"] = torch.cuda.get_device_name(device)
    budget = Budget(args.budget_s)
    tools = _reference_tools()
    info["reference"] = "upstream weight rule" if tools is not None else "absent (seeded random weights)"
    models = {}
    for name in [m.strip() for m in args.models.split(",") if m.strip()]:
        models[name] = check_model(name, device, tools, args, budget)
        if device.type == "cuda":
            torch.cuda.empty_cache()
    return {**info, "ran": True, "models": models, "seconds": round(time.perf_counter() - budget.start, 1),
            "ok": all(m["ok"] for m in models.values())}


def main(argv: list[str] | None = None) -> int:
    """0: every check passed, or no CUDA device to check; 1: a check failed (the JSON says which)."""
    args = parse(argv)
    result = run(args)
    text = json.dumps(result, indent=1)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return 0 if result["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
