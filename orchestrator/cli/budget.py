"""`orchestrate budget simulate`: budget strategies replayed on recorded learning curves (never trains, never
writes to the store): each strategy's compute, the ranking it returns and its fidelity to the full ranking."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from orchestrator.cli.common import emit_json
from stereo.errors import StereoError

EPILOG = """\
Strategies (repeat --strategy; default: full, topk, halving, halving:confidence=no, extrapolate, hyperband, asha):
  full                          every fine-tune to the end
  topk:k=3,f=0.1                all to fraction f (default: the smallest recorded), then the k best to the end
  halving:eta=3,keep=3          successive halving as `rank --budget halving` runs it (confidence=yes: stop only
                                datasets confidently worse than the K-th best; level=0.95, n_boot=1000, seed=0)
  halving:confidence=no         plain successive halving: stop every dataset below the K-th
  halving:rungs=0.25/0.5        decide at these fractions (default: the recorded ones below 1, else 1/eta^2, 1/eta)
  extrapolate:eta=3,keep=3      as plain halving, ranking by the final error a power law fitted to the points seen
                                so far predicts (min_points=2: no decision before two points)
  hyperband:eta=3,keep=3        a plain halving bracket starting at each rung (confidence=yes for the rule);
                                each dataset ends at the furthest point a bracket took it to
  asha:eta=3,keep=3             asynchronous successive halving: a dataset that finished a rung goes on at once
                                if it is in the top floor(n/eta) of the n that finished the rung so far (once no
                                more can reach the rung: the top max(keep, ceil(n/eta))); no slot waits for a rung

Make-span (--slots N, default 1): the schedule of each strategy on N slots, a segment taking time equal to its
iterations (evaluations, start-up and queue waits not counted): synchronous strategies wait at each rung for every
dataset they run there; asha fills a free slot at once. Printed as the share of the full ranking's make-span on
the same N slots ("span"); the JSON adds it in iterations ("makespan").

Curves: the experiment's own (the store of --config / --results), or --curves FILE in the format of
`orchestrate export --curves [--per-image]` (per-image lines let the confidence rule resample images), or
--family NAME: a parametric family that stresses a strategy, generated from --seed with --replicates replicates
(11 datasets, 4 benchmarks x 20 images, evaluated at 10/20/33/50/100 % of 1,000 iterations x batch 16):
  smooth          one speed for all: the order at 10 % is the final order
  late-crossing   two slow starters end first and third (they look worst early)
  plateau         one shared plateau until a third of the schedule, then each falls to its own final error
  noisy-early     smooth, with extra noise on the early points (the peak learning rate's)
  diverging       one dataset looks best up to a third, then diverges and ends worst
`orchestrate budget families --out DIR` writes them as curve files (the export format, per-image lines).
Fidelity is against the full ranking of the other replicates' final points where the file has several
replicates, else of the same replicate's (the JSON's "reference" says which). With several replicates each
strategy is also replayed on the replicate means ("over_replicates" in the JSON, a table of its own): what
`rank --budget S` decides with `replicates: N`, compute counting every replicate.
"""


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "budget", help="budget strategies replayed on recorded learning curves: compute, fidelity",
        description="Budget strategies for the ranking, replayed offline on recorded learning curves.")
    sub = p.add_subparsers(dest="budget_command", metavar="COMMAND", required=True)
    s = sub.add_parser(
        "simulate", help="replay strategies on recorded curves: compute, ranking, Kendall's tau, top-k, regret",
        description="Replay budget strategies on recorded learning curves with the same code `rank --budget` "
                    "runs, and report for each its compute (iterations x batch against the full budget), the "
                    "ranking it returns and its fidelity to the full ranking (Kendall's tau, top-k recall, "
                    "regret: the full-budget error of its first minus the best's), as mean and 95 % interval "
                    "over replicates. Reads only; exit 2 on a bad curve file or strategy.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    s.add_argument("--curves", metavar="FILE", default=None,
                   help="a curve file (csv or parquet, the `export --curves` format); default: the experiment's "
                        "recorded curves in the store")
    s.add_argument("--family", metavar="NAME", default=None,
                   help="replay on a parametric curve family instead (see below)")
    s.add_argument("--seed", type=int, default=0, help="--family: the seed of its curves (default 0)")
    s.add_argument("--replicates", type=int, default=3, metavar="N",
                   help="--family: how many replicates (default 3)")
    s.add_argument("--strategy", action="append", default=[], metavar="S",
                   help="NAME[:key=value,...] (repeatable; see below)")
    s.add_argument("--top", type=int, default=3, metavar="K", help="the k of top-k recall (default 3)")
    s.add_argument("--slots", type=int, default=1, metavar="N",
                   help="slots (GPUs) the make-span is simulated on (default 1)")
    s.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    s.set_defaults(func=run)
    f = sub.add_parser(
        "families", help="write the parametric curve families (stress tests for strategies) as curve files",
        description="Write each parametric curve family (smooth, late-crossing, plateau, noisy-early, diverging; "
                    "see `budget simulate --help`) as DIR/NAME.csv in the `export --curves --per-image` format, "
                    "generated deterministically from --seed: replay one with `budget simulate --curves "
                    "DIR/NAME.csv`.")
    f.add_argument("--out", metavar="DIR", required=True, help="folder to write NAME.csv into")
    f.add_argument("--family", action="append", default=[], metavar="NAME", help="only these (repeatable)")
    f.add_argument("--seed", type=int, default=0, help="seed of the curves (default 0)")
    f.add_argument("--replicates", type=int, default=3, metavar="N", help="replicates per family (default 3)")
    f.set_defaults(func=run_families)


def run_families(args) -> int:
    from orchestrator.results.curves import curves_frame
    from orchestrator.results.families import FAMILIES, family_curves
    names = args.family or list(FAMILIES)
    made = [(name, family_curves(name, seed=args.seed, replicates=args.replicates)) for name in names]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for name, sets in made:
        path = out / f"{name}.csv"
        curves_frame(sets, per_image=True).to_csv(path, index=False)
        print(f"{path}: {len(sets)} replicate(s) of {len(sets[0].datasets)} datasets", file=sys.stderr)
    return 0


def load_curve_sets(args):
    """The curve sets to replay: --curves FILE, else the configured experiment's recorded curves."""
    from orchestrator.results.curves import read_curves
    if getattr(args, "family", None):
        if args.curves:
            raise StereoError("give --curves FILE or --family NAME, not both")
        from orchestrator.results.families import family_curves
        return family_curves(args.family, seed=args.seed, replicates=args.replicates), f"family {args.family}"
    if args.curves:
        sets = read_curves(args.curves)
        groups = sorted({(c.experiment, c.model) for c in sets})
        if len(groups) > 1:
            raise StereoError(f"{args.curves}: the file holds the curves of several experiments/models "
                              f"({', '.join(f'{e}/{m}' for e, m in groups)}); write one per file")
        return sets, args.curves
    from orchestrator.cli._locate import locate
    from orchestrator.cli.export import recorded_curves
    located = locate(args)
    sets = recorded_curves(located, "budget simulate")
    for curves in sets:
        incomplete = [d for d in curves.datasets if curves.iters not in curves.points.get(d, {})]
        if incomplete:
            raise StereoError(f"the store has no final point (the full fine-tune) of {', '.join(incomplete)} "
                              f"(replicate {curves.replicate}): a replay is scored against the full ranking; run "
                              f"`orchestrate rank --budget full` first")
    return sets, located.store_display


def run(args) -> int:
    from orchestrator.results.strategies import DEFAULT_SPECS, parse_strategy, simulate
    if args.top < 1:
        raise StereoError(f"--top must be >= 1 (got {args.top})")
    if args.slots < 1:
        raise StereoError(f"--slots must be >= 1 (got {args.slots})")
    if args.replicates < 1:
        raise StereoError(f"--replicates must be >= 1 (got {args.replicates})")
    specs = args.strategy or list(DEFAULT_SPECS)
    strategies = [(spec, parse_strategy(spec)) for spec in specs]     # bad names and parameters: before reading
    sets, source = load_curve_sets(args)
    if not any(c.fractions() for c in sets) and any(s.name != "full" for _, s in strategies):
        raise StereoError(f"{source}: the curves have no point below the full schedule, so no strategy can stop "
                          f"early: record them with `evaluation.at` fractions below 1")
    result = simulate(strategies, sets, top=args.top, slots=args.slots)
    result = {"curves": str(source), "experiment": sets[0].experiment, "model": sets[0].model,
              "iters": sets[0].iters, "batch": sets[0].batch, **result}
    if args.json:
        emit_json(result)
    else:
        print_simulation(result)
    return 0


def _figure(entry: dict, digits: int = 2, percent: bool = False) -> str:
    m = entry["mean"]
    if m is None:
        return "-"
    fmt = (lambda v: f"{100 * v:.0f}%") if percent else (lambda v: f"{v:.{digits}f}")
    text = fmt(m)
    if entry["interval"]:
        text += f" [{fmt(entry['interval'][0])}, {fmt(entry['interval'][1])}]"
    return text


def print_simulation(result: dict, stream=None) -> None:
    stream = stream or sys.stdout
    print(f"{result['experiment']} / {result['model']}: {len(result['replicates'])} replicate(s), "
          f"{result['iters']:,} iterations x batch {result['batch']}; fidelity against the full ranking "
          f"({result['reference']})", file=stream)
    k = result["top_k"]
    ceiling = result.get("noise_ceiling")
    if ceiling:
        print(f"noise ceiling ({ceiling['source']}): tau {_figure(ceiling['kendall_tau'])}, top-{k} "
              f"{_figure(ceiling['top_k_recall'])}", file=stream)
    else:
        print("noise ceiling: unknown (one replicate; record `replicates: N` >= 2 to measure it)", file=stream)
    print(f"{'strategy':<28}{'compute':>17}{'span':>6}{'tau':>20}{f'top-{k}':>20}{'regret':>23}  ranking (replicate "
          f"{result['replicates'][0]}); span: make-span on {result.get('slots', 1)} slot(s) / full's", file=stream)
    for s in result["strategies"]:
        first = s["replicates"][0]
        stopped = {d: n for d, n in first["reached"].items() if n < result["iters"]}
        order = " > ".join(f"{d}@{stopped[d]}" if d in stopped else d for d in first["ranking"])
        span = s.get("makespan_fraction") or {"mean": None}
        span = "-" if span["mean"] is None else f"{100 * span['mean']:.0f}%"
        print(f"{s['strategy']:<28}{_figure(s['compute_fraction'], percent=True):>17}{span:>6}"
              f"{_figure(s['kendall_tau']):>20}{_figure(s['top_k_recall']):>20}{_figure(s['regret'], 3):>23}  {order}",
              file=stream)
    over = [s for s in result["strategies"] if s.get("over_replicates")]
    if over:
        n = over[0]["over_replicates"]["replicates"]
        print(f"on the means of the {n} replicates (what `rank --budget S` decides with `replicates: {n}`; compute "
              f"counts every replicate, tau and top-{k} against the same replicates' full ranking):", file=stream)
        for s in over:
            o = s["over_replicates"]
            stopped = {d: x for d, x in o["reached"].items() if x < result["iters"]}
            order = " > ".join(f"{d}@{stopped[d]}" if d in stopped else d for d in o["ranking"])
            tau = o["fidelity"]["kendall_tau"]
            print(f"{s['strategy']:<28}{100 * o['budget']['fraction']:>16.0f}%{100 * o['makespan_fraction']:>5.0f}%"
                  f"{'-' if tau is None else format(tau, '.2f'):>20}"
                  f"{o['fidelity']['top_k_overlap'] / (o['fidelity']['top_k'] or 1):>20.2f}{'':>23}  {order}", file=stream)
