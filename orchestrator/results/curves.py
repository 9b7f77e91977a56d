"""Learning curves as data: each fine-tune's evaluations at every iteration it was evaluated (the segments of
`evaluation.at` or of `rank --budget halving`, and the finished model), in one flat format that
`orchestrate export --curves` writes and `read_curves` reads back (the input of `budget simulate`).

A point is a `Standing`: a training dataset's evaluations at one iteration, with the per-image values where
measured (what the halving rule's bootstrap resamples). The flat format has one line per point and benchmark:

    experiment, model, dataset, replicate, iteration, fraction, benchmark, metric, value, iters, batch, node, image

`metric` is the benchmark's configured headline metric and `value` its value; `iters` (the full schedule),
`batch` and `node` (the key of the trained node evaluated) are optional when reading (`iters` is then the final
point's iteration, `batch` 1). With `--per-image` the per-image values are added as lines whose `image` names
the image (the headline line has an empty `image`). Every dataset needs a final point (fraction 1): it is the
full-budget result a replay is scored against. Replicate 0 is the ranked fine-tune; `replicates: N` adds
replicates 1..N-1, the same fine-tunes with derived seeds (`planning.plan.replicate_seed`). A dataset's standing
over its replicates (`replicate_standing`; `mean_curves` for a whole curve set) is what `rank --budget` decides
on with `replicates: N`: the mean over the replicates, as the full ranking's (`ranking.over_replicates`), with
the replicates themselves attached for the bootstrap to resample (`stats.seed_replicates`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from orchestrator.planning.segments import SEGMENT, segment_key
from orchestrator.results.ranking import replicate_metrics
from orchestrator.results.stored import headline, image_values
from orchestrator.stats import finite
from orchestrator.store import DONE
from stereo.errors import FormatError

COLUMNS = ["experiment", "model", "dataset", "replicate", "iteration", "fraction", "benchmark", "metric", "value"]
OPTIONAL = ["iters", "batch", "node", "image"]


@dataclass
class Standing:
    """A training dataset's evaluations at one iteration of its fine-tune (a segment's, or the model node's)."""

    dataset: str
    label: str
    node: str                                  # the segment or model node evaluated
    iteration: int
    iters: int                                 # the full schedule
    metrics: dict[str, float | None] = field(default_factory=dict)
    per_image: dict[str, np.ndarray] = field(default_factory=dict)
    error: str | None = None
    images: dict[str, list[str]] = field(default_factory=dict)   # benchmark -> image names of `per_image`
    # its seed replicates' standings (replicate 0 first) when it is their mean (`replicate_standing`)
    replicates: list["Standing"] = field(default_factory=list)

    @property
    def fraction(self) -> float:
        return self.iteration / self.iters

    def value(self, benchmark: str) -> float | None:
        """The metric on `benchmark`, or None when missing or not finite (what the bootstrap reads)."""
        return finite(self.metrics.get(benchmark))

    def mean(self, benchmarks: Sequence[str]) -> float | None:
        values = [self.metrics.get(b) for b in benchmarks]
        if not values or any(v is None or not math.isfinite(v) for v in values):
            return None
        return math.fsum(values) / len(values)


@dataclass
class CurveSet:
    """One replicate's curves of one experiment and model: {dataset: {iteration: Standing}} (every dataset has
    its final point at `iters`), the benchmarks and their metrics, the batch size (compute = iterations × batch)."""

    experiment: str
    model: str
    replicate: int
    iters: int
    batch: int
    benchmarks: list[str]
    metrics: dict[str, str]
    datasets: list[str]                                   # in the configuration's (or the file's) order
    points: dict[str, dict[int, Standing]] = field(default_factory=dict)

    def at(self, dataset: str, iteration: int) -> Standing:
        found = self.points[dataset].get(int(iteration))
        if found is None:
            seen = ", ".join(str(n) for n in sorted(self.points[dataset]))
            raise FormatError(None, f"dataset {dataset!r} (replicate {self.replicate}) has no point at iteration "
                                    f"{iteration} of {self.iters} (it has {seen}): record the curves with "
                                    f"`evaluation.at` holding that fraction")
        return found

    def fractions(self) -> list[float]:
        """The fractions below 1 at which every dataset was evaluated."""
        common = set.intersection(*(set(p) for p in self.points.values())) if self.points else set()
        return sorted(n / self.iters for n in common if n < self.iters)

    def final(self) -> list[Standing]:
        return [self.points[d][self.iters] for d in self.datasets]


def replicate_standing(runs: Sequence[Standing], benchmarks: Sequence[str]) -> Standing:
    """A dataset's standing over its seed replicates at one iteration (`runs`: replicate 0 first): the metrics
    are the replicates' means per benchmark (`ranking.replicate_metrics`, as the full ranking's), the node
    replicate 0's, the error the first failed replicate's (named), and `replicates` the runs themselves (the
    paired bootstrap draws them: `stats.replicate_means`). Per-image values are the runs' means where every run
    scored the same images. One run: that run as it is."""
    runs = list(runs)
    if len(runs) < 2:
        return runs[0]
    first = runs[0]
    error = next((f"replicate {r}: {s.error}" if r else s.error for r, s in enumerate(runs) if s.error), None)
    out = Standing(dataset=first.dataset, label=first.label, node=first.node, iteration=first.iteration,
                   iters=first.iters, metrics=replicate_metrics([s.metrics for s in runs], benchmarks), error=error,
                   replicates=runs)
    for b in benchmarks:
        names = [s.images.get(b) for s in runs]
        if all(b in s.per_image for s in runs) and all(n == names[0] for n in names):
            out.per_image[b] = np.mean([s.per_image[b] for s in runs], axis=0)
            if names[0] is not None:
                out.images[b] = list(names[0])
    return out


def mean_curves(curve_sets: Sequence[CurveSet]) -> CurveSet:
    """The curves of the replicate means (`replicate_standing` at every iteration every replicate recorded), of
    curve sets of one experiment and model (replicate -1: the mean): what `rank --budget` with `replicates: N`
    observes, so that `budget simulate` replays it."""
    sets = sorted(curve_sets, key=lambda c: c.replicate)
    first = sets[0]
    for c in sets[1:]:
        if (c.iters, c.batch, list(c.benchmarks), sorted(c.datasets)) != \
                (first.iters, first.batch, list(first.benchmarks), sorted(first.datasets)):
            raise FormatError(None, f"replicate {c.replicate} of {first.experiment!r}/{first.model!r} has other "
                                    f"datasets, benchmarks or schedule than replicate {first.replicate}")
    out = CurveSet(experiment=first.experiment, model=first.model, replicate=-1, iters=first.iters,
                   batch=first.batch, benchmarks=list(first.benchmarks), metrics=dict(first.metrics),
                   datasets=list(first.datasets))
    for d in first.datasets:
        common = set.intersection(*(set(c.points.get(d, {})) for c in sets))
        out.points[d] = {n: replicate_standing([c.points[d][n] for c in sets], first.benchmarks)
                         for n in sorted(common)}
    return out


# ------------------------------------------------------------------------------------------------ the store

def read_standing(store, config, dataset, trained_key: str, iteration: int, iters: int) -> Standing:
    """The stored evaluations of `trained_key` (a segment or a model node) under the configured protocol, with
    their per-image headline values; `error` says what is missing or failed."""
    benchmarks = [b.benchmark for b in config.benchmarks]
    out = Standing(dataset=dataset.name, label=dataset.label, node=trained_key, iteration=iteration, iters=iters)
    row = next(iter(store.nodes([trained_key])), None)
    if row is None or row.state != DONE:
        reason = (row.error or "").strip().splitlines()[0] if row is not None and row.error else ""
        out.error = f"fine-tune {row.state if row else 'not planned'} at iteration {iteration}" + \
            (f": {reason}" if reason else "")
        return out
    metric = {b.benchmark: b.metric for b in config.benchmarks}   # the configured metric, read from the stored ones
    evs = {e.benchmark: e for e in store.evaluations(model_keys=[trained_key])
           if e.protocol.split("+")[0] == config.protocol and e.benchmark in benchmarks}
    out.metrics = {b: headline(evs[b], metric[b]) if b in evs else None for b in benchmarks}
    values = image_values(store, {e.id: metric[e.benchmark] for e in evs.values()})
    for b, e in evs.items():
        names = sorted(values[e.id])
        if names:
            out.per_image[b] = np.array([values[e.id][n] for n in names], float)
            out.images[b] = names
    missing = [b for b in benchmarks if b not in evs]
    if missing:
        out.error = f"no evaluation at iteration {iteration} on {', '.join(missing)}"
    return out


def stored_fractions(store, experiment_id: int, singles: Mapping[str, object]) -> dict[str, list[float]]:
    """{fine-tune key: fractions of its segments already done} (a halving run's pauses): planning each
    fine-tune's own pauses again lets a full run continue it instead of starting over, and trains no
    segment that was never asked for."""
    by_key = {node.key: node for node in singles.values()}
    out: dict[str, set[float]] = {}
    for row in store.nodes(experiment_id=experiment_id):
        if row.kind == SEGMENT and row.state == DONE and row.spec.get("segment_of") in by_key:
            iters = int(by_key[row.spec["segment_of"]].spec["schedule"]["iters"])
            out.setdefault(row.spec["segment_of"], set()).add(int(row.spec["stop_at"]) / iters)
    return {key: sorted(fractions) for key, fractions in out.items()}


def current_curves(store, current) -> list[CurveSet]:
    """The current plan's recorded learning curves (`current`: `results.current.current_results`), one
    `CurveSet` per seed replicate: replicate 0's fine-tunes, then `Planner.replicates`' (`replicates: N`)."""
    replicates = [(0, current.singles), *current.planner.replicates(current.baseline)]
    return [stored_curves(store, current.config, current.experiment_id, singles, replicate=r)
            for r, singles in replicates]


def stored_curves(store, config, experiment_id: int, singles: Mapping[str, object],
                  replicate: int = 0) -> CurveSet:
    """The experiment's recorded curves of one seed replicate (`singles`: its fine-tune per dataset): every done
    segment of each fine-tune and the finished fine-tune, each with its evaluations (points missing an
    evaluation are left out)."""
    sched = config.schedule("finetune")
    iters, batch = int(sched.iters), int(sched.batch_size)
    fractions = stored_fractions(store, experiment_id, singles)
    out = CurveSet(experiment=config.name, model=config.model.display, replicate=replicate, iters=iters, batch=batch,
                   benchmarks=[b.benchmark for b in config.benchmarks],
                   metrics={b.benchmark: b.metric for b in config.benchmarks},
                   datasets=[ds.name for ds in config.train])
    for ds in config.train:
        node = singles[ds.name]
        points = {}
        for f in fractions.get(node.key, []):
            n = round(f * iters)
            s = read_standing(store, config, ds, segment_key(node.key, n), n, iters)
            if s.error is None:
                points[n] = s
        s = read_standing(store, config, ds, node.key, iters, iters)
        if s.error is None:
            points[iters] = s
        out.points[ds.name] = points
    return out


# ------------------------------------------------------------------------------------------------ the format

def curve_records(curves: CurveSet, *, per_image: bool = False) -> list[dict]:
    """The flat lines of `curves` (see the module docstring), by dataset, iteration and benchmark."""
    out = []
    for d in curves.datasets:
        for n in sorted(curves.points.get(d, {})):
            s = curves.points[d][n]
            for b in curves.benchmarks:
                v = s.metrics.get(b)
                if v is None:
                    continue
                head = {"experiment": curves.experiment, "model": curves.model, "dataset": d,
                        "replicate": curves.replicate, "iteration": n, "fraction": n / curves.iters,
                        "benchmark": b, "metric": curves.metrics.get(b), "value": float(v), "iters": curves.iters,
                        "batch": curves.batch, "node": s.node}
                out.append(dict(head, image=None))
                if per_image and b in s.per_image:
                    out += [dict(head, value=float(x), image=name)
                            for name, x in zip(s.images.get(b, []), s.per_image[b])]
    return out


def curves_frame(curves: Sequence[CurveSet], *, per_image: bool = False):
    import pandas as pd
    records = [r for c in curves for r in curve_records(c, per_image=per_image)]
    frame = pd.DataFrame.from_records(records, columns=COLUMNS + OPTIONAL)
    return frame.astype({"replicate": "int64", "iteration": "int64", "fraction": "float64", "value": "float64",
                         "iters": "int64", "batch": "int64"})


def read_curves(path: str | Path) -> list[CurveSet]:
    """The curve sets of a file in the export format (csv, or parquet by suffix), one per (experiment, model,
    replicate). Bad input raises FormatError naming the file and the column or line (csv lines count from 2,
    the header being line 1)."""
    import pandas as pd
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, "no such curve file (write one with `orchestrate export --curves --out FILE`)")
    try:
        frame = pd.read_parquet(path) if path.suffix.lower() == ".parquet" else pd.read_csv(path)
    except (ValueError, OSError, pd.errors.ParserError) as exc:
        raise FormatError(path, f"cannot read the curve file: {exc}") from None
    missing = [c for c in COLUMNS if c not in frame.columns]
    if missing:
        raise FormatError(path, f"missing column(s) {', '.join(missing)} (a curve file has "
                                f"{', '.join(COLUMNS)})")
    if frame.empty:
        raise FormatError(path, "the curve file holds no points")

    def line(i) -> str:
        return f"line {int(i) + 2}"

    for col in ("replicate", "iteration", "fraction", "value") + tuple(c for c in ("iters", "batch")
                                                                       if c in frame.columns):
        numbers = pd.to_numeric(frame[col], errors="coerce")
        bad = frame.index[~np.isfinite(numbers.to_numpy(float))]
        if col in ("iters", "batch"):       # optional: empty is fine, a word or inf is not
            bad = [i for i in bad if not pd.isna(frame.at[i, col])]
        if len(bad):
            raise FormatError(path, f"{line(bad[0])}: column {col!r} is not a finite number "
                                    f"({frame.at[bad[0], col]!r})")
        frame[col] = numbers
    for col in ("iteration", "replicate"):
        bad = frame.index[(frame[col] != frame[col].round()) | (frame[col] < 0)]
        if len(bad):
            raise FormatError(path, f"{line(bad[0])}: column {col!r} must be a whole number >= 0")
    bad = frame.index[(frame["fraction"] <= 0) | (frame["fraction"] > 1 + 1e-9)]
    if len(bad):
        raise FormatError(path, f"{line(bad[0])}: column 'fraction' must be in (0, 1]")
    for col in ("experiment", "model", "dataset", "benchmark"):
        bad = frame.index[frame[col].isna()]
        if len(bad):
            raise FormatError(path, f"{line(bad[0])}: column {col!r} is empty")
    images = frame["image"] if "image" in frame.columns else pd.Series([None] * len(frame), index=frame.index)
    out = []
    for (exp, model, rep), group in frame.groupby(["experiment", "model", "replicate"], sort=False):
        out.append(_curve_set(path, str(exp), str(model), int(rep), group, images, line))
    return out


def _curve_set(path, experiment, model, replicate, group, images, line) -> CurveSet:
    finals = group[np.isclose(group["fraction"], 1.0)]
    datasets = list(dict.fromkeys(str(d) for d in group["dataset"]))
    benchmarks = list(dict.fromkeys(str(b) for b in group["benchmark"]))
    for d in datasets:
        if not (finals["dataset"].astype(str) == d).any():
            first = group.index[group["dataset"].astype(str) == d][0]
            raise FormatError(path, f"dataset {d!r} (replicate {replicate}, first at {line(first)}) has no final "
                                    f"point (fraction 1): its full-budget result is what a replay is scored against")
    if "iters" in group.columns and group["iters"].notna().any():
        iters_seen = set(int(x) for x in group["iters"].dropna())
    else:
        iters_seen = set(int(x) for x in finals["iteration"])
    if len(iters_seen) != 1:
        raise FormatError(path, f"replicate {replicate} of {experiment!r}/{model!r} mixes schedules of "
                                f"{sorted(iters_seen)} iterations")
    iters = iters_seen.pop()
    batch = int(group["batch"].dropna().iloc[0]) if "batch" in group.columns and group["batch"].notna().any() else 1
    metrics = {str(b): str(m) for b, m in zip(group["benchmark"], group["metric"]) if not _empty(m)}
    cs = CurveSet(experiment=experiment, model=model, replicate=replicate, iters=iters, batch=batch,
                  benchmarks=benchmarks, metrics=metrics, datasets=datasets)
    per_image: dict[tuple, dict[str, float]] = {}
    for i, row in group.iterrows():
        d, n, b = str(row["dataset"]), int(row["iteration"]), str(row["benchmark"])
        if abs(n / iters - float(row["fraction"])) > 1e-6:
            raise FormatError(path, f"{line(i)}: fraction {row['fraction']} is not iteration {n} / {iters}")
        s = cs.points.setdefault(d, {}).setdefault(n, Standing(dataset=d, label=d, node=str(row.get("node") or ""),
                                                               iteration=n, iters=iters))
        if _empty(images[i]):
            if b in s.metrics:
                raise FormatError(path, f"{line(i)}: a second value for {d!r} at iteration {n} on {b!r}")
            s.metrics[b] = float(row["value"])
        else:
            per_image.setdefault((d, n, b), {})[str(images[i])] = float(row["value"])
    for d, by_n in cs.points.items():
        for n, s in by_n.items():
            absent = [b for b in benchmarks if b not in s.metrics]
            if absent:
                raise FormatError(path, f"dataset {d!r} at iteration {n} (replicate {replicate}) has no value on "
                                        f"{', '.join(absent)}")
    for (d, n, b), values in per_image.items():
        s = cs.points[d][n]
        names = sorted(values)
        s.images[b] = names
        s.per_image[b] = np.array([values[x] for x in names], float)
    return cs


def _empty(value) -> bool:
    return value is None or (isinstance(value, float) and math.isnan(value)) or str(value) == ""
