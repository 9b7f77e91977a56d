"""`orchestrate report`: the paper's tables and figures from the store, in LaTeX, Markdown, JSON or HTML."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from orchestrator.cli.common import emit_json

EPILOG = """\
Tables (one file each, plus an index that holds them all): datasets summary, single-dataset cross-domain
evaluation (baseline first, rows by rank, green/red against the baseline, best bold, second underlined,
imported rows marked *), MIX 1..K, comparison with other methods, strategy per model (when the store holds
runs of several models), and generic tables of grouped runs. Figures: disparity histograms, MIX_k error
against k, qualitative predictions (PNG; PDF as well for LaTeX).

Markdown has no colours: a value lower than the baseline carries ▾ (green in the LaTeX), otherwise ▴ (red).
The LaTeX index compiles standalone: cd OUT && pdflatex report.tex

HTML is one self-contained file, OUT/report.html (figures, styles and script inline; it fetches nothing), to
open in a browser or send: every table sorts by any column (click its header), every number shows the node
that produced it (hover: run, node key, benchmark, metric, protocol; click: the node's entry at the end).
It includes the bootstrap's rank probabilities (as --ci) unless --no-ci.

Examples:
  orchestrate report --format latex
  orchestrate --results demo-results report --format markdown --out demo-results/reports
  orchestrate report --ci --boot 2000          # bootstrap intervals of the ranking
  orchestrate report --format html --out /tmp/report   # one page: /tmp/report/report.html
"""


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "report", help="tables and figures of an experiment from the store (LaTeX, Markdown, JSON, HTML)",
        description="Render the experiment's tables and figures from the result store only (it never trains "
                    "or evaluates). Numbers are rounded once, here, to two decimals; missing results show as –.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--format", default="markdown", metavar="FORMAT",
                   help="latex, markdown, json or html (default: markdown)")
    p.add_argument("--out", default=None, help="output folder (default: RESULTS/reports/)")
    p.add_argument("--experiment", default=None,
                   help="experiment name (default: the configuration's, else the most recent in the store)")
    p.add_argument("--benchmarks", default=None, metavar="B1,B2",
                   help="only these benchmark ids, in this order (default: the experiment's)")
    p.add_argument("--ci", action="store_true",
                   help="bootstrap 95%% intervals of the means from the per-image metrics (with seed "
                        "replicates: the replicates drawn with replacement, then the images), each rank's "
                        "probability, and a flag (≈) on ranks the data cannot separate from the next")
    p.add_argument("--no-ci", action="store_true", help="html: leave the bootstrap out (faster)")
    p.add_argument("--boot", type=int, default=1000, help="bootstrap resamples for --ci (default: 1000)")
    p.add_argument("--seed", type=int, default=0, help="seed of the bootstrap (default: 0)")
    p.add_argument("--runs", default=None, metavar="ROW1,ROW2",
                   help="rows shown in the qualitative figure (default: baseline, best single, best mix)")
    p.add_argument("--no-figures", action="store_true", help="tables only")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout: the files written")
    p.set_defaults(func=run)


def run(args) -> int:
    from orchestrator.report.load import load_report_data
    from orchestrator.report.render import FORMATS, ReportError, write_report

    if args.format not in FORMATS:
        raise ReportError(f"unknown report format {args.format!r}; choose one of {', '.join(FORMATS)}")
    if args.boot < 10:
        raise ReportError(f"--boot {args.boot}: at least 10 resamples are needed")
    ci = args.ci or (args.format == "html" and not args.no_ci)   # the page shows rank probabilities
    from orchestrator.cli._locate import locate
    located = locate(args)
    store, configured, results = located.open_store(), located.experiment, located.results
    try:
        benchmarks = [b.strip() for b in args.benchmarks.split(",") if b.strip()] if args.benchmarks else None
        experiment = args.experiment or (configured if configured and store.experiment(configured) else None)
        if store.experiment(experiment) is None:     # says what was looked for and which command makes it
            located.experiment = experiment
            if args.experiment:
                located.searched = "asked for with --experiment"
            located.stored_experiment(store)
        current = None
        if located.config is not None and experiment == configured:   # the rows of the current plan
            from orchestrator.results.current import current_results_here
            current = current_results_here(store, located.config, store.experiment(experiment).id, "report")
        data = load_report_data(store, experiment, benchmarks=benchmarks, per_image=ci,
                                predictions=not args.no_figures, current=current)
        earlier = current.earlier_summary() if current is not None else None   # results of an earlier plan
    finally:
        store.close()
    out = Path(args.out) if args.out else results / "reports"
    runs = [r.strip() for r in args.runs.split(",") if r.strip()] if args.runs else None
    if earlier:
        print(f"report: {earlier['note']}", file=sys.stderr)
    try:
        files = write_report(data, out, args.format, ci=ci, n_boot=args.boot, seed=args.seed,
                             with_figures=not args.no_figures, runs=runs)
    except ReportError as exc:
        if earlier:   # an empty report of the current plan: say where the numbers are
            raise ReportError(f"{exc} ({earlier['note']})") from None
        raise
    if args.json:
        emit_json({"experiment": data.experiment, "format": args.format, "index": str(files.index),
                   "tables": [str(p) for p in files.tables], "figures": [str(p) for p in files.figures],
                   **({"earlier_plan": earlier} if earlier else {})})
    else:
        print(f"report of {data.experiment!r}: {len(files.tables)} tables, {len(files.figures)} figure files "
              f"in {out} (index {files.index.name})", file=sys.stderr)
    return 0
