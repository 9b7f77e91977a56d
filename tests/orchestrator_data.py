"""Tiny on-disk stereo datasets and configurations for the orchestrator's tests (shared by several test files).

Each dataset is in the `list` format (a text file of `left right disp` lines, PFM disparity): random-texture
left images and right images shifted by a known integer disparity, so the ground truth is exact.
"""
from __future__ import annotations

import copy
from pathlib import Path

import cv2
import numpy as np
import yaml

from stereo.io import write_pfm


def write_list_dataset(root: Path, n: int = 3, size=(64, 96), disparity: int = 4, seed: int = 0) -> Path:
    """Write `n` pairs under `root` and return the list file (the dataset's root for the `list` format)."""
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    h, w = size
    lines = []
    for i in range(n):
        wide = rng.integers(0, 256, size=(h, w + disparity, 3), dtype=np.uint8)
        wide = cv2.GaussianBlur(wide, (3, 3), 0)
        left, right = wide[:, :w], wide[:, disparity:]   # right(x - d) = wide(x) = left(x)
        disp = np.full((h, w), float(disparity), np.float32)
        cv2.imwrite(str(root / f"{i}_l.png"), left[:, :, ::-1])
        cv2.imwrite(str(root / f"{i}_r.png"), right[:, :, ::-1])
        write_pfm(root / f"{i}_d.pfm", disp)
        lines.append(f"{i}_l.png {i}_r.png {i}_d.pfm")
    listed = root / "list.txt"
    listed.write_text("\n".join(lines) + "\n")
    return listed


def tiny_experiment(base: Path, *, train=("alpha", "beta"), benchmarks=(("bench1", "eth3d"), ("bench2", "middlebury")),
                    model="corr2d-s", iters=2, mix_iters=2, checkpoint_every=1, slots=2, lease=3.0,
                    samples=3, name="tiny", extra: dict | None = None) -> Path:
    """Write datasets (once) and a configuration for a small experiment under `base`; returns the YAML path."""
    data = base / "data"
    datasets = {}
    for i, ds in enumerate(["pre", *train, *[b for b, _ in benchmarks]]):
        listed = data / ds / "list.txt"
        if not listed.exists():
            write_list_dataset(data / ds, n=samples, disparity=2 + i % 4, seed=i)
        datasets[ds] = listed

    def spec(ds, label):
        return {"name": ds, "label": label, "format": "list", "root": str(datasets[ds]),
                "options": {"decoder": "pfm"}}

    schedule = {"iters": iters, "batch_size": 1, "crop": [32, 64],
                "checkpoint_every": checkpoint_every, "args": {"workers": 0, "log_every": 1}}
    config = {
        "experiment": name,
        "model": {"name": model},
        "pretrain": {"label": "SF", "dataset": spec("pre", "SF")},
        "train": [spec(ds, ds[:3].upper()) for ds in train],
        "benchmarks": [dict(spec(b, b.upper()), benchmark=bid) for b, bid in benchmarks],
        "schedule": {"pretrain": copy.deepcopy(schedule), "finetune": copy.deepcopy(schedule),
                     "mix": dict(copy.deepcopy(schedule), iters=mix_iters)},
        "executor": {"kind": "local", "gpus": 0, "slots": slots, "threads": 1, "lease_seconds": lease},
        "results": "results",
    }
    for key, value in (extra or {}).items():
        node = config
        parts = key.split(".")
        for p in parts[:-1]:
            node = node[p]
        node[parts[-1]] = value
    path = base / f"{name}.yaml"
    path.write_text(yaml.safe_dump(config, sort_keys=False))
    return path
