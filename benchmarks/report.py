"""Speed of `orchestrate report` on a large store (target: under 10 s).

The store is written once through the store's API (`Store.add_nodes`, `claim`, `finish`, `set_dataset_stats`)
and reused: `--experiments` experiments of the paper's graph (1 baseline + 11 singles + 11 mixes = 23 models, 92
evaluations: 115 nodes each; 87 experiments = 10,005 nodes), one model name per experiment (so the strategy
table spans them all). The reported experiment's evaluations hold `--images` per-image metrics each (default
1,000 per benchmark); the other experiments' evaluations hold `--other-images` (default 20) to keep the file
small. Then `report` runs in a fresh process for each format, and with `--ci` (1,000 bootstrap resamples).

    python benchmarks/report.py [--store /tmp/report-bench.db] [--experiments 87] [--images 1000]
"""
from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

B = ["kitti12", "kitti15", "middlebury", "eth3d"]
METRIC = {"kitti12": "d1", "kitti15": "d1", "middlebury": "bad2", "eth3d": "bad1"}
LABELS = ["FSD", "SC", "Tar", "CRE", "SP", "ST", "DR", "FT", "I2K", "VK2", "U4K"]
NAMES = ["FoundationStereo", "StereoCarla", "TartanAir", "CREStereo", "Spring", "Sintel", "DynamicReplica",
         "FallingThings", "InStereo2K", "VKITTI2", "UnrealStereo4K"]
MEANS = [4.27, 5.32, 7.02, 8.42, 8.96, 9.46, 11.34, 12.40, 12.88, 25.99, 31.27]


def _config(name: str, model: str) -> dict:
    return {"experiment": name, "model": {"name": model},
            "pretrain": {"label": "SF", "dataset": {"name": "SceneFlow", "label": "SF"}},
            "train": [{"name": n, "label": lab, "metadata": {"type": "Syn"}} for n, lab in zip(NAMES, LABELS)],
            "benchmarks": [{"name": b, "label": lab, "benchmark": b}
                           for b, lab in zip(B, ["K12", "K15", "Midd", "E3D"])]}


def _models(rng) -> list[tuple[str, str, list[str], int | None, list[float]]]:
    """(role, label, datasets, k, headline per benchmark) of the paper's 23 models, values near its table."""
    out = [("baseline", "SF", ["SceneFlow"], None, [8.67, 7.46, 16.36, 23.46])]
    for name, mean in zip(NAMES, MEANS):
        out.append(("single", name, [name], None, list(np.clip(rng.normal(mean, mean * 0.2, 4), 0.1, 99))))
    for k in range(1, 12):
        mean = 4.5 - 0.07 * k + rng.normal(0, 0.05)
        out.append(("mix", f"MIX {k}", NAMES[:k], k, list(np.clip(rng.normal(mean, 0.8, 4), 0.1, 99))))
    return out


def build(url: str, experiments: int, images: int, other_images: int, pred_dir: Path) -> None:
    from orchestrator.store import Store
    from stereo import io

    store = Store(url)
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    for e in range(experiments):
        name, model = ("paper", "nmrf") if e == 0 else (f"exp{e:03d}", f"model{e:03d}")
        exp = store.upsert_experiment(name, "stereo-anything", B, _config(name, model))
        n_img = images if e == 0 else other_images
        nodes, evals = [], {}
        for role, label, datasets, k, values in _models(rng):
            key = f"{name}:{label}".replace(" ", "")
            nodes.append({"key": key, "kind": role, "name": label, "spec": {"model": {"name": model}}, "deps": [],
                          "role": role, "label": label, "datasets": datasets, "k": k})
            for b, v in zip(B, values):
                per = np.clip(rng.gamma(2.0, v / 2.0, n_img), 0, 100)
                ev = {"model_key": key, "benchmark": b, "dataset": b, "protocol": "stereo-anything",
                      "metric": METRIC[b], "value": float(per.mean()), "mean": {METRIC[b]: float(per.mean())},
                      "images": [{"name": f"{b}_{i:04d}", "valid_pixels": 1000, METRIC[b]: float(x)}
                                 for i, x in enumerate(per)]}
                if e == 0 and b == "kitti15" and label in ("SF", "FoundationStereo", "MIX 10"):
                    pred = pred_dir / f"{key.replace(':', '_')}.pfm"
                    yy, xx = np.mgrid[0:375, 0:1242]
                    io.write_pfm(pred, (20 + 60 * yy / 375 + 5 * np.sin(xx / 40)).astype(np.float32) + len(label))
                    ev["predictions"] = {"kitti15_0000": str(pred)}
                evals[f"{key}@{b}"] = ev
                nodes.append({"key": f"{key}@{b}", "kind": "evaluate", "name": f"eval:{label}@{b}", "deps": [key],
                              "spec": {"model": {"name": model}}, "role": "eval", "label": f"{label}@{b}",
                              "datasets": datasets})
        store.add_nodes(nodes, exp)
        for n in nodes:
            store.claim(n["key"], "bench", 600)
            store.finish(n["key"], "bench", "done", result={}, evaluation=evals.get(n["key"]))
        if e == 0:
            edges = list(range(0, 701))
            for d in ["SceneFlow", *NAMES, *B]:
                counts = np.histogram(rng.gamma(2.0, 20.0, 200_000), bins=edges)[0].tolist()
                store.set_dataset_stats(exp, d, {"format": "x", "samples": 100, "resolutions": {"1280x720": 100},
                                                 "valid_pixels": 92_160_000, "nocc_pixels": 92_160_000,
                                                 "disparity": {"min": 0.1, "max": 699.0, "mean": 40.0,
                                                               "median": 33.0},
                                                 "histogram": {"edges": edges, "counts": counts}})
        if e % 10 == 0:
            print(f"  experiment {e + 1}/{experiments} written ({time.perf_counter() - t0:.0f} s)", file=sys.stderr)
    counts = store.counts()
    store.close()
    print(f"store built in {time.perf_counter() - t0:.0f} s: {sum(counts.values())} nodes", file=sys.stderr)


def timed(argv: list[str]) -> tuple[float, float]:
    """(wall seconds, CPU seconds) of one `orchestrate` process: on a shared machine the CPU time is the
    figure that does not depend on the neighbours' load."""
    env = dict(os.environ, MPLBACKEND="Agg")
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "orchestrator", *argv], check=True, env=env,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--store", default="/tmp/report-bench.db")
    ap.add_argument("--experiments", type=int, default=87)
    ap.add_argument("--images", type=int, default=1000)
    ap.add_argument("--other-images", type=int, default=20)
    ap.add_argument("--out", default="/tmp/report-bench")
    args = ap.parse_args()
    db = Path(args.store)
    url = f"sqlite:///{db.resolve()}"
    if not db.exists():
        pred_dir = db.with_suffix(".predictions")
        pred_dir.mkdir(parents=True, exist_ok=True)
        build(url, args.experiments, args.images, args.other_images, pred_dir)
    from orchestrator.store import Store
    store = Store(url, create=False)
    nodes = sum(store.counts().values())
    store.close()
    print(f"store {db}: {nodes} nodes; reported experiment 'paper' with {args.images} images per benchmark")
    for fmt, extra in (("markdown", []), ("latex", []), ("json", []), ("markdown", ["--ci"])):
        wall, cpu = timed(["--store", url, "report", "--experiment", "paper", "--format", fmt,
                           "--out", f"{args.out}/{fmt}{'-ci' if extra else ''}", *extra])
        print(f"report --format {fmt:8s} {' '.join(extra):4s}: wall {wall:6.2f} s, CPU {cpu:6.2f} s "
              f"(target < 10 s: CPU {cpu / 10:.2f}x, wall {wall / 10:.2f}x)")


if __name__ == "__main__":
    main()
