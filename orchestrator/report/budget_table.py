"""The compute a budget ranking spent and how close it came to the full ranking (`rank --budget halving`).

Read from the latest halving ranking in the store (each entry carries the fraction of the fine-tune schedule
its dataset reached) and the configured fine-tune schedule; where every dataset's full fine-tune is also in the
report's single-dataset rows, Kendall's tau and the top-k agreement compare the two orders.
"""
from __future__ import annotations

from orchestrator.report.table import Cell, Row, Table, text_cell
from orchestrator.results.budget import budget_figures, fidelity

TOP_K = 3


def load_budget(store, exp) -> dict | None:
    """{"entries", "iters", "batch"} of the experiment's latest halving ranking, or None."""
    ranking = store.ranking(exp.id, source="halving")
    if ranking is None or not ranking.entries:
        return None
    sched = ((exp.config or {}).get("schedule") or {}).get("finetune") or {}
    basis = getattr(ranking, "basis", None) or {}
    # seed replicates the ranking trained (its basis records replicates 1..N-1 per dataset)
    replicates = 1 + max((len(v) for v in (basis.get("replicates") or {}).values()), default=0)
    return {"entries": list(ranking.entries), "failures": list(ranking.failures or []),
            "finetunes": dict(basis.get("finetunes") or {}), "replicates": replicates,
            "iters": int(sched.get("iters", 0) or 0), "batch": int(sched.get("batch_size", 1) or 1)}


def budget_summary(data) -> dict | None:
    """The figures of `rank --budget halving --json` ("budget" and "fidelity") from the report's data."""
    b = data.budget
    if not b or not b["iters"]:
        return None
    everyone = b["entries"] + b["failures"]
    reached = {e["dataset"]: round(float(e.get("fraction_reached", 1.0)) * b["iters"]) for e in everyone}
    out = {"budget": budget_figures("halving", reached, b["iters"], b["batch"], b.get("replicates", 1)), "fidelity": None}
    order = [e["dataset"] for e in b["entries"]]
    singles = [r for r in data.of_ranking_model(data.of_kind("single", imported=False))
               if r.datasets and r.datasets[0] in reached]
    # the full ranking's order by mean (the report's own ranks follow the stored, i.e. the halving, ranking)
    complete = [r for r in singles if r.mean(data.benchmarks) is not None]
    ranked = [r.datasets[0] for r in sorted(complete, key=lambda r: (r.mean(data.benchmarks), r.datasets[0]))]
    if sorted(ranked) == sorted(order) and not b["failures"]:
        out["fidelity"] = fidelity(order, ranked, TOP_K)
    return out


def budget_table(data) -> Table | None:
    """One row: the compute spent against the full budget and, when measurable, the fidelity."""
    summary = budget_summary(data)
    if summary is None:
        return None
    b, f = summary["budget"], summary["fidelity"]
    tau = f["kendall_tau"] if f else None
    top = (("yes" if f["top_k_identical"] else "no") + f" ({f['top_k_overlap']} of {f['top_k']} in common)"
           if f else None)
    row = Row([text_cell(b["strategy"]), Cell(value=float(b["iterations_spent"]), digits=0),
               Cell(value=float(b["iterations_full"]), digits=0), Cell(value=100 * b["fraction"], digits=1),
               Cell(value=tau), text_cell(top)])
    notes = ["Compute: fine-tune iterations × batch size summed over the training datasets."]
    if f is None:
        notes.append("Kendall's tau and the top-k agreement need every dataset's full fine-tune in the store "
                     "(`orchestrate rank --budget full` continues the stopped ones).")
    return Table(key="budget", caption="Ranking on a budget: compute spent by `rank --budget halving` against the "
                 "full ranking, and its agreement with the full ranking",
                 columns=["Strategy", "Iterations × batch", "Full budget", "% of full", "Kendall's τ",
                          f"Top-{TOP_K} identical"], align="lrrrrl", rows=[row], notes=notes)
