"""A stand-in for a foreign code base's trainer and predictor, driven by `orchestrator.running.external` in the tests.

It deliberately imports nothing from this project: it reads the train list and its JSON sidecar as any other
code base would (the documented format), decodes the ground truth with its own readers, and "trains" the
simplest disparity model there is — one constant, the pooled mean of the supervised ground truth
(0 < gt < max_disp), blended with the initial model's constant when one is given. The predictor writes that
constant as a PFM per listed image. Usage:

  external_trainer_example.py train --list L --meta M --iters N --out DIR --seed S [--init CKPT] [--pointer]
  external_trainer_example.py predict --images L --checkpoint CKPT --out DIR
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np


def read_pfm(path: str) -> np.ndarray:
    with open(path, "rb") as fh:
        data = fh.read()
    tokens, offset = [], 0
    while len(tokens) < 4:
        end = data.index(b"\n", offset)
        tokens += data[offset:end].split()
        offset = end + 1
    kind, width, height, scale = tokens[0], int(tokens[1]), int(tokens[2]), float(tokens[3])
    channels = 3 if kind == b"PF" else 1
    arr = np.frombuffer(data, "<f4" if scale < 0 else ">f4", width * height * channels, offset)
    return np.flipud(arr.reshape(height, width, channels)[..., 0]).astype(np.float32)


def write_pfm(path: Path, arr: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as fh:
        fh.write(b"Pf\n%d %d\n-1.0\n" % (arr.shape[1], arr.shape[0]))
        fh.write(np.flipud(arr).astype("<f4").tobytes())


def decode(path: str, decoder: str, scale: float) -> np.ndarray:
    """Disparity in px with NaN where there is no GT, for the decoders this example supports."""
    if decoder == "pfm":
        disp = read_pfm(path)
    elif decoder in ("kitti", "png16"):
        raw = cv2.imread(path, cv2.IMREAD_UNCHANGED)
        disp = np.where(raw > 0, raw.astype(np.float32), np.nan)
    else:
        raise SystemExit(f"external_trainer_example: decoder {decoder!r} is not supported")
    disp = disp / scale
    return np.where(np.isfinite(disp) & (disp > 0), disp, np.nan)


def train(args) -> int:
    meta = json.loads(Path(args.meta).read_text())
    lines = Path(args.list).read_text().split("\n")
    total, count = 0.0, 0
    for group in meta["groups"]:
        for number in range(group["first_line"], group["first_line"] + group["count"]):
            left, right, disp_path = lines[number - 1].split()
            gt = decode(disp_path, group["decoder"], group["scale"])
            keep = np.isfinite(gt) & (gt < meta["max_disp"])
            total += float(gt[keep].astype(np.float64).sum())
            count += int(keep.sum())
        print(f"read {group['count']} samples of {group['source']} ({group['decoder']} / {group['scale']:g})")
    value = total / count
    init_value = None
    if args.init:
        init_value = json.loads(Path(args.init).read_text())["disparity"]
        value = 0.5 * (value + init_value)
    for step in range(1, args.iters + 1):
        if step == args.iters or step % max(1, args.iters // 4) == 0:
            print(f"iter {step}/{args.iters} disparity {value:.4f}")
    out = Path(args.out)
    name = "weights/final.json" if args.pointer else "checkpoint.json"
    (out / name).parent.mkdir(parents=True, exist_ok=True)
    (out / name).write_text(json.dumps({"disparity": value, "iters": args.iters, "seed": args.seed,
                                        "init_disparity": init_value, "pixels": count,
                                        "samples": meta["samples"]}))
    if args.pointer:
        (out / "CHECKPOINT").write_text(name + "\n")
    return 0


def predict(args) -> int:
    value = json.loads(Path(args.checkpoint).read_text())["disparity"]
    for line in Path(args.images).read_text().splitlines():
        if not line.strip():
            continue
        name, left, _right = line.split()
        height, width = cv2.imread(left, cv2.IMREAD_UNCHANGED).shape[:2]
        write_pfm(Path(args.out) / f"{name}.pfm", np.full((height, width), value, np.float32))
    print("predictions written")
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="mode", required=True)
    t = sub.add_parser("train")
    t.add_argument("--list", required=True)
    t.add_argument("--meta", required=True)
    t.add_argument("--iters", type=int, required=True)
    t.add_argument("--out", required=True)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--init", default="")
    t.add_argument("--pointer", action="store_true", help="name the checkpoint in OUT/CHECKPOINT")
    p = sub.add_parser("predict")
    p.add_argument("--images", required=True)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    return train(args) if args.mode == "train" else predict(args)


if __name__ == "__main__":
    sys.exit(main())
