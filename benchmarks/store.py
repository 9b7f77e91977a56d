"""Store speed: `export` on a store of 10,000 nodes, and a second `rank` on a complete store.

1. A SQLite store is filled through the Store API with an experiment of N model rows (singles and mixes), each
   evaluated on the four benchmarks with 20 per-image rows (N + 4N nodes in all, default 10,000), and the
   export (query + pandas CSV) is timed in this process and as `orchestrate export` (a fresh process).
2. A small real experiment (the tests' tiny list datasets, corr2d-s, 2 iterations) is run once by `rank`,
   then the second `rank` (everything stored: plans, fingerprints, no node runs) is timed as a fresh process.

    python benchmarks/store.py [--nodes 10000]
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

from orchestrator.cli.export import export_table, to_frame  # noqa: E402
from orchestrator.store import DONE, Store  # noqa: E402

BENCHMARKS = ["kitti12", "kitti15", "middlebury", "eth3d"]


def fill(store: Store, nodes: int) -> None:
    models = nodes // 5
    exp = store.upsert_experiment("bench", "stereo-anything", BENCHMARKS, {"benchmarks": []})
    rows = []
    for i in range(models):
        role = "single" if i % 2 else "mix"
        rows.append({"key": f"m{i:06d}", "kind": "finetune" if role == "single" else "mix", "name": f"model {i}",
                     "spec": {"kind": "finetune"}, "deps": [], "role": role, "label": f"D{i}", "datasets": [f"D{i}"],
                     "k": None if role == "single" else i})
        for b in BENCHMARKS:
            rows.append({"key": f"e{i:06d}{b}", "kind": "evaluate", "name": f"eval {i} {b}",
                         "spec": {"kind": "evaluate"}, "deps": [f"m{i:06d}"], "role": "eval", "label": f"D{i}@{b}"})
    store.add_nodes(rows, exp)
    from sqlalchemy import insert, update
    from orchestrator.store import Evaluation, ImageMetric, Node
    with store.session() as s:   # outcomes in bulk (the per-node claim/finish path is the scheduler benchmark's)
        s.execute(update(Node).values(state=DONE, result={"status": "ok", "outputs": {}}))
        evals = [{"id": n + 1, "node_key": r["key"], "model_key": r["deps"][0], "benchmark": r["key"][7:],
                  "dataset": r["key"][7:], "protocol": "stereo-anything", "metric": "d1",
                  "value": (n * 7919 % 1000) / 10.0, "metrics": {"d1": 1.0}, "n_images": 20}
                 for n, r in enumerate(r for r in rows if r["kind"] == "evaluate")]
        s.execute(insert(Evaluation), evals)
        s.execute(insert(ImageMetric), [{"evaluation_id": e["id"], "image": f"img{j}", "valid_pixels": 100,
                                         "metrics": {"d1": 1.0}} for e in evals for j in range(20)])


def time_export(tmp: Path, nodes: int) -> None:
    url = f"sqlite:///{tmp / 'big.db'}"
    store = Store(url)
    t = time.perf_counter()
    fill(store, nodes)
    print(f"filled {len(store.nodes())} nodes in {time.perf_counter() - t:.1f} s")
    t = time.perf_counter()
    table = export_table(store, store.experiment("bench"))
    csv = to_frame(table).to_csv(index=False)
    print(f"export in-process: {time.perf_counter() - t:.3f} s ({len(table['rows'])} rows, {len(csv)} bytes)")
    store.close()
    cfg = tmp / "bench.yaml"   # a configuration naming the experiment, for the command line
    from orchestrator_data import tiny_experiment
    src = tiny_experiment(tmp / "cfg", name="bench")
    cfg.write_text(src.read_text())
    t = time.perf_counter()
    out = subprocess.run([sys.executable, "-m", "orchestrator", "--config", str(cfg), "--store", url, "export"],
                         capture_output=True, text=True, cwd=REPO)
    assert out.returncode == 0, out.stderr
    print(f"`orchestrate export` on {nodes} nodes (fresh process): {time.perf_counter() - t:.3f} s")


def time_second_rank(tmp: Path) -> None:
    from orchestrator_data import tiny_experiment
    cfg = tiny_experiment(tmp / "rank")
    cmd = [sys.executable, "-m", "orchestrator", "--config", str(cfg), "rank", "--quiet"]
    t = time.perf_counter()
    first = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
    assert first.returncode == 0, first.stderr
    print(f"first `rank` (9 nodes trained/evaluated): {time.perf_counter() - t:.1f} s")
    t = time.perf_counter()
    second = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
    assert second.returncode == 0, second.stderr
    print(f"second `rank` on the complete store (fresh process): {time.perf_counter() - t:.3f} s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--nodes", type=int, default=10000)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        time_export(Path(tmp), args.nodes)
        time_second_rank(Path(tmp))


if __name__ == "__main__":
    main()
