"""Per registered model: seconds and peak memory of one eval forward and one training step (forward, the model's
own loss, backward; no optimizer step), printed beside upstream's figures as the ratio ours / upstream.

Conditions of upstream's figures (../shared/reference/openstereo-weights/<stem>.json, `cpu_timing_1_thread_256x512`,
OpenStereo at the recorded commit): CPU, one thread, batch 1, float32, 256×512. Also measured at 384×768 (no
upstream figure). `--gpu`: batch 2 in bf16 autocast on CUDA, when present. Input: a crop of the real SceneFlow
sample (../shared/data) with its GT and, for models that need them, its LSC super-pixel labels; random tensors
when the sample is absent. The images go through `stereo.transforms.collate` as in training and evaluation, so
they arrive channels-last strided (upstream's were contiguous NCHW); on the CPU the channels-last path is about
15 % faster for LightStereo and differs from the NCHW one by ~1e-4 px. Each (model, size) runs in a fresh process, so the peak resident memory (ru_maxrss) is
its own. Models come from the registry (every model with parameters), so new ones appear without edits here.

    python benchmarks/models.py [--models lightstereo-s,nmrf-swint] [--sizes 256x512,384x768] [--repeats 3] [--gpu]
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from contextlib import nullcontext
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
REFERENCE = REPO.parent / "shared" / "reference" / "openstereo-weights"
SCENEFLOW = REPO.parent / "shared" / "data" / "SceneFlow"


def upstream_figures(name: str) -> dict | None:
    """Upstream's process-CPU-time medians (s) for a model whose manifest exists (lightstereo-s →
    lightstereo_s.json). CPU time, not wall time: on a shared, oversubscribed machine wall time mostly measures
    the other tenants (the manifests have both; at one thread on an idle machine they agree)."""
    path = REFERENCE / f"{name.replace('-', '_')}.json"
    if not path.is_file():
        return None
    timing = json.loads(path.read_text()).get("cpu_timing_1_thread_256x512") or {}
    return {"eval": timing.get("eval_forward_s", {}).get("cpu_median"),
            "train": timing.get("train_step_s", {}).get("cpu_median")}


def weighted_models() -> list[str]:
    from stereo.models import create_model, list_models
    return [n for n in list_models() if any(True for _ in create_model(n).parameters())]


def real_batch(batch: int, height: int, width: int, needs_superpixels: bool) -> dict:
    """The SceneFlow sample's top-left crop (GT, labels) as a collated batch; random data without the sample."""
    from stereo.transforms import collate
    try:
        from stereo.datasets import build_dataset
        sample = build_dataset("sceneflow", SCENEFLOW)[0]
    except Exception:  # no sample here: random images and disparities of the same shapes
        rng = np.random.default_rng(0)
        sample = {"left": rng.integers(0, 256, (height, width, 3), np.uint8),
                  "right": rng.integers(0, 256, (height, width, 3), np.uint8),
                  "disp": rng.uniform(1, 150, (height, width)).astype(np.float32), "name": "random"}
        sample["valid"] = sample["nocc"] = np.ones((height, width), bool)
    if needs_superpixels:
        from stereo.superpixels import LABEL_KEY, lsc_labels
        sample[LABEL_KEY] = lsc_labels(sample["left"])
    crop = {k: (np.ascontiguousarray(v[:height, :width]) if isinstance(v, np.ndarray) else v)
            for k, v in sample.items()}
    return collate([crop] * batch)


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def measure_one(name: str, height: int, width: int, repeats: int, gpu: bool) -> dict:
    """Median CPU seconds (process time; wall seconds on CUDA) and median wall seconds of eval forward and train
    step, and the process's peak RSS (MiB; on CUDA the peak allocated GPU memory) after each."""
    from stereo.models import create_model
    from stereo.train import compute_loss
    device = torch.device("cuda" if gpu else "cpu")
    batch_size = 2 if gpu else 1
    model = create_model(name).to(device)
    batch = real_batch(batch_size, height, width, getattr(model, "needs_superpixels", False))
    autocast = torch.autocast("cuda", dtype=torch.bfloat16) if gpu else nullcontext()
    sync = torch.cuda.synchronize if gpu else (lambda: None)

    def eval_forward():
        model.eval()
        with torch.no_grad(), autocast:
            model(batch["left"].to(device), batch["right"].to(device))

    def train_step():
        model.train()
        model.zero_grad(set_to_none=True)
        loss = compute_loss(model, model, batch, device, 192, autocast, False)
        loss.backward()

    out = {"model": name, "size": f"{height}x{width}", "batch": batch_size, "device": str(device)}
    for label, fn in (("eval", eval_forward), ("train", train_step)):
        if gpu:
            torch.cuda.reset_peak_memory_stats()
        fn()                                              # warm-up (allocator, oneDNN primitives)
        times, cpu = [], []
        for _ in range(repeats):
            sync()
            t0, c0 = time.perf_counter(), time.process_time()
            fn()
            sync()
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
        out[f"{label}_wall_s"] = float(np.median(times))
        out[f"{label}_s"] = out[f"{label}_wall_s"] if gpu else float(np.median(cpu))
        out[f"{label}_peak_mib"] = (torch.cuda.max_memory_allocated() / 2**20) if gpu else peak_rss_mib()
    return out


def run_child(name: str, size: str, repeats: int, gpu: bool, threads: int) -> dict:
    cmd = [sys.executable, __file__, "--one", name, "--sizes", size, "--repeats", str(repeats),
           "--threads", str(threads)] + (["--gpu"] if gpu else [])
    env = {**os.environ, "PYTHONPATH": f"{REPO}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
           "OMP_NUM_THREADS": str(threads)}
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        return {"model": name, "size": size, "error": (proc.stderr.strip().splitlines() or ["?"])[-1]}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def ratio(ours: float | None, theirs: float | None) -> str:
    return f"{ours / theirs:.2f}" if ours and theirs else "-"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--models", default=None, help="comma-separated (default: every registered model with weights)")
    p.add_argument("--sizes", default="256x512,384x768", help="comma-separated HxW (default 256x512,384x768)")
    p.add_argument("--repeats", type=int, default=3, help="timed runs per figure, the median is shown")
    p.add_argument("--threads", type=int, default=1, help="torch threads on the CPU (default 1, upstream's)")
    p.add_argument("--gpu", action="store_true", help="batch 2, bf16 autocast on CUDA instead of the CPU")
    p.add_argument("--json", action="store_true", help="also print every row as one JSON object at the end")
    p.add_argument("--one", default=None, help=argparse.SUPPRESS)   # child process: one model, one size
    args = p.parse_args()
    if args.gpu and not torch.cuda.is_available():
        sys.exit("--gpu: CUDA is not available on this machine")
    if args.one:
        torch.set_num_threads(args.threads)
        h, w = map(int, args.sizes.split("x"))
        print(json.dumps(measure_one(args.one, h, w, args.repeats, args.gpu)))
        return
    names = args.models.split(",") if args.models else weighted_models()
    load = os.getloadavg()
    where = "CUDA " + torch.cuda.get_device_name() if args.gpu else f"CPU, {args.threads} thread(s)"
    print(f"torch {torch.__version__}, {where}, load average {load[0]:.1f} on {os.cpu_count()} CPUs; "
          f"seconds = median process CPU time ({'wall time on CUDA' if args.gpu else 'wall time in brackets'}); "
          f"ratio = ours / upstream (upstream: CPU, 1 thread, batch 1, 256x512)")
    print(f"{'model':<16}{'size':>9}{'batch':>6}{'eval s':>9}{'(wall)':>8}{'upstr.':>8}{'ratio':>7}{'peak MiB':>10}"
          f"{'train s':>9}{'(wall)':>8}{'upstr.':>8}{'ratio':>7}{'peak MiB':>10}")
    rows = []
    for name in names:
        theirs = upstream_figures(name) or {}
        for size in args.sizes.split(","):
            row = run_child(name, size, args.repeats, args.gpu, args.threads)
            rows.append(row)
            if "error" in row:
                print(f"{name:<16}{size:>9}  failed: {row['error']}", flush=True)
                continue
            same = size == "256x512" and not args.gpu and args.threads == 1
            up_e, up_t = (theirs.get("eval"), theirs.get("train")) if same else (None, None)
            print(f"{name:<16}{size:>9}{row['batch']:>6}{row['eval_s']:>9.3f}{row['eval_wall_s']:>8.3f}"
                  f"{(f'{up_e:.3f}' if up_e else '-'):>8}{ratio(row['eval_s'], up_e):>7}{row['eval_peak_mib']:>10.0f}"
                  f"{row['train_s']:>9.3f}{row['train_wall_s']:>8.3f}{(f'{up_t:.3f}' if up_t else '-'):>8}"
                  f"{ratio(row['train_s'], up_t):>7}{row['train_peak_mib']:>10.0f}", flush=True)
    if args.json:
        print(json.dumps({"rows": rows}))


if __name__ == "__main__":
    main()
