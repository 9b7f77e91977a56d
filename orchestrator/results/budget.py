"""Ranking on a budget: stop the fine-tunes of settled datasets early, and measure what that costs in fidelity.

`rank --budget halving` trains every dataset to the first rung (a fraction of the fine-tune schedule; the
configured `evaluation.at` fractions below 1, else 1/eta² and 1/eta), evaluates each, and stops the datasets
whose mean error is, with paired bootstrap confidence over the benchmark images (`orchestrator.stats`, as
the report's `--ci`), worse than the K-th best, K = max(keep, ceil(alive / eta)); a difference within the
interval is a tie and keeps the dataset. The rest continue to the next rung, and the last survivors to the full schedule.
A stopped dataset keeps its last evaluations and ranks below every dataset that ran further, in the order of
its last mean, marked with the fraction it reached. Segments are keyed by (model key, iteration), so a later
`rank --budget full` continues each stopped run from where it paused and costs only the remaining iterations.
Compute is counted as iterations × batch size summed over the fine-tunes; where the full ranking is in the
store, Kendall's tau and the top-k agreement say how far the budget ranking is from it.
"""
from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

from orchestrator.planning.plan import check_runnable
from orchestrator.planning.segments import SEGMENT, evaluations_of, segment_iterations, segment_key, subplan
from orchestrator.results.ranking import Candidate, rank
from orchestrator.results.stored import headline, image_values, measured_candidates
from orchestrator.running.scheduler import execute, summarize
from orchestrator.running.states import reset_nodes
from orchestrator.stats import finite, replicate_means
from orchestrator.store import DONE

STRATEGIES = ("full", "halving")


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


def rungs(config, eta: float) -> list[float]:
    """The fractions at which halving decides: `evaluation.at` below 1, else 1/eta² and 1/eta."""
    configured = sorted(f for f in config.evaluation.at if f < 1)
    if configured:
        return configured
    return [eta ** -2, eta ** -1]


# ------------------------------------------------------------------------------------------------ the rule

def keep_count(alive: int, keep: int, eta: float) -> int:
    """K, the rank a dataset must be confidently worse than to be stopped: max(keep, ceil(alive / eta))."""
    return max(int(keep), math.ceil(alive / eta))


def halving_step(standings: Sequence[Standing], benchmarks: Sequence[str], *, keep: int = 3, eta: float = 3.0,
                 n_boot: int = 1000, seed: int = 0, level: float = 0.95) -> list[str]:
    """The datasets to stop at this rung: those whose mean is worse than the K-th best's with confidence `level`
    (the paired bootstrap difference's lower bound is above zero). Datasets without per-image metrics on every
    benchmark cannot be shown worse and are kept."""
    scored = sorted((s for s in standings if s.mean(benchmarks) is not None),
                    key=lambda s: (s.mean(benchmarks), s.dataset))
    k = keep_count(len(scored), keep, eta)
    if len(scored) <= k:
        return []
    total, complete, _ = replicate_means(scored, list(benchmarks), n_boot=n_boot, seed=seed, level=level)
    ref = k - 1
    stopped = []
    for i in range(k, len(scored)):
        if not (complete[i] and complete[ref]):
            continue
        diff = total[i] - total[ref]
        if np.isfinite(diff).any() and np.nanpercentile(diff, 100 * (1 - level) / 2) > 0:
            stopped.append(scored[i].dataset)
    return stopped


def budget_ranking(standings: Sequence[Standing], benchmarks: Sequence[str]) -> tuple[list[dict], list[dict]]:
    """(entries, failures): datasets that ran further first; within one iteration, by mean (ties by name).
    Each entry carries `fraction_reached` and `iteration`."""
    entries, failures = [], []
    for iteration in sorted({s.iteration for s in standings}, reverse=True):
        group = [s for s in standings if s.iteration == iteration]
        ranked, failed = rank([Candidate(dataset=s.dataset, label=s.label, node=s.node, metrics=s.metrics,
                                         error=s.error) for s in group], benchmarks)
        by_name = {s.dataset: s for s in group}
        for e in ranked:
            s = by_name[e["dataset"]]
            entries.append(dict(e, rank=len(entries) + 1, fraction_reached=s.fraction, iteration=s.iteration))
        failures += [dict(f, fraction_reached=by_name[f["dataset"]].fraction) for f in failed]
    return entries, failures


def budget_figures(strategy: str, reached: Mapping[str, int], iters: int, batch: int) -> dict:
    """Compute spent against the full budget: iterations × batch size summed over the fine-tunes."""
    spent = sum(int(n) for n in reached.values()) * int(batch)
    full = len(reached) * int(iters) * int(batch)
    return {"strategy": strategy, "iterations_spent": spent, "iterations_full": full,
            "fraction": spent / full if full else 1.0}


def kendall_tau(order: Sequence[str], reference: Sequence[str]) -> float | None:
    """Kendall's tau between two orders of the same items (those in both; no ties): 1 identical, -1 reversed."""
    common = [x for x in order if x in set(reference)]
    pos = {x: i for i, x in enumerate(x for x in reference if x in set(common))}
    n = len(common)
    if n < 2:
        return None
    concordant = sum(1 if pos[common[i]] < pos[common[j]] else -1 for i in range(n) for j in range(i + 1, n))
    return concordant / (n * (n - 1) / 2)


def fidelity(order: Sequence[str], reference: Sequence[str], k: int) -> dict:
    """How the budget ranking `order` compares with the full ranking `reference` (both best first)."""
    k = min(k, len(reference))
    return {"kendall_tau": kendall_tau(order, reference), "top_k": k,
            "top_k_identical": list(order[:k]) == list(reference[:k]),
            "top_k_overlap": len(set(order[:k]) & set(reference[:k])), "full_order": list(reference)}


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


def full_order(store, config, planner, singles) -> list[str] | None:
    """The full-budget ranking's order when every fine-tune and its evaluations are in the store, else None."""
    entries, failures = rank(measured_candidates(store, config, planner, singles),
                             [b.benchmark for b in config.benchmarks])
    return None if failures else [e["dataset"] for e in entries]


# ------------------------------------------------------------------------------------------------ the run

def run_halving(config, store, experiment_id: int, planned, *, keep: int = 3, eta: float = 3.0, seed: int = 0,
                retry_failed: bool = False, rerun=(), display: bool = True, n_boot: int = 1000,
                level: float = 0.95, executor=None) -> tuple[int, dict]:
    """Successive halving over the rank plan `planned` (planned with the rungs' fractions); returns
    (exit code, {"entries", "failures", "budget", "rungs", "fidelity"})."""
    planner, plan, base, singles = planned
    benchmarks = [b.benchmark for b in config.benchmarks]
    sched = config.schedule("finetune")
    iters, batch = int(sched.iters), int(sched.batch_size)
    if rerun:
        check_runnable(config)
        reset_nodes(store, plan, rerun, config.runs_dir)
    pretrained = [n.key for n in plan if n.kind == "pretrain"]   # every configured model's baseline
    fixed = pretrained + [e.key for key in pretrained for e in evaluations_of(plan, key)]
    alive = [ds for ds in config.train]
    final: dict[str, Standing] = {}
    steps, code = [], 0
    points = sorted({n for f in rungs(config, eta) for n in segment_iterations([f], iters)})

    def run(keys: list[str]) -> None:
        nonlocal code
        sub = subplan(plan, fixed + keys)
        report = execute(config, store, sub, experiment_id, retry_failed=retry_failed, display=display,
                         executor=executor)
        if display:
            summarize(report, sub)
        code = max(code, report.exit_code)

    for n in points:
        keys = []
        for ds in alive:
            seg = segment_key(singles[ds.name].key, n)
            keys += [seg] + [e.key for e in evaluations_of(plan, seg)]
        run(keys)
        standings = [read_standing(store, config, ds, segment_key(singles[ds.name].key, n), n, iters)
                     for ds in alive]
        broken = {s.dataset for s in standings if s.error}
        stopped = halving_step([s for s in standings if not s.error], benchmarks, keep=keep, eta=eta,
                               n_boot=n_boot, seed=seed, level=level)
        for s in standings:
            if s.error or s.dataset in stopped:
                final[s.dataset] = s
        steps.append({"iteration": n, "fraction": n / iters, "alive": [ds.name for ds in alive],
                      "k": keep_count(len(alive) - len(broken), keep, eta), "stopped": stopped,
                      "failed": sorted(broken)})
        alive = [ds for ds in alive if ds.name not in stopped and ds.name not in broken]
        if display and stopped:
            print(f"halving at {n}/{iters} iterations: stopped {', '.join(stopped)}; "
                  f"{len(alive)} continue", file=sys.stderr)
    keys = []
    for ds in alive:
        node = singles[ds.name]
        keys += [node.key] + [e.key for e in evaluations_of(plan, node.key)]
    if keys:
        run(keys)
    for ds in alive:
        final[ds.name] = read_standing(store, config, ds, singles[ds.name].key, iters, iters)
    ordered = [final[ds.name] for ds in config.train]
    entries, failures = budget_ranking(ordered, benchmarks)
    reached = {s.dataset: s.iteration for s in ordered}
    reference = full_order(store, config, planner, singles)
    return code, {"entries": entries, "failures": failures, "budget": budget_figures("halving", reached, iters, batch),
                  "rungs": steps,
                  "fidelity": fidelity([e["dataset"] for e in entries], reference, keep) if reference else None}
