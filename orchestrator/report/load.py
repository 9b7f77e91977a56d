"""Fill a `ReportData` from the store: the one place that knows the store's schema on the report's side.

Rows come from the experiment's node links (role baseline/single/mix/custom, label, datasets, k) and the done
evaluations of those nodes under the experiment's protocol; imported rows from the imported results; dataset
metadata from the configuration stored with the experiment and measured statistics from its dataset stats.
Per-image metrics (for `--ci`) and prediction files (for the qualitative figure) are read only when asked.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import select

from orchestrator.report.budget_table import load_budget
from orchestrator.report.curves import load_curves
from orchestrator.report.frontier import load_frontier
from orchestrator.report.model import DatasetInfo, Prediction, ReportData, ResultRow, RowGroup
from orchestrator.report.render import ReportError
from orchestrator.results.current import ranking_strategy
from orchestrator.results.ranking import replicate_metrics
from orchestrator.results.stored import image_values
from orchestrator.store import Node, Prediction as StoredPrediction
from orchestrator.store.engine import results_folder_of, run_folder
from stereo.datasets import build_dataset
from stereo.errors import StereoError

ROW_ROLES = ("baseline", "single", "mix", "custom")


def config_datasets(config: dict) -> list[DatasetInfo]:
    """The configured datasets (pretraining, training, benchmarks) with label and metadata, config order.
    A dataset's `metadata.group` puts its single runs in a generic table of that name (pseudo-stereo sources
    with a `synth` block are grouped as "pseudo-stereo" by default)."""
    out: list[DatasetInfo] = []
    pre = (config.get("pretrain") or {}).get("dataset")
    entries = ([(pre, "pretrain")] if isinstance(pre, dict) else []) + \
        [(d, "train") for d in config.get("train") or [] if isinstance(d, dict)] + \
        [(d, "benchmark") for d in config.get("benchmarks") or [] if isinstance(d, dict)]
    for d, role in entries:
        if d.get("name"):
            meta = dict(d.get("metadata") or {})
            if d.get("synth"):  # a pseudo-stereo source: its runs get their own table unless grouped otherwise
                meta.setdefault("group", "pseudo-stereo")
            out.append(DatasetInfo(name=str(d["name"]), label=d.get("label"), role=role, meta=meta))
    return out


def _model_name(spec: Any, config: dict) -> str | None:
    """The model a row belongs to: the label its node was planned with, else the model's name."""
    if isinstance(spec, dict) and spec.get("model_label"):
        return str(spec["model_label"])
    model = spec.get("model") if isinstance(spec, dict) else None
    if isinstance(model, dict) and model.get("name"):
        return str(model["name"])
    if isinstance(model, str):
        return model
    cfg_model = config.get("model")
    return str(cfg_model.get("name")) if isinstance(cfg_model, dict) and cfg_model.get("name") else None


def _rows(store, exp, benchmarks: list[str], roles=ROW_ROLES) -> tuple[list[ResultRow], dict]:
    """Measured rows of one experiment, and {evaluation id: (row, evaluation)} for per-image reads."""
    links = [link for link in store.links(exp.id) if link.role in roles]
    if not links:
        return [], {}
    nodes = {n.key: n for n in store.nodes([link.node_key for link in links])}
    by_model: dict[str, dict[str, Any]] = {}
    for ev in store.evaluations([link.node_key for link in links]):
        if ev.protocol == exp.protocol and ev.benchmark in benchmarks:
            by_model.setdefault(ev.model_key, {})[ev.benchmark] = ev
    config = exp.config or {}
    rows, evaluations = [], {}
    for link in sorted(links, key=lambda x: (ROW_ROLES.index(x.role), x.k or 0, x.label)):
        evs = by_model.get(link.node_key, {})
        node = nodes.get(link.node_key)
        row = ResultRow(name=link.label, kind=link.role, datasets=list(link.datasets or []), k=link.k,
                        metrics={b: evs[b].value for b in benchmarks if b in evs}, node=link.node_key,
                        model=_model_name(node.spec if node else None, config))
        rows.append(row)
        evaluations.update({ev.id: (row, ev) for ev in evs.values()})
    return rows, evaluations


def _current_rows(store, exp, current, benchmarks: list[str]) -> tuple[list[ResultRow], dict, dict]:
    """The rows of the current configuration's plan (`orchestrator.results.current.current_results`), with the stored
    ranking's ranks, plus the experiment's custom runs; {evaluation id: (row, evaluation)}; and the same of the
    seed replicates 1..N-1 of the single runs and mixes (a run with replicates is valued by their means)."""
    rows, evaluations, replicate_evals = [], {}, {}
    planned = current.model_nodes()
    for r in current.model_rows():
        row = ResultRow(name=r["name"], kind=r["kind"], datasets=r["datasets"], k=r["k"], node=r["node"],
                        metrics={b: v for b, v in r["metrics"].items() if b in benchmarks and v is not None},
                        rank=r["rank"], model=_model_name(planned[r["node"]].spec, exp.config or {}))
        rows.append(row)
        evaluations.update({ev.id: (row, ev) for b, ev in current.model_evaluations(planned[r["node"]]).items()
                            if b in benchmarks})
        for i, node in enumerate(current.replicates_of(planned[r["node"]])):
            metrics = {b: v for b, v in current.metrics(node).items() if b in benchmarks and v is not None}
            rep = ResultRow(name=f"{r['name']}#{i}", kind="replicate", datasets=r["datasets"], node=node.key,
                            metrics=metrics, model=row.model)
            row.replicates.append(rep)
            if i and r["kind"] == "single":     # the bootstrap (--ci) resamples the single runs
                replicate_evals.update({ev.id: (rep, ev) for b, ev in current.model_evaluations(node).items()
                                        if b in benchmarks})
        if row.replicates:
            means = replicate_metrics([rep.metrics for rep in row.replicates], benchmarks)
            row.metrics = {b: v for b, v in means.items() if v is not None}
    custom, custom_evals = _rows(store, exp, benchmarks, roles=("custom",))
    return rows + custom, {**evaluations, **custom_evals}, replicate_evals


def describe_ranking(ranking) -> str | None:
    """How a report names a stored ranking: id, source, time and what it ranked by."""
    if ranking is None:
        return None
    when = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime(ranking.created_at))
    basis = (ranking.basis or {}).get("benchmarks") or {}
    by = ", ".join(f"{b}: {v['metric']}" for b, v in basis.items())
    protocols = sorted({v["protocol"] for v in basis.values()})
    strategy = ranking_strategy(ranking)
    how = "full ranking" if strategy == "full" else f"{strategy} budget ranking"
    if strategy != "full":   # a budgeted ranking says how far each dataset went
        fractions = (ranking.basis or {}).get("fractions") or {e["dataset"]: e.get("fraction_reached")
                                                               for e in ranking.entries or []}
        how += " (" + ", ".join(f"{d} {f:.2g}" for d, f in fractions.items() if f is not None) + " of the schedule)"
    return (f"#{ranking.id} ({ranking.source}, {how}, {when}" + (f"; {by}; protocol {', '.join(protocols)}" if by
                                                                 else "") + ")")


def _imported(store) -> list[ResultRow]:
    return [ResultRow(name=r.name, kind=r.kind, datasets=list(r.datasets or []), metrics=dict(r.metrics or {}),
                      k=len(r.datasets or []) if r.kind == "mix" else None, imported=True, source=r.source or None)
            for r in store.imported()]


def _per_image(store, data: ReportData, evaluations: dict, roles=("baseline", "single", "replicate")) -> None:
    """Attach each row's per-image headline metric, aligned on the sorted image names of each benchmark; a single
    run's replicate 0 shares the run's own (`ResultRow.replicates`)."""
    wanted = {i: (row, ev) for i, (row, ev) in evaluations.items() if row.kind in roles}
    values = image_values(store, {i: data.metrics.get(ev.benchmark) or ev.metric for i, (_, ev) in wanted.items()})
    for b in data.benchmarks:
        names = sorted({n for i, (_, ev) in wanted.items() if ev.benchmark == b for n in values[i]})
        if not names:
            continue
        data.images[b] = names
        for i, (row, ev) in wanted.items():
            if ev.benchmark == b and values[i]:
                row.per_image[b] = np.array([values[i].get(n, np.nan) for n in names], float)
    for row in data.rows:
        if row.replicates:
            row.replicates[0].per_image = row.per_image


def _predictions(store, data: ReportData, evaluations: dict) -> None:
    """Prediction files of the experiment's evaluations, and the left images of the benchmark samples."""
    ids = list(evaluations)
    found = []
    with store.session() as s:
        for start in range(0, len(ids), 500):
            q = select(StoredPrediction.evaluation_id, StoredPrediction.image, StoredPrediction.path).where(
                StoredPrediction.evaluation_id.in_(ids[start:start + 500]))
            found += list(s.execute(q))
        eval_specs, run_dirs = {}, {}
        keys = list({evaluations[eid][1].node_key for eid, _, _ in found})
        for start in range(0, len(keys), 500):
            q = select(Node.key, Node.spec, Node.run_dir).where(Node.key.in_(keys[start:start + 500]))
            for key, spec, run_dir in s.execute(q):
                eval_specs[key], run_dirs[key] = spec, run_dir
    for eid, image, path in found:
        row, ev = evaluations[eid]
        path = Path(path)
        if not path.is_absolute() and run_dirs.get(ev.node_key):  # written relative to the job's run folder
            path = run_folder(run_dirs[ev.node_key], results_folder_of(store.url) or Path("results"),
                              ev.node_key) / path
        data.predictions.append(Prediction(row=row.name, benchmark=ev.benchmark, image=image, path=path))
    _left_images(data, {evaluations[eid][1].benchmark: eval_specs.get(evaluations[eid][1].node_key)
                        for eid, _, _ in found})


GROUND_TRUTH_PER_BENCHMARK = 3


def _left_images(data: ReportData, specs: dict[str, Any]) -> None:
    """Best effort: the left image of each predicted benchmark sample, and the ground truth of the first few, from
    the evaluation's dataset spec. A benchmark whose root is gone keeps its predictions; the figure then shows no
    left image and no ground truth."""
    for benchmark, spec in specs.items():
        ds = (spec or {}).get("dataset") or {}
        if not ds.get("format") or not ds.get("root"):
            continue
        options = {k: v for k, v in (ds.get("options") or {}).items() if v is not None}
        if options.get("split"):
            options["split"] = Path(options["split"])
        options["subset"] = True  # only the predicted samples are needed
        try:
            dataset = build_dataset(ds["format"], ds["root"], name=ds.get("name"), **options)
        except (StereoError, OSError, TypeError):
            continue
        wanted = {p.image for p in data.predictions if p.benchmark == benchmark}
        first = set(sorted(wanted)[:GROUND_TRUTH_PER_BENCHMARK])   # the images the qualitative figure shows
        for index, files in enumerate(dataset.files):
            if files.name in wanted:
                data.left_images[(benchmark, files.name)] = Path(files.left)
            if files.name in first:
                try:
                    sample = dataset[index]
                except (StereoError, OSError, ValueError):
                    continue
                data.ground_truth[(benchmark, files.name)] = (sample["disp"], sample["valid"])


def load_report_data(store, experiment: str | None = None, *, benchmarks: list[str] | None = None,
                     per_image: bool = False, predictions: bool = True, current=None) -> ReportData:
    """The report of `experiment` (default: the most recently updated one) from `store` (an open `Store`).

    `benchmarks` restricts and orders the columns (default: the experiment's). With `current` (the
    configuration's `orchestrator.results.current.current_results`, for the same experiment) the measured rows are the
    current plan's, valued by the configured metrics, ranked by the stored ranking; without it, every node the
    experiment links. Raises `ReportError` when the store holds no such experiment."""
    exp = store.experiment(experiment)
    if exp is None:
        known = ", ".join(e.name for e in store.experiments()) or "none"
        what = f"no experiment named {experiment!r}" if experiment else "no experiment"
        raise ReportError(f"store {store.display_url} holds {what} (experiments: {known}); run `orchestrate rank` first")
    config = exp.config or {}
    bench = list(exp.benchmarks or [])
    if benchmarks:
        unknown = [b for b in benchmarks if b not in bench]
        if unknown:
            raise ReportError(f"experiment {exp.name!r} has no benchmark {', '.join(unknown)} "
                              f"(configured: {', '.join(bench)})")
        bench = list(benchmarks)
    replicate_evals: dict = {}
    if current is not None and current.config.name == exp.name:
        rows, evaluations, replicate_evals = _current_rows(store, exp, current, bench)
    else:
        current = None
        rows, evaluations = _rows(store, exp, bench)
    datasets = config_datasets(config)
    stats = store.dataset_stats(exp.id)
    for info in datasets:
        info.stats = stats.get(info.name)
    names = {d.name for d in datasets}
    datasets += [DatasetInfo(name=n, stats=s) for n, s in stats.items() if n not in names]
    data = ReportData(experiment=exp.name, protocol=exp.protocol, benchmarks=bench,
                      rows=rows + _imported(store), datasets=datasets,
                      baseline_label=str((config.get("pretrain") or {}).get("label") or "SF"))
    if current is not None:
        data.ranking = describe_ranking(current.ranking)
        data.mix_ranking = describe_ranking(current.mix_ranking) if current.mixes else None
        data.metrics = {b.benchmark: b.metric for b in current.config.benchmarks}
        data.noise_ceiling = ((current.ranking.basis or {}).get("noise_ceiling") if current.ranking is not None
                              else None)
    for other in store.experiments():
        if other.id == exp.id:
            data.model_runs += [r for r in rows if r.kind in ("baseline", "mix")]
        else:
            data.model_runs += _rows(store, other, bench, roles=("baseline", "mix"))[0]
    _groups(data)
    data.budget = load_budget(store, exp)
    data.curves = load_curves(store, exp, bench, rows, set((data.budget or {}).get("finetunes", {}).values()),
                              data.metrics)
    if current is not None:
        data.frontier = load_frontier(store, current, stored_ceiling=data.noise_ceiling)
    if per_image:
        _per_image(store, data, {**evaluations, **replicate_evals})
    if predictions:
        _predictions(store, data, evaluations)
    return data


def _groups(data: ReportData) -> None:
    """Generic tables: single runs grouped by their dataset's `group` metadata (e.g. pseudo-stereo sources),
    and the custom runs (e.g. labelled + pseudo combinations)."""
    by_group: dict[str, list[ResultRow]] = {}
    for r in data.rows:
        info = data.dataset(r.datasets[0]) if r.kind == "single" and r.datasets else None
        group = info.meta.get("group") if info else None
        if group:
            by_group.setdefault(str(group), []).append(r)
    for name, rows in by_group.items():
        columns = [(h, key) for h, key in (("In", "indoor"), ("Out", "outdoor"), ("Images", "images"))
                   if any(key in (data.dataset(r.datasets[0]).meta) for r in rows)]
        data.groups.append(RowGroup(key=name.lower().replace(" ", "-"), title=f"Training sources: {name}",
                                    rows=rows, columns=columns))
    custom = data.of_kind("custom")
    if custom:
        data.groups.append(RowGroup(key="custom", title="Custom training sets", rows=custom))
