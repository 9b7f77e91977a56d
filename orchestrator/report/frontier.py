"""The fidelity–compute frontier: every budget strategy replayed on the experiment's recorded learning curves
(`orchestrator.results.strategies.simulate`, what `budget simulate --json` prints), as a table and a figure.

Present when the store holds curves: every dataset's full fine-tune and evaluations below the full schedule
(`evaluation.at`, or a halving run continued with `rank --budget full`), in every seed replicate. The noise
ceiling is `orchestrator.stats.noise_ceiling` (the full rankings of disjoint replicate halves compared): the one
stored with the ranking (`rank` with `replicates: N`) when there is one, else the same measure of the curves'
final points (`strategies.curves_noise_ceiling`); both need two replicates or more, and with one the table and
the figure say it is unknown. Replaying reads only: nothing is trained, evaluated or stored.
"""
from __future__ import annotations

from orchestrator.report.table import Cell, Row, Table, text_cell
from orchestrator.results.curves import current_curves
from orchestrator.results.strategies import DEFAULT_SPECS, ceiling_entry, parse_strategy, simulate


def stored_ceiling_entry(nc: dict) -> dict:
    """A stored `stats.noise_ceiling` in the frontier's shape (mean and interval: here the range over splits)."""
    return ceiling_entry(nc, f"stored with the ranking: {nc.get('replicates')} replicates, rankings of disjoint "
                             f"halves ({nc.get('splits')} split(s); range over the splits)")


def load_frontier(store, current, *, specs=DEFAULT_SPECS, slots: int | None = None,
                  stored_ceiling: dict | None = None) -> dict | None:
    """`simulate`'s result for `specs` on the current plan's curves (`current`: `results.current`), on the
    configured executor slots (else 1); None when some replicate misses a final point or nothing was recorded
    below the full schedule. A `stored_ceiling` (the ranking's) replaces the curves' noise ceiling, which stays
    under "noise_ceiling_curves"."""
    sets = [c for c in current_curves(store, current) if c.points]
    if not sets:
        return None
    for c in sets:
        if any(c.iters not in c.points.get(d, {}) for d in c.datasets) or not c.fractions():
            return None
    slots = slots or current.config.executor.slots or 1
    result = simulate([(s, parse_strategy(s)) for s in specs], sets, top=3, slots=slots)
    result.update(iters=sets[0].iters, batch=sets[0].batch, datasets=list(sets[0].datasets))
    if stored_ceiling and stored_ceiling.get("kendall_tau") is not None:
        result["noise_ceiling_curves"] = result["noise_ceiling"]
        result["noise_ceiling"] = stored_ceiling_entry(stored_ceiling)
    return result


def _pct(entry: dict) -> tuple[float | None, tuple[float, float] | None]:
    m, iv = entry.get("mean"), entry.get("interval")
    return (None if m is None else 100 * m), (None if not iv else (100 * iv[0], 100 * iv[1]))


def _plain(entry: dict) -> tuple[float | None, tuple[float, float] | None]:
    iv = entry.get("interval")
    return entry.get("mean"), (None if not iv else (iv[0], iv[1]))


def frontier_table(data) -> Table | None:
    """One row per strategy: compute share, make-span share, Kendall's tau, top-3 recall, regret (mean and
    95 % interval over replicates), and the noise ceiling's row when known."""
    f = data.frontier
    if not f:
        return None
    k = f["top_k"]
    rows = []
    ceiling = f.get("noise_ceiling")
    if ceiling:
        tau, tau_iv = _plain(ceiling["kendall_tau"])
        top, top_iv = _plain(ceiling["top_k_recall"])
        rows.append(Row([text_cell("noise ceiling"), Cell(value=100.0, digits=0),
                         Cell(value=100.0, digits=0), Cell(value=tau, interval=tau_iv),
                         Cell(value=top, interval=top_iv), Cell()]))
    for s in f["strategies"]:
        c, c_iv = _pct(s["compute_fraction"])
        span, span_iv = _pct(s["makespan_fraction"])
        tau, tau_iv = _plain(s["kendall_tau"])
        top, top_iv = _plain(s["top_k_recall"])
        reg, reg_iv = _plain(s["regret"])
        rows.append(Row([text_cell(s["strategy"]), Cell(value=c, interval=c_iv, digits=0),
                         Cell(value=span, interval=span_iv, digits=0), Cell(value=tau, interval=tau_iv),
                         Cell(value=top, interval=top_iv), Cell(value=reg, interval=reg_iv, digits=3)]))
    n = len(f["replicates"])
    notes = [f"Each strategy replayed on the recorded learning curves ({n} seed replicate(s), "
             f"{len(f['datasets'])} datasets, {f['iters']:,} iterations × batch {f['batch']}) by the code "
             f"`rank --budget` runs; fidelity against the full ranking of the {f['reference']}; mean and 95 % "
             f"interval over replicates. Compute: iterations × batch against the full ranking's; make-span: its "
             f"schedule on {f['slots']} slot(s), a segment taking time equal to its iterations, against the full "
             f"ranking's. `orchestrate budget simulate --json` prints the same numbers."]
    if ceiling:
        notes.append(f"Noise ceiling: {ceiling['source']}.")
    else:
        notes.append("Noise ceiling unknown: one seed replicate (`replicates: N` with N >= 2 measures it).")
    return Table(key="frontier", caption="Ranking on a budget: fidelity against compute for each strategy "
                 "(the frontier)", columns=["Strategy", "Compute %", "Make-span %", "Kendall's τ",
                                            f"Top-{k} recall", "Regret"],
                 align="lrrrrr", rows=rows, notes=notes)


def frontier_caption(frontier: dict) -> str:
    ceiling = frontier.get("noise_ceiling")
    tail = (f"the noise ceiling ({ceiling['source']}) drawn dashed, its interval grey" if ceiling
            else "no noise ceiling: one seed replicate (`replicates: N` >= 2 measures it)")
    return ("Fidelity (Kendall's τ against the full ranking) against compute (share of the full ranking's "
            "iterations × batch), one colour per strategy, 95 % intervals over replicates shaded; " + tail)
