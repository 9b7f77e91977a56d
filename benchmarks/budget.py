"""Ranking on a budget against the full ranking, on the full-scale demo corpus.

Runs, in one results folder: `rank --budget halving` (timed), then `rank --budget full`, which continues the
stopped fine-tunes from where they paused (timed: the remaining compute), then `rank --budget halving` again,
which now finds the full ranking in the store and measures its fidelity. Prints the compute spent (iterations ×
batch against the full budget, and the fine-tunes' measured seconds), Kendall's tau and the top-k agreement.
Goal of issue 13: top-3 identical and tau >= 0.8 for at most 40 % of the full ranking's iterations.

    python benchmarks/budget.py [--results DIR] [--eta 3] [--keep 3] [--at 0.1 0.33]

`--replay` instead replays a grid of strategies (`GRID`) offline, in seconds, on the parametric curve families
(`orchestrator.results.families`, `--replicates` each) and on any recorded curve files (`--curves FILE`, e.g. a
demo curve study exported with `orchestrate export --curves --per-image`), and prints per source each strategy's
compute, make-span on `--slots`, Kendall's tau, top-3 recall and regret (mean and 95 % interval over replicates)
beside the noise ceiling; the strategy x family table of tau and compute with each strategy's worst family; the
default chosen by `choose` (the rule is in its docstring); and, for the paper's experiment (11 datasets x 31,250
iterations at batch 16, NMRF-SwinT), the GPU-hours of the full ranking and of the default from a step time:
`--step-seconds S` (stated), or the nmrf-swint batch-16 measurement of `orchestrate models bench` in the step
timings of `--timings-store URL` (measured, scaled to batch 16 at 352x640). `--figure PNG` draws the frontier.

    python benchmarks/budget.py --replay [--curves FILE ...] [--slots 4] [--replicates 5] [--figure F.png]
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


# the strategies the frontier is drawn from (rungs where both the families and a demo curve study recorded)
GRID = ("full",
        "topk:k=1,f=0.1", "topk:k=3,f=0.1", "topk:k=5,f=0.1", "topk:k=5,f=0.2", "topk:k=6,f=0.33",
        "halving:rungs=0.1/0.33", "halving:rungs=0.1/0.33,confidence=no", "halving:eta=2,keep=4,rungs=0.1/0.33",
        "halving:eta=2,keep=4,rungs=0.2/0.5", "halving:eta=2,keep=4,rungs=0.2/0.5,confidence=no",
        "extrapolate:rungs=0.1/0.33", "extrapolate:eta=2,keep=4,rungs=0.1/0.33", "extrapolate:rungs=0.2/0.5",
        "extrapolate:eta=2,keep=4,rungs=0.2/0.5",
        "hyperband:rungs=0.1/0.33", "hyperband:eta=2,keep=4,rungs=0.2/0.5",
        "halving:eta=4,keep=1,rungs=0.1/0.33,confidence=no", "asha:eta=4,keep=1,rungs=0.1/0.33",
        "asha:rungs=0.1/0.33", "asha:eta=2,keep=4,rungs=0.1/0.33", "asha:eta=2,keep=4,rungs=0.2/0.5")

#: the paper's ranking experiment (experiments.yaml: schedule.finetune; 11 training datasets)
PAPER = {"datasets": 11, "iters": 31250, "batch": 16, "crop": (352, 640), "model": "nmrf-swint"}
STATED_STEP_S = 1.0


def choose(results: dict[str, dict], max_compute: float = 0.5) -> tuple[str | None, dict]:
    """The default: among the non-full strategies whose compute, averaged over the sources, is at most
    `max_compute` (an adaptive rule may spend more where it cannot tell the datasets apart), the one whose worst
    source is best, measured as the gap of its mean tau to the full strategy's tau on that source (the full
    ranking's own fidelity, measured as every strategy's is: like for like; the noise ceiling of disjoint
    replicate halves, `stats.noise_ceiling`, is printed beside it); ties by lower mean compute. A strategy not
    replayable on a source (its rungs not recorded there) is judged on the others. Returns (spec, {spec: {"worst_gap",
    "worst_source", "compute" (the most on one source), "mean_compute"}})."""
    specs = list(dict.fromkeys(s["strategy"] for r in results.values() for s in r["strategies"]))
    table = {}
    for spec in specs:
        gaps, computes = {}, []
        for source, r in results.items():
            by = {s["strategy"]: s for s in r["strategies"]}
            if spec not in by:                       # not replayable there (rungs not recorded)
                continue
            ceiling = by["full"]["kendall_tau"]["mean"] if "full" in by else 1.0
            gaps[source] = by[spec]["kendall_tau"]["mean"] - ceiling
            computes.append(by[spec]["compute_fraction"]["mean"])
        worst = min(gaps, key=gaps.get)
        table[spec] = {"worst_gap": gaps[worst], "worst_source": worst, "compute": max(computes),
                       "mean_compute": sum(computes) / len(computes)}
    eligible = [s for s in specs if s != "full" and table[s]["mean_compute"] <= max_compute]
    if not eligible:
        return None, table
    return max(eligible, key=lambda s: (round(table[s]["worst_gap"], 3), -table[s]["mean_compute"])), table


def step_time(args) -> tuple[float, str]:
    """(seconds per training step of NMRF-SwinT at batch 16, where the figure comes from)."""
    if args.timings_store:
        from orchestrator.running.timings import scale, timings
        store = Store(args.timings_store, create=False)
        try:
            found = [t for t in timings(store, model=PAPER["model"]) if t.train_step_s and t.device != "cpu"]
        finally:
            store.close()
        if found:
            t = max(found, key=lambda t: t.measured_at)
            return scale(t, PAPER["batch"], PAPER["crop"]), (
                f"measured: `models bench` {t.model} on {t.device_name} at batch {t.batch}, crop "
                f"{t.crop[0]}x{t.crop[1]}, {t.train_step_s:.3f} s/step, scaled to batch 16 at 352x640")
        print(f"no GPU step timing of {PAPER['model']} in {args.timings_store}: using the stated figure",
              file=sys.stderr)
    if args.step_seconds is not None:
        return args.step_seconds, "stated (--step-seconds)"
    return STATED_STEP_S, ("stated, not measured: an assumed 1.0 s per step of batch 16 on one GPU (no GPU "
                           "measurement of NMRF-SwinT exists here and ../shared/reference/ gives none); the "
                           "GPU-hours scale linearly with it: give --step-seconds or --timings-store")


def _cell(entry: dict, pct: bool = False) -> str:
    if entry["mean"] is None:
        return "-"
    f = (lambda v: f"{100 * v:.0f}%") if pct else (lambda v: f"{v:.2f}")
    return f(entry["mean"]) + (f" [{f(entry['interval'][0])},{f(entry['interval'][1])}]" if entry["interval"] else "")


def replay_main(args) -> int:
    from orchestrator.results.curves import read_curves
    from orchestrator.results.families import FAMILIES, family_curves
    from orchestrator.planning.segments import segment_iterations
    from orchestrator.results.strategies import parse_strategy, simulate
    strategies = [(s, parse_strategy(s)) for s in GRID]
    sources = {f: family_curves(f, seed=args.seed, replicates=args.replicates) for f in FAMILIES}
    for path in args.curves or []:
        sets = read_curves(path)
        sources[f"{sets[0].experiment} ({Path(path).name})"] = sets
    results = {}
    for name, sets in sources.items():
        recorded = sorted(set.intersection(*(set(c.fractions()) for c in sets)))
        iters = sets[0].iters
        points = {round(x * iters) for x in recorded}
        # a strategy whose rungs the source did not record (in every replicate) cannot be replayed on it: n/a
        fits = [(spec, st) for spec, st in strategies
                if set(segment_iterations(st.fractions(recorded), iters)) <= points]
        r = simulate(fits, sets, top=3, slots=args.slots)
        results[name] = r
        c = r["noise_ceiling"]
        print(f"\n== {name}: {len(sets)} replicate(s), {len(sets[0].datasets)} datasets, {sets[0].iters} "
              f"iterations, recorded at {', '.join(f'{x:.3g}' for x in recorded)}; noise ceiling tau "
              f"{_cell(c['kendall_tau']) if c else 'unknown'}, top-3 {_cell(c['top_k_recall']) if c else '-'}")
        print(f"{'strategy':<46}{'compute':>16}{'span':>6}{'tau':>19}{'top-3':>19}{'regret':>21}")
        for s in r["strategies"]:
            print(f"{s['strategy']:<46}{_cell(s['compute_fraction'], True):>16}"
                  f"{100 * s['makespan_fraction']['mean']:>5.0f}%{_cell(s['kendall_tau']):>19}"
                  f"{_cell(s['top_k_recall']):>19}{_cell(s['regret']):>21}")
    chosen, table = choose(results, args.max_compute)
    names = list(results)
    short = {n: n.split(" (")[0].replace("family-", "")[:13] for n in names}
    print(f"\n== tau / compute per strategy and source (slots {args.slots}); worst: lowest tau minus the "
          f"full strategy's tau on the source")
    print(f"{'strategy':<46}" + "".join(f"{short[n]:>14}" for n in names) + "  worst")
    for spec, _ in strategies:
        cells = []
        for n in names:
            s = next((x for x in results[n]["strategies"] if x["strategy"] == spec), None)
            cells.append("n/a" if s is None else
                         f"{s['kendall_tau']['mean']:.2f}/{100 * s['compute_fraction']['mean']:.0f}%")
        t = table[spec]
        print(f"{spec:<46}" + "".join(f"{c:>14}" for c in cells) +
              f"  {short[t['worst_source']]} ({t['worst_gap']:+.2f})")
    print("\n== the robust frontier: per compute cap, the strategy whose worst source is best (gap of its tau to "
          "the full strategy's tau on that source)")
    for cap in (0.2, 0.4, 0.6, 0.8):
        best, _ = choose(results, cap)
        print(f"  <= {100 * cap:.0f} %: " + (f"{best} (worst gap {table[best]['worst_gap']:+.2f} on "
                                             f"{table[best]['worst_source']}, compute "
                                             f"{100 * table[best]['mean_compute']:.0f} % on average, at most "
                                             f"{100 * table[best]['compute']:.0f} %)" if best else "none"))
    print(f"\ndefault by the rule (best worst-case gap to the full strategy's tau at <= "
          f"{100 * args.max_compute:.0f} % compute "
          f"on average over the sources): "
          f"{chosen} (worst gap {table[chosen]['worst_gap']:+.2f} on {table[chosen]['worst_source']}, compute "
          f"{100 * table[chosen]['mean_compute']:.0f} % on average, at most {100 * table[chosen]['compute']:.0f} %)"
          if chosen else f"\nno strategy within {100 * args.max_compute:.0f} % compute on average")
    step, where = step_time(args)
    full_h = PAPER["datasets"] * PAPER["iters"] * step / 3600
    print(f"\npaper scale ({PAPER['datasets']} datasets x {PAPER['iters']:,} iterations x batch {PAPER['batch']}, "
          f"{PAPER['model']}), step {step:.3f} s ({where}):")
    print(f"  full ranking: {full_h:,.1f} GPU-hours")
    if chosen:
        share = table[chosen]["mean_compute"]
        print(f"  {chosen}: {share * full_h:,.1f} GPU-hours ({100 * share:.0f} % of the iterations, its mean over "
              f"the sources above; {table[chosen]['compute'] * full_h:,.1f} on its most expensive source)")
        for name, r in results.items():
            if name not in FAMILIES:
                by = {x["strategy"]: x for x in r["strategies"]}
                if chosen in by:
                    c = by[chosen]["compute_fraction"]["mean"]
                    print(f"  {chosen} at the share it spent on {name}: {c * full_h:,.1f} GPU-hours "
                          f"({100 * c:.0f} %)")
    if args.figure:
        from orchestrator.report.figures import _save, frontier_figure
        key = args.figure_source or names[-1]
        fig = frontier_figure(results[key], title=f"{key}: {len(sources[key])} replicates, {args.slots} slot(s)")
        _save(fig, Path(args.figure).with_suffix(""), ("png",))
        print(f"\nfrontier of {key}: {args.figure}")
    if args.json:
        Path(args.json).write_text(json.dumps({"results": {n: {k: v for k, v in r.items()} for n, r in
                                                           results.items()}, "choice": chosen,
                                               "table": table, "step_seconds": step, "step_source": where,
                                               "paper_full_gpu_hours": full_h}, default=str))
    return 0


def main_(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--replay", action="store_true", help="replay the strategy grid offline (see above)")
    parser.add_argument("--curves", action="append", metavar="FILE", help="--replay: a recorded curve file too")
    parser.add_argument("--slots", type=int, default=4, help="--replay: slots of the make-span (default 4)")
    parser.add_argument("--replicates", type=int, default=5, help="--replay: replicates per family (default 5)")
    parser.add_argument("--seed", type=int, default=0, help="--replay: the families' seed")
    parser.add_argument("--step-seconds", type=float, default=None, help="--replay: stated NMRF-SwinT step time")
    parser.add_argument("--timings-store", default=None, metavar="URL",
                        help="--replay: a store whose step timings hold a GPU `models bench` of nmrf-swint")
    parser.add_argument("--max-compute", type=float, default=0.5,
                        help="--replay: the default's compute cap on every source (default 0.5)")
    parser.add_argument("--figure", default=None, metavar="PNG", help="--replay: write the frontier figure")
    parser.add_argument("--figure-source", default=None, help="--replay: whose frontier (default: the last)")
    parser.add_argument("--json", default=None, metavar="FILE", help="--replay: every number as JSON")
    parser.add_argument("--results", type=Path, default=Path("results/bench-budget"))
    parser.add_argument("--eta", type=float, default=3.0)
    parser.add_argument("--keep", type=int, default=3)
    parser.add_argument("--at", type=float, nargs="*", default=None,
                        help="evaluation fractions (default: halving's rungs 1/eta^2, 1/eta)")
    args = parser.parse_args(argv)
    if args.replay:
        return replay_main(args)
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
