"""`orchestrate export`: every measured and imported result of the experiment, every metric of every evaluation.

Tables (csv, parquet): one line per result row and benchmark: name, kind, datasets ('+'-joined), k, rank, mean
(of the headline values), node, benchmark, dataset, protocol, headline (the metric name), value (its value),
n_images, then one column per metric (bad1, bad2, bad3, d1, epe, ...). `--per-image`: one line per image of each
evaluation (name, kind, datasets, k, node, benchmark, dataset, protocol, image, valid_pixels, metric columns).
Numbers are written at full precision (rounding is for display only).

JSON (--format json, or --json on stdout): {"experiment", "protocol", "benchmarks": [ids], "rows": [{"name",
"kind", "datasets", "k", "metrics": {benchmark: headline value}, "mean", "rank", "node", "evaluations":
{benchmark: {"dataset", "protocol", "metric", "value", "metrics": {name: value}, "n_images"}}}]}; kind is
baseline | single | mix | custom | imported. With --per-image the object is {"experiment", "images": [lines]}.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from orchestrator.cli.common import emit_json, json_text
from stereo.errors import StereoError

_ORDER = {"baseline": 0, "single": 1, "mix": 2, "custom": 3, "imported": 4}
FORMATS = ("csv", "json", "parquet")
ROW_COLUMNS = ["name", "kind", "datasets", "k", "rank", "mean", "node"]
EVAL_COLUMNS = ["benchmark", "dataset", "protocol", "headline", "value", "n_images"]
IMAGE_COLUMNS = ["name", "kind", "datasets", "k", "node", "benchmark", "dataset", "protocol", "image", "valid_pixels"]
EPILOG = """\
Read back with pandas:
  orchestrate export --format csv --out results.csv           pandas.read_csv("results.csv")
  orchestrate export --format parquet --out results.parquet   pandas.read_parquet("results.parquet")
  orchestrate export --format json --out results.json         pandas.json_normalize(json.load(open("results.json"))["rows"])
  orchestrate export --per-image --out images.csv             pandas.read_csv("images.csv")

A headline table (one line per result, one column per benchmark):
  df.pivot_table(index="name", columns="benchmark", values="value")
"""


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "export", help="every stored result with every metric, as one flat table (csv, json, parquet)",
        description="Every measured row (baseline, single-dataset fine-tunes in rank order, mixes, custom runs) "
                    "and every imported row of the experiment, with every metric of every evaluation, its "
                    "protocol and headline metric; --per-image for the per-image metrics. Reads the store only.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--format", choices=FORMATS, default=None,
                   help="file format (default: from the --out suffix, else csv)")
    p.add_argument("--out", default=None, metavar="FILE", help="write to FILE instead of stdout")
    p.add_argument("--per-image", action="store_true", help="one line per image of every evaluation")
    p.add_argument("--curves", action="store_true",
                   help="the learning curves instead: one line per fine-tune, evaluated iteration and benchmark "
                        "(experiment, model, dataset, replicate, iteration, fraction, benchmark, metric, value, "
                        "iters, batch, node, image); with --per-image also one line per image. The format "
                        "`budget simulate --curves FILE` reads (csv or parquet)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout (same as --format json)")
    p.add_argument("--all", action="store_true",
                   help="also the results of earlier plans (made by an earlier program version or configuration): "
                        "rows named 'NAME (earlier plan, VERSION)', with a plan column")
    p.set_defaults(func=run)


def export_table(store, experiment, current=None) -> dict:
    """The export object (see the module docstring) for one stored experiment; with `current`
    (`orchestrator.results.current.current_results`) the measured rows are the current configuration's plan, with the
    headline by the configured metric, and custom runs are added from the experiment's links."""
    from orchestrator.planning.graph import MODEL_ROLES
    from orchestrator.results.ranking import mean_of
    benchmarks = list(experiment.benchmarks)
    evaluations = experiment_evaluations(store, experiment)
    rows = []
    if current is not None:
        nodes = current.model_nodes()
        for row in current.model_rows():
            stored = current.model_evaluations(nodes[row["node"]])
            row["evaluations"] = {b: _evaluation(ev, metric=_configured_metric(current.config, b),
                                                 value=row["metrics"].get(b)) for b, ev in stored.items()}
            rows.append(row)
    # without the configuration: the newest full ranking, else the newest (a repeated full `rank` after a
    # budgeted one stores no second copy, so the newest stored one may be the budgeted one)
    from orchestrator.results.current import ranking_strategy
    stored = store.rankings(experiment.id, source="measured")
    ranking = next((r for r in stored if ranking_strategy(r) == "full"), stored[0] if stored else None)
    ranks = {(e["dataset"], e.get("node")): e["rank"] for e in (ranking.entries if ranking else [])}
    for key, role, label, datasets, k, state in store.model_links(experiment.id,
                                                                   ("custom",) if current else MODEL_ROLES):
        evals = {b: _evaluation(ev) for b, ev in evaluations.get(key, {}).items()}
        metrics = {b: evals[b]["value"] if b in evals else None for b in benchmarks}
        rank = ranks.get((datasets[0], key)) if role == "single" and datasets else None
        rows.append({"name": label, "kind": role, "datasets": list(datasets), "k": k, "metrics": metrics,
                     "mean": mean_of(metrics, benchmarks), "rank": rank, "node": key, "evaluations": evals})
    rows.sort(key=lambda r: (_ORDER[r["kind"]], r["rank"] if r["rank"] is not None else 10 ** 9, r["k"] or 0,
                             r["name"]))
    aliases = _benchmark_aliases(experiment)
    headline = _headline_metrics(experiment)
    for row in store.imported():
        metrics = {b: None for b in benchmarks}
        for name, value in (row.metrics or {}).items():
            b = aliases.get(name.lower())
            if b is not None:
                metrics[b] = value
        evals = {b: {"dataset": None, "protocol": None, "metric": headline.get(b), "value": v,
                     "metrics": {headline[b]: v} if headline.get(b) else {}, "n_images": None}
                 for b, v in metrics.items() if v is not None}
        rows.append({"name": row.name, "kind": "imported", "datasets": list(row.datasets), "k": None,
                     "metrics": metrics, "mean": mean_of(metrics, benchmarks), "rank": None, "node": None,
                     "evaluations": evals, "imported_kind": row.kind, "source": row.source})
    for r in rows:
        r.pop("state", None)
    out = {"experiment": experiment.name, "protocol": experiment.protocol, "benchmarks": benchmarks, "rows": rows}
    if current is not None:   # the ranking whose ranks the rows show, and how it was made
        out["ranking"] = {"id": current.ranking.id, "strategy": current.strategy,
                          "fractions": (current.ranking.basis or {}).get("fractions")} if current.ranking else None
    return out


def earlier_rows(store, current) -> list[dict]:
    """Rows of the results of an earlier plan (`CurrentResults.earlier`), one per trained model, named
    'LABEL (earlier plan, VERSION)', kind as its role, plan 'earlier (program version VERSION)'."""
    from orchestrator.results.ranking import mean_of
    kinds = {"pretrain": "baseline", "finetune": "single", "mix": "mix"}
    benchmarks = current.benchmarks
    by_model: dict[str, dict] = {}
    for node_key, model_key, _name, commit, _scheme in current.earlier():
        by_model.setdefault(model_key, {})[node_key] = (commit or "unknown")[:7]
    links = {link.node_key: link for link in store.links(current.experiment_id)}
    models = {n.key: n for n in store.nodes(list(by_model))}
    evaluations = {e.node_key: e for e in store.evaluations(model_keys=list(by_model))}
    rows = []
    for model_key, evals in by_model.items():
        node, link = models.get(model_key), links.get(model_key)
        label = link.label if link else (node.name.split(":", 1)[-1] if node else model_key)
        version = ", ".join(sorted(set(evals.values())))
        stored = {evaluations[k].benchmark: _evaluation(evaluations[k]) for k in evals if k in evaluations}
        metrics = {b: stored[b]["value"] if b in stored else None for b in benchmarks}
        kind = link.role if link and link.role in _ORDER else kinds.get(node.kind if node else "", "custom")
        rows.append({"name": f"{label} (earlier plan, {version})", "kind": kind,
                     "datasets": list(link.datasets) if link else [], "k": link.k if link else None,
                     "metrics": metrics, "mean": mean_of(metrics, benchmarks), "rank": None, "node": model_key,
                     "evaluations": stored, "plan": f"earlier (program version {version})"})
    rows.sort(key=lambda r: (_ORDER[r["kind"]], r["k"] or 0, r["name"]))
    return rows


def experiment_evaluations(store, experiment) -> dict[str, dict]:
    """{model key: {benchmark: Evaluation}} of the experiment's done evaluation nodes."""
    mine = {link.node_key for link in store.links(experiment.id)}
    out: dict[str, dict] = {}
    for ev in store.evaluations():
        if ev.node_key in mine and ev.benchmark in experiment.benchmarks:
            out.setdefault(ev.model_key, {})[ev.benchmark] = ev
    return out


def _evaluation(ev, metric: str | None = None, value: float | None = None) -> dict:
    """A stored evaluation as plain data; `metric`/`value`: the headline by the configured metric."""
    return {"dataset": ev.dataset, "protocol": ev.protocol, "metric": metric or ev.metric,
            "value": ev.value if metric is None else value, "metrics": dict(ev.metrics or {}),
            "n_images": ev.n_images, "id": ev.id}


def _configured_metric(config, benchmark: str) -> str | None:
    return next((b.metric for b in config.benchmarks if b.benchmark == benchmark), None)


def _headline_metrics(experiment) -> dict[str, str]:
    """The headline metric name of each benchmark: the configured one, else the protocol's."""
    out = {}
    try:
        from stereo.protocols import get_protocol
        protocol = get_protocol(experiment.protocol)
        out = {b: protocol.headline(b) for b in experiment.benchmarks}
    except (StereoError, KeyError, ValueError):
        pass
    for entry in (experiment.config or {}).get("benchmarks") or []:
        if isinstance(entry, dict) and entry.get("benchmark") in experiment.benchmarks and entry.get("metric"):
            out[entry["benchmark"]] = entry["metric"]
    return out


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
    """One line per result row and benchmark, every metric a column (see the module docstring)."""
    import pandas as pd
    records, metric_names = [], set()
    for r in table["rows"]:
        head = {"name": r["name"], "kind": r["kind"], "datasets": "+".join(r["datasets"]), "k": r["k"],
                "rank": r["rank"], "mean": r["mean"], "node": r["node"], **({"plan": r["plan"]} if "plan" in r else {})}
        for b in table["benchmarks"]:
            ev = r["evaluations"].get(b) or {}
            metric_names.update(ev.get("metrics") or {})
            records.append({**head, "benchmark": b, "dataset": ev.get("dataset"), "protocol": ev.get("protocol"),
                            "headline": ev.get("metric"), "value": ev.get("value"), "n_images": ev.get("n_images"),
                            **(ev.get("metrics") or {})})
    columns = ROW_COLUMNS + (["plan"] if any("plan" in r for r in table["rows"]) else []) + EVAL_COLUMNS + \
        sorted(metric_names)
    frame = pd.DataFrame.from_records(records, columns=columns)
    return frame.astype({"k": "Int64", "rank": "Int64", "n_images": "Int64", "mean": "float64",
                         "value": "float64", **{m: "float64" for m in metric_names}})


def per_image_frame(store, table: dict):
    """One line per image of every measured evaluation, every per-image metric a column."""
    import pandas as pd
    records, metric_names = [], set()
    for r in table["rows"]:
        for b, ev in r["evaluations"].items():
            if ev.get("id") is None:
                continue
            for im in store.image_metrics(ev["id"]):
                metric_names.update(im.metrics or {})
                records.append({"name": r["name"], "kind": r["kind"], "datasets": "+".join(r["datasets"]),
                                "k": r["k"], "node": r["node"], "benchmark": b, "dataset": ev["dataset"],
                                "protocol": ev["protocol"], "image": im.image, "valid_pixels": im.valid_pixels,
                                **(im.metrics or {})})
    frame = pd.DataFrame.from_records(records, columns=IMAGE_COLUMNS + sorted(metric_names))
    return frame.astype({"k": "Int64", "valid_pixels": "Int64", **{m: "float64" for m in metric_names}})


def output_format(args) -> str:
    """--json, else --format, else the --out suffix, else csv."""
    if args.json:
        if args.format not in (None, "json") or args.out:
            raise StereoError("--json prints one JSON object on stdout; for a file use --format and --out")
        return "json"
    if args.format:
        return args.format
    suffix = Path(args.out).suffix.lower().lstrip(".") if args.out else ""
    return suffix if suffix in FORMATS else "csv"


def recorded_curves(located, command: str) -> list:
    """The configured experiment's recorded learning curves, one `CurveSet` per seed replicate
    (`orchestrator.results.curves.stored_curves`)."""
    from orchestrator.results.current import current_results
    from orchestrator.results.curves import current_curves
    if located.config is None:
        raise StereoError(f"{command} reads the curves of the configured fine-tunes: give --config FILE (or run "
                          f"it in the folder of the experiment's configuration)")
    store = located.open_store()
    try:
        experiment = located.stored_experiment(store)
        return current_curves(store, current_results(store, located.config, experiment.id))
    finally:
        store.close()


def _write(args, fmt: str, obj_or_frame, what: str, n_lines: int | None = None) -> int:
    """Write a JSON object (fmt json) or a frame (csv, parquet) to --out or stdout."""
    if fmt == "json":
        if args.out:
            Path(args.out).write_text(json_text(obj_or_frame, indent=1) + "\n")
        else:
            emit_json(obj_or_frame)
        return 0
    frame = obj_or_frame
    if fmt == "parquet":
        frame.to_parquet(args.out, index=False)
    elif args.out:
        frame.to_csv(args.out, index=False)
    else:
        sys.stdout.write(frame.to_csv(index=False))
    if args.out:
        print(f"exported {len(frame)} {what} to {args.out} ({fmt})", file=sys.stderr)
    return 0


def _export_curves(args, fmt: str, located) -> int:
    """`export --curves`: the current configuration's recorded learning curves (orchestrator.results.curves)."""
    from orchestrator.results.curves import curve_records, curves_frame
    sets = recorded_curves(located, "export --curves")
    if fmt == "json":
        return _write(args, fmt, {"experiment": sets[0].experiment,
                                  "points": [r for c in sets for r in curve_records(c, per_image=args.per_image)]},
                      "")
    return _write(args, fmt, curves_frame(sets, per_image=args.per_image), f"curve lines of {sets[0].experiment!r}")


def run(args) -> int:
    from orchestrator.cli._locate import locate
    fmt = output_format(args)
    if fmt == "parquet":
        if not args.out:
            raise StereoError("--format parquet writes a binary file: give --out FILE.parquet")
        try:
            import pyarrow  # noqa: F401
        except ImportError:
            raise StereoError("--format parquet needs pyarrow: pip install -e '.[parquet]'") from None
    located = locate(args)
    if args.curves:
        return _export_curves(args, fmt, located)
    store = located.open_store()
    try:
        experiment = located.stored_experiment(store)
        current = None
        if located.config is not None:     # the rows of the current configuration's plan
            from orchestrator.results.current import current_results_here
            current = current_results_here(store, located.config, experiment.id, "export")
        table = export_table(store, experiment, current)
        earlier = current.earlier_summary() if current is not None else None
        if args.all:
            for row in table["rows"]:
                row["plan"] = "current" if row["kind"] != "imported" else "imported"
            if current is not None:
                table["rows"] += earlier_rows(store, current)
        elif earlier:
            print(f"export: {earlier['note']}", file=sys.stderr)
        images = per_image_frame(store, table) if args.per_image else None
    finally:
        store.close()
    for r in table["rows"]:
        for ev in r["evaluations"].values():
            ev.pop("id", None)
    if fmt == "json":
        obj = table if images is None else {"experiment": table["experiment"],
                                            "images": json.loads(images.to_json(orient="records"))}
        return _write(args, fmt, obj, "")
    return _write(args, fmt, images if images is not None else to_frame(table),
                  f"lines of {table['experiment']!r}")
