"""Ranking on a budget against the full ranking, on the full-scale demo corpus.

Runs, in one results folder: `rank --budget halving` (timed), then `rank --budget full`, which continues the
stopped fine-tunes from where they paused (timed: the remaining compute), then `rank --budget halving` again,
which now finds the full ranking in the store and measures its fidelity. Prints the compute spent (iterations ×
batch against the full budget, and the fine-tunes' measured seconds), Kendall's tau and the top-k agreement.
Goal of issue 13: top-3 identical and tau >= 0.8 for at most 40 % of the full ranking's iterations.

    python benchmarks/budget.py [--results DIR] [--eta 3] [--keep 3] [--at 0.1 0.33]
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import sys
import time
from pathlib import Path

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from orchestrator.results.budget import fidelity  # noqa: E402
from orchestrator.cli import main  # noqa: E402
from orchestrator.cli.demo import demo_config  # noqa: E402
from orchestrator.demo.corpus import build_demo_corpus  # noqa: E402
from orchestrator.store import DONE, Store  # noqa: E402


def rank(config: Path, results: Path, *extra: str) -> tuple[dict, float]:
    """One `orchestrate rank` (its --json object) and its wall time."""
    out = io.StringIO()
    start = time.perf_counter()
    with contextlib.redirect_stdout(out):
        code = main(["--config", str(config), "--results", str(results), "rank", "--json", "--quiet", *extra])
    seconds = time.perf_counter() - start
    if code != 0:
        raise SystemExit(f"rank {' '.join(extra)} exited {code}: {out.getvalue()[-2000:]}")
    return json.loads(out.getvalue()), seconds


def training_seconds(results: Path) -> float:
    """Measured seconds of every done fine-tune and segment node in the store."""
    store = Store(f"sqlite:///{(results / 'experiments.db').resolve()}")
    try:
        return sum(n.seconds or 0.0 for n in store.nodes() if n.kind in ("finetune", "segment") and n.state == DONE)
    finally:
        store.close()


def main_(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--results", type=Path, default=Path("results/bench-budget"))
    parser.add_argument("--eta", type=float, default=3.0)
    parser.add_argument("--keep", type=int, default=3)
    parser.add_argument("--at", type=float, nargs="*", default=None,
                        help="evaluation fractions (default: halving's rungs 1/eta^2, 1/eta)")
    args = parser.parse_args(argv)
    results = args.results.resolve()
    results.mkdir(parents=True, exist_ok=True)
    corpus = build_demo_corpus(results / "demo-data", quick=False)
    config = demo_config(corpus, quick=False, slots=max(1, min(4, os.cpu_count() or 1)))
    config["experiment"] = "budget-benchmark"
    config["evaluation"] = {"save_predictions": []}
    if args.at:
        config["evaluation"]["at"] = sorted(args.at)
    path = results / "budget.yaml"
    path.write_text(yaml.safe_dump(config, sort_keys=False))
    knobs = ("--eta", str(args.eta), "--keep", str(args.keep))

    halved, t_halving = rank(path, results, "--budget", "halving", *knobs)
    s_halving = training_seconds(results)
    full, t_full = rank(path, results, "--budget", "full")
    s_total = training_seconds(results)
    measured, _ = rank(path, results, "--budget", "halving", *knobs)

    b = measured["budget"]
    order = [e["dataset"] for e in measured["entries"]]
    f = fidelity(order, [e["dataset"] for e in full["entries"]], 3)   # the goal's top-3, whatever --keep is
    fine = config["schedule"]["finetune"]
    print(f"demo corpus, full scale: {len(full['entries'])} datasets, fine-tune {fine['iters']} iterations x batch "
          f"{fine['batch_size']}")
    for step in halved["rungs"]:
        print(f"  rung at {step['iteration']} iterations ({step['fraction']:.0%}): {len(step['alive'])} running, "
              f"K={step['k']}, stopped {', '.join(step['stopped']) or 'none'}")
    print(f"halving order: {' > '.join(e['dataset'] for e in measured['entries'])}")
    print(f"full order:    {' > '.join(e['dataset'] for e in full['entries'])}")
    print(f"iterations x batch: {b['iterations_spent']} of {b['iterations_full']} = {b['fraction']:.1%} of the full "
          f"ranking's")
    print(f"fine-tune seconds: halving {s_halving:.0f} s of {s_total:.0f} s for the full ranking "
          f"= {s_halving / s_total:.1%} (wall: halving {t_halving:.0f} s, continuing to full {t_full:.0f} s)")
    tau = f.get("kendall_tau")
    print(f"Kendall's tau {tau:.3f}; top-{f.get('top_k')} identical: {f.get('top_k_identical')} "
          f"({f.get('top_k_overlap')} in common)" if tau is not None else "no fidelity: full ranking incomplete")
    goal = f["top_k_identical"] and tau is not None and tau >= 0.8 and b["fraction"] <= 0.4
    print(f"goal (top-3 identical, tau >= 0.8, <= 40 % of the iterations): {'met' if goal else 'not met'}")
    print(json.dumps({"budget": b, "fidelity": f, "rungs": halved["rungs"], "training_seconds_halving": s_halving,
                      "training_seconds_full": s_total, "wall_halving_s": t_halving,
                      "wall_continue_s": t_full}))
    return 0


if __name__ == "__main__":
    sys.exit(main_())
