"""`orchestrate export`: every measured and imported result of the experiment as one flat table (CSV or JSON).

JSON shape: {"experiment", "protocol", "benchmarks": [ids], "rows": [{"name", "kind", "datasets", "k", "metrics":
{benchmark: value}, "mean", "rank", "node"}]}; kind is baseline | single | mix | custom | imported.
"""
from __future__ import annotations

import sys


from orchestrator.cli.common import emit_json

_ORDER = {"baseline": 0, "single": 1, "mix": 2, "custom": 3, "imported": 4}


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "export", help="every stored result as one flat table",
        description="Print every measured row (baseline, single-dataset fine-tunes in rank order, mixes, custom "
                    "runs) and every imported row of the experiment: headline metric per benchmark, mean, rank "
                    "and node key. Reads the store only.")
    p.add_argument("--format", choices=["csv", "json"], default="csv", help="output format (default: csv)")
    p.add_argument("--out", default=None, help="write to this file instead of stdout")
    p.set_defaults(func=run)


def export_table(store, experiment, current=None) -> dict:
    """The export object (see the module docstring) for one stored experiment; with `current`
    (`orchestrator.results.current_results`) the measured rows are the current configuration's plan."""
    from orchestrator.plan import MODEL_ROLES
    from orchestrator.ranking import mean_of
    benchmarks = list(experiment.benchmarks)
    values: dict[str, dict[str, float | None]] = {}
    for model_key, benchmark, value in store.evaluation_values(experiment.id):
        values.setdefault(model_key, {})[benchmark] = value
    ranking = store.ranking(experiment.id, source="measured")
    ranks = {(e["dataset"], e.get("node")): e["rank"] for e in (ranking.entries if ranking else [])}
    rows = current.model_rows() if current is not None else []
    roles = ("custom",) if current is not None else MODEL_ROLES
    for key, role, label, datasets, k, state in store.model_links(experiment.id, roles):
        metrics = {b: values.get(key, {}).get(b) for b in benchmarks}
        rank = ranks.get((datasets[0], key)) if role == "single" and datasets else None
        rows.append({"name": label, "kind": role, "datasets": list(datasets), "k": k, "metrics": metrics,
                     "mean": mean_of(metrics, benchmarks), "rank": rank, "node": key, "state": state})
    rows.sort(key=lambda r: (_ORDER[r["kind"]], r["rank"] if r["rank"] is not None else 10 ** 9, r["k"] or 0,
                             r["name"]))
    aliases = _benchmark_aliases(experiment)
    for row in store.imported():
        metrics = {b: None for b in benchmarks}
        for name, value in (row.metrics or {}).items():
            b = aliases.get(name.lower())
            if b is not None:
                metrics[b] = value
        rows.append({"name": row.name, "kind": "imported", "datasets": list(row.datasets), "k": None,
                     "metrics": metrics, "mean": mean_of(metrics, benchmarks), "rank": None, "node": None,
                     "imported_kind": row.kind, "source": row.source})
    for r in rows:
        r.pop("state", None)
    return {"experiment": experiment.name, "protocol": experiment.protocol, "benchmarks": benchmarks, "rows": rows}


def _benchmark_aliases(experiment) -> dict[str, str]:
    """Benchmark ids by every name a column may have (id, configured dataset name, label)."""
    out = {b.lower(): b for b in experiment.benchmarks}
    for entry in (experiment.config or {}).get("benchmarks") or []:
        if isinstance(entry, dict) and entry.get("benchmark") in experiment.benchmarks:
            for alias in (entry.get("name"), entry.get("label")):
                if alias:
                    out[str(alias).lower()] = entry["benchmark"]
    return out


def to_frame(table: dict):
    """The export as a pandas DataFrame (one row per result, one column per benchmark)."""
    import pandas as pd
    records = []
    for r in table["rows"]:
        rec = {"name": r["name"], "kind": r["kind"], "datasets": "+".join(r["datasets"]), "k": r["k"]}
        rec.update({b: r["metrics"].get(b) for b in table["benchmarks"]})
        rec.update({"mean": r["mean"], "rank": r["rank"], "node": r["node"]})
        records.append(rec)
    columns = ["name", "kind", "datasets", "k", *table["benchmarks"], "mean", "rank", "node"]
    frame = pd.DataFrame.from_records(records, columns=columns)
    return frame.astype({"k": "Int64", "rank": "Int64"})


def run(args) -> int:
    from orchestrator.cli._locate import locate
    located = locate(args)
    store = located.open_store()
    try:
        experiment = located.stored_experiment(store)
        current = None
        if located.config is not None:     # the rows of the current configuration's plan
            from orchestrator.results import current_results_here
            current = current_results_here(store, located.config, experiment.id, "export")
        table = export_table(store, experiment, current)
    finally:
        store.close()
    if args.format == "json":
        if args.out:
            import json
            with open(args.out, "w") as fh:
                json.dump(table, fh, indent=1)
        else:
            emit_json(table)
        return 0
    frame = to_frame(table)
    text = frame.to_csv(index=False)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(text)
    else:
        sys.stdout.write(text)
    return 0
