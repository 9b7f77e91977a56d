"""Training iterations per second of each built-in network (the trainer's own step: forward, default loss,
backward, clipping by value, AdamW) at 352×640.

CPU: batch 2, eager and with torch.compile. CUDA (when present): also batch 16 in bf16 autocast, channels-last.
Run by hand; the machine's load average is printed because shared CPUs make the figures noisy.

    python benchmarks/train_step.py [--models corr2d-s,gwcnet] [--iters 3] [--warmup 1] [--no-compile]
"""
from __future__ import annotations

import argparse
import os
import time
from contextlib import nullcontext

import torch

from stereo.models import create_model, list_models
from stereo.train import compute_loss, optimizer_step


def trainable_models() -> list[str]:
    return [n for n in list_models() if getattr(create_model(n), "trainable", True)]


def synthetic_batch(batch: int, height: int, width: int, max_disp: int) -> dict:
    g = torch.Generator().manual_seed(0)
    return {"left": torch.randn(batch, 3, height, width, generator=g),
            "right": torch.randn(batch, 3, height, width, generator=g),
            "disp": torch.rand(batch, 1, height, width, generator=g) * (max_disp - 1),
            "valid": torch.ones(batch, 1, height, width, dtype=torch.bool)}


def iterations_per_second(name: str, batch: int, size: tuple[int, int], device: str, compile_: bool,
                          amp: str | None, iters: int, warmup: int) -> float:
    model = create_model(name).to(device).train()
    channels_last = device == "cuda"
    if channels_last:
        model.to(memory_format=torch.channels_last)
    runner = torch.compile(model) if compile_ else model
    optimizer = torch.optim.AdamW(model.parameters(), lr=5e-4, weight_decay=1e-5, eps=1e-8)
    scaler = torch.amp.GradScaler("cuda", enabled=amp == "fp16")
    autocast = torch.autocast("cuda", dtype={"bf16": torch.bfloat16, "fp16": torch.float16}[amp]) if amp else nullcontext()
    data = synthetic_batch(batch, *size, model.max_disp)

    def step():
        loss = compute_loss(runner, model, data, device, 192, autocast, channels_last)
        optimizer_step(loss, model, optimizer, scaler, 0.1)

    for _ in range(warmup):
        step()
    if device == "cuda":
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(iters):
        step()
    if device == "cuda":
        torch.cuda.synchronize()
    return iters / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--models", default=None, help="comma-separated (default: every trainable built-in)")
    p.add_argument("--height", type=int, default=352)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--iters", type=int, default=3, help="timed iterations per setting")
    p.add_argument("--warmup", type=int, default=1, help="untimed iterations first (compilation happens here)")
    p.add_argument("--no-compile", action="store_true", help="skip the torch.compile runs")
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's choice)")
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    names = args.models.split(",") if args.models else trainable_models()
    size = (args.height, args.width)
    load = os.getloadavg()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, load average {load[0]:.1f} "
          f"on {os.cpu_count()} CPUs, {size[0]}x{size[1]}")
    settings = [("cpu", 2, False, None)]
    if not args.no_compile:
        settings.append(("cpu", 2, True, None))
    if torch.cuda.is_available():
        settings += [("cuda", 16, False, "bf16")] + ([] if args.no_compile else [("cuda", 16, True, "bf16")])
    print(f"{'model':<16}{'device':<8}{'batch':>6}{'amp':>6}{'compile':>9}{'it/s':>10}{'vs eager':>10}")
    for name in names:
        eager: dict[tuple, float] = {}
        for device, batch, compile_, amp in settings:
            try:
                rate = iterations_per_second(name, batch, size, device, compile_, amp, args.iters, args.warmup)
            except Exception as exc:  # a benchmark reports a failing setting and goes on
                print(f"{name:<16}{device:<8}{batch:>6}{amp or '-':>6}{str(compile_):>9}  failed: {type(exc).__name__}: {exc}")
                continue
            key = (device, batch, amp)
            ratio = f"{rate / eager[key]:.2f}x" if compile_ and key in eager else "-"
            if not compile_:
                eager[key] = rate
            print(f"{name:<16}{device:<8}{batch:>6}{amp or '-':>6}{str(compile_):>9}{rate:>10.3f}{ratio:>10}", flush=True)


if __name__ == "__main__":
    main()
