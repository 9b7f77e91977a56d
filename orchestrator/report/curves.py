"""Learning curves: each single run's and mix's zero-shot error against its training iterations.

The points are the evaluations of a training's segments (`evaluation.at`, or the rungs of `rank --budget
halving`; see orchestrator.planning.segments) and of the finished model. A dataset stopped early by halving has a curve
that ends where it stopped. Curves are listed in the final ranking's order: the runs that went furthest first,
then by their last mean (the order `rank --budget halving` ranks by; with every run complete, the ranking's
order), mixes after the single runs by k. The table behind the figure is in every report format.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from orchestrator.report.table import Cell, Origin, Row, Table, text_cell
from orchestrator.results.stored import headline


@dataclass
class Curve:
    """One training's evaluations: `points` are (iteration, {benchmark: headline value}) by iteration."""

    name: str
    kind: str                       # single | mix
    iters: int                      # the full schedule
    points: list[tuple[int, dict[str, float | None]]] = field(default_factory=list)
    k: int | None = None
    nodes: dict[int, str] = field(default_factory=dict)  # iteration -> key of the node evaluated there

    def mean(self, benchmarks: list[str], i: int = -1) -> float | None:
        values = [self.points[i][1].get(b) for b in benchmarks]
        if not values or any(v is None or not np.isfinite(v) for v in values):
            return None
        return float(np.mean(values))


def order_curves(curves: list[Curve], benchmarks: list[str]) -> list[Curve]:
    """Single runs first (furthest trained first, then by last mean, then name), then mixes by k."""
    def key(c: Curve):
        last = c.mean(benchmarks)
        return (c.kind != "single", c.k or 0, -(c.points[-1][0] / c.iters), last is None, last or 0.0, c.name)
    return sorted((c for c in curves if c.points), key=key)


def load_curves(store, exp, benchmarks: list[str], rows, models: set[str] | None = None,
                metrics: dict[str, str] | None = None) -> list[Curve]:
    """The experiment's curves from the store: segment links (role `segment`) of the rows' trainings (and of
    `models`, e.g. the fine-tunes a halving ranking stopped) and the rows' own evaluations. Empty when no
    training was evaluated before its end. Values are read by `metrics` (benchmark -> the configured headline
    metric; default: the one recorded)."""
    wanted = {r.node for r in rows if r.node} | set(models or ())
    links = [link for link in store.links(exp.id) if link.role == "segment"]
    specs = {n.key: n.spec for n in store.nodes([link.node_key for link in links])}
    segments = [link for link in links if (specs.get(link.node_key) or {}).get("segment_of") in wanted]
    if not segments:
        return []
    nodes = {n.key: n for n in store.nodes([link.node_key for link in segments] +
                                           [r.node for r in rows if r.node])}
    keyed = [link.node_key for link in segments] + [r.node for r in rows if r.node and r.kind in ("single", "mix")]
    values: dict[str, dict[str, float | None]] = {}
    for ev in store.evaluations(keyed):
        if ev.protocol.split("+")[0] == exp.protocol and ev.benchmark in benchmarks:
            values.setdefault(ev.model_key, {})[ev.benchmark] = headline(ev, (metrics or {}).get(ev.benchmark,
                                                                                               ev.metric))
    curves: dict[str, Curve] = {}

    def curve(model_key: str, name: str, kind: str, k, iters: int) -> Curve:
        if model_key not in curves:
            curves[model_key] = Curve(name=name, kind=kind, iters=iters, k=k)
        return curves[model_key]

    for link in segments:
        node = nodes.get(link.node_key)
        if node is None or link.node_key not in values:
            continue
        spec = node.spec
        c = curve(spec["segment_of"], link.label.rsplit("@", 1)[0], "mix" if link.k is not None else "single",
                  link.k, int(spec["schedule"]["iters"]))
        c.points.append((int(spec["stop_at"]), values[link.node_key]))
        c.nodes[int(spec["stop_at"])] = link.node_key
    for r in rows:
        if r.node in curves and r.node in values:
            c = curves[r.node]
            c.name = r.name
            c.points.append((c.iters, values[r.node]))
            c.nodes[c.iters] = r.node
    for c in curves.values():
        c.points.sort(key=lambda p: p[0])
    return order_curves(list(curves.values()), benchmarks)


def curves_table(data) -> Table | None:
    """One row per evaluated iteration of every curve: run, iteration, fraction, each benchmark, mean."""
    if not data.curves:
        return None
    bench = data.benchmarks
    rows = []
    for c in data.curves:
        for i, (n, metrics) in enumerate(c.points):
            def origin(b, n=n):
                return Origin(c.name if n == c.iters else f"{c.name}@{n}", c.nodes.get(n), b, iteration=n)
            rows.append(Row([text_cell(c.name if i == 0 else ""), Cell(value=float(n), digits=0),
                             Cell(value=n / c.iters), *[Cell(value=metrics.get(b), origin=origin(b)) for b in bench],
                             Cell(value=c.mean(bench, i), origin=origin(None))], rule_before=i == 0 and bool(rows)))
    return Table(key="learning_curves", caption="Learning curves: zero-shot error at each evaluated iteration of "
                 "the fine-tunes and mixes (final ranking order; a run stopped early ends where it stopped)",
                 columns=["Run", "Iteration", "Fraction", *[data.label(b) for b in bench], "Mean"],
                 align="lrr" + "r" * (len(bench) + 1), rows=rows)


def learning_curves(data, stem: Path, formats=("png",)) -> list[Path]:
    """One panel per benchmark and one for the mean: error against iterations, a line per run, the legend in
    the final ranking's order (single runs solid, mixes dashed)."""
    if not data.curves:
        return []
    from matplotlib.figure import Figure

    from orchestrator.report.figures import _save

    panels = [*data.benchmarks, None]
    cols = min(3, len(panels))
    rows = -(-len(panels) // cols)
    fig = Figure(figsize=(4.2 * cols, 3.2 * rows + 0.9), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False)
    lines = []
    for ax, b in zip(axes.flat, panels):
        for c in data.curves:
            xs = [n for n, _ in c.points]
            ys = [(c.mean(data.benchmarks, i) if b is None else m.get(b)) for i, (_, m) in enumerate(c.points)]
            line, = ax.plot(xs, [np.nan if y is None else y for y in ys], marker="o", markersize=3, linewidth=1.2,
                            linestyle="--" if c.kind == "mix" else "-", label=c.name)
            if b is None:
                lines.append(line)
        ax.set_title("Mean" if b is None else data.label(b), fontsize=10)
        ax.set_xlabel("iterations", fontsize=8)
        ax.set_ylabel("error", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(panels):]:
        ax.set_visible(False)
    fig.legend(handles=lines, loc="outside lower center", ncols=min(6, len(lines)), fontsize=7)
    return _save(fig, stem, formats)
