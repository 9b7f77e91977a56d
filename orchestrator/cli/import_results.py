"""`orchestrate import FILE.csv`: published or external results into the store, as rows marked imported."""
from __future__ import annotations

import argparse
import sys

from orchestrator.cli.common import emit_json

EPILOG = """\
CSV columns: name,kind,datasets,<benchmark>...
  kind      baseline | single | mix | method
  datasets  '+'-separated dataset names or short labels (one for single, several for mix, empty otherwise)
  benchmark columns: ids (kitti12, kitti15, middlebury, eth3d) or labels (K12, K15, Midd, E3D); the headline
            metric in percent; empty or '-' when not reported. Lines starting with '#' are comments.

Example:
  name,kind,datasets,K12,K15,Midd,E3D
  SF→StereoCarla,single,StereoCarla,4.41,4.60,8.02,4.25
  PSMNet,method,,30.51,32.15,33.53,18.02

A malformed line rejects the whole file (its line number is given) and nothing is imported. Importing the same
file again changes nothing. Without a stored experiment, the configuration's (--config, RESULTS/demo.yaml or
experiments.yaml) is recorded first, so that `report` renders imported rows alone with its labels and metadata.
Imported rows are ranked in the report's single-dataset table beside measured ones; `mix` plans from measured
runs only unless asked otherwise.
"""


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "import", help="published or external results from a CSV file, stored as imported rows",
        description="Validate a CSV of published or external results and store its rows, marked imported.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file", metavar="FILE.csv", help="the results table")
    p.add_argument("--source", default=None,
                   help="where the numbers come from, shown in the report's footnote (default: the file name)")
    p.add_argument("--experiment", default=None,
                   help="experiment whose benchmarks and dataset labels the columns are checked against "
                        "(default: the most recent one in the store, else the paper's four benchmarks)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout: rows read, new, already present")
    p.set_defaults(func=run)


def _vocabulary(store, experiment: str | None) -> tuple[list[str] | None, dict[str, str], dict[str, str]]:
    """Benchmark ids, benchmark labels and dataset aliases of the experiment the rows will sit beside."""
    from orchestrator.report.load import config_datasets

    exp = store.experiment(experiment)
    if exp is None:
        if experiment:
            from orchestrator.report.render import ReportError
            raise ReportError(f"store {store.display_url} holds no experiment named {experiment!r}")
        return None, {}, {}
    datasets = config_datasets(exp.config or {})
    labels = {}
    for d in (exp.config or {}).get("benchmarks") or []:
        if isinstance(d, dict) and d.get("benchmark") and d.get("label"):
            labels[d["benchmark"]] = d["label"]
    names = {}
    for d in datasets:
        names[d.name.lower()] = d.name
        if d.label:
            names[d.label.lower()] = d.name
    return list(exp.benchmarks or []) or None, labels, names


def run(args) -> int:
    from orchestrator.cli._locate import locate
    from orchestrator.report.imported import read_results_csv
    from orchestrator.running.session import register_experiment

    located = locate(args)
    store = located.open_store(create=True)
    try:
        configured = located.experiment
        if located.config is not None and store.experiment(configured) is None and args.experiment in (None, configured):
            register_experiment(store, located.config)    # labels and metadata for a report of imported rows alone
        experiment = args.experiment or (configured if configured and store.experiment(configured) else None)
        benchmarks, labels, names = _vocabulary(store, experiment)
        rows = read_results_csv(args.file, source=args.source, benchmarks=benchmarks, labels=labels,
                                dataset_names=names)
        new = store.add_imported(rows)
    finally:
        store.close()
    if args.json:
        emit_json({"file": str(args.file), "rows": len(rows), "new": new, "present": len(rows) - new})
    else:
        print(f"imported {len(rows)} rows from {args.file} ({new} new, {len(rows) - new} already present)",
              file=sys.stderr)
    return 0
