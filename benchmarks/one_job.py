"""One process per fine-tune across its segments against a process per segment: the wall time of the same ranking.

Builds the demo corpus (`--quick`: the tiny scale), writes its configuration with `evaluation.at` fractions and
runs, each in a fresh results folder, the same command twice: with `executor.hold_seconds=0` (every segment its
own job, as before) and with the default hold (a segment's process is handed the next one). Prints each wall
time, their ratio, how many processes trained the fine-tunes' links (distinct pids in the attempts files) and
whether every fine-tune's final weights are identical in both folders.

    python benchmarks/one_job.py [--quick] [--slots 2] [--at 0.25 0.5 1.0] [--budget halving] [--out DIR]
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import shutil
import sys
import time
from pathlib import Path

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from orchestrator.cli import main  # noqa: E402
from orchestrator.cli.demo import demo_config  # noqa: E402
from orchestrator.demo.corpus import build_demo_corpus  # noqa: E402
from orchestrator.running.jobs import ATTEMPTS_FILE  # noqa: E402


def run(config: Path, results: Path, hold: float, extra: list[str]) -> float:
    start = time.perf_counter()
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main(["--config", str(config), "--results", str(results), "--set", f"executor.hold_seconds={hold:g}",
                     "rank", "--quiet", *extra])
    if code != 0:
        raise SystemExit(f"rank exited {code}: {out.getvalue()[-2000:]}")
    return time.perf_counter() - start


def trainers(results: Path) -> tuple[int, int]:
    """(training links run, distinct processes that ran them) over the fine-tunes' run folders."""
    links, pids = 0, set()
    for folder in (results / "runs").iterdir():
        task = folder / "task.json"
        attempts = folder / ATTEMPTS_FILE
        if not task.is_file() or not attempts.is_file():
            continue
        if json.loads(task.read_text())["kind"] not in ("segment", "finetune"):
            continue
        for line in attempts.read_text().splitlines():
            links += 1
            pids.add(json.loads(line)["pid"])
    return links, len(pids)


def finals(results: Path) -> dict:
    import torch
    out = {}
    for final in (results / "runs").glob("*/final.pt"):
        if json.loads((final.parent / "task.json").read_text())["kind"] == "finetune":
            out[final.parent.name] = torch.load(final, weights_only=True)["model_state"]
    return out


def main_(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="the demo's tiny scale")
    parser.add_argument("--slots", type=int, default=2)
    parser.add_argument("--at", type=float, nargs="+", default=[0.25, 0.5, 1.0])
    parser.add_argument("--budget", default=None, help="a `rank --budget` strategy (default: the full ranking)")
    parser.add_argument("--out", type=Path, default=Path("results/bench-one-job"))
    args = parser.parse_args(argv)
    import torch
    args.out.mkdir(parents=True, exist_ok=True)
    corpus = build_demo_corpus(args.out / "demo-data", quick=args.quick)
    config = demo_config(corpus, quick=args.quick, slots=args.slots)
    config["evaluation"] = {"at": list(args.at)}
    path = args.out / "one-job.yaml"
    path.write_text(yaml.safe_dump(config, sort_keys=False))
    extra = ["--budget", args.budget] if args.budget else []
    seconds, weights = {}, {}
    for name, hold in (("process per segment", 0.0), ("one process", 600.0)):
        results = args.out / ("hold0" if hold == 0 else "hold")
        shutil.rmtree(results, ignore_errors=True)
        seconds[name] = run(path, results, hold, extra)
        links, processes = trainers(results)
        weights[name] = finals(results)
        print(f"{name:22s} {seconds[name]:7.1f} s   {links} training links in {processes} processes",
              file=sys.stderr)
    a, b = weights.values()
    same = a.keys() == b.keys() and all(all(torch.equal(a[k][p], b[k][p]) for p in a[k]) for k in a)
    ratio = seconds["one process"] / seconds["process per segment"]
    print(f"rank {' '.join(extra) or '(full)'} at {args.at}, {args.slots} slots, "
          f"{'quick' if args.quick else 'full'} demo: one process / process per segment = {ratio:.3f}; "
          f"final weights identical: {same}", file=sys.stderr)
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main_())
