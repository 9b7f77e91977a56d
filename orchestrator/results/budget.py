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

With `replicates: N` (N >= 2) every seed replicate of each alive dataset is trained to each rung, and the
strategy decides on the dataset's mean over them (`curves.replicate_standing`: the full ranking's mean; the
confidence rule's bootstrap draws the replicates as well as the images), compute counts all N replicates, and
the full ranking compared with is the replicate means' (`stored.replicate_candidates`).
"""
from __future__ import annotations

import dataclasses
import sys

from orchestrator.planning.plan import check_runnable
from orchestrator.planning.segments import evaluations_of, segment_key, subplan
from orchestrator.results.curves import (Standing, read_standing, replicate_standing,  # noqa: F401 (the budget's own)
                                         stored_fractions)
from orchestrator.results.ranking import rank
from orchestrator.results.stored import replicate_candidates
from orchestrator.results.strategies import (_check, budget_figures, parse_strategy, budget_ranking, drive,  # noqa: F401
                                             fidelity, halving_fractions, halving_step, keep_count)
from orchestrator.running.executors import create_executor
from orchestrator.running.scheduler import execute, summarize
from orchestrator.running.states import reset_nodes
from orchestrator.stats import kendall_tau  # noqa: F401  (budget's callers read it here)
from orchestrator.store import DONE


def live_strategy(spec: str, config, *, eta: float = 3.0, keep: int = 3):
    """The strategy `rank --budget SPEC` runs: `strategies.parse_strategy(SPEC)` (`halving`, `asha`,
    `extrapolate:rungs=0.2/0.5`, `topk:k=5,f=0.2`, ...; StereoError naming an unknown name or parameter). A bare
    name takes `eta` and `keep` from `--eta`/`--keep` where the strategy has them, and halving the
    configuration's seed."""
    strategy = parse_strategy(spec)
    if ":" not in spec:
        fields = vars(strategy)
        given = {"eta": float(eta), "keep": int(keep), "seed": int(config.seed)}
        strategy = dataclasses.replace(strategy, **{k: v for k, v in given.items() if k in fields})
        _check(strategy, f"{spec} --eta {eta} --keep {keep}")
    return strategy


def rungs(config, eta: float) -> list[float]:
    """The fractions at which halving decides: `evaluation.at` below 1, else 1/eta² and 1/eta."""
    return halving_fractions(config.evaluation.at, eta)


# ------------------------------------------------------------------------------------------------ the store

def full_order(store, config, planner, base, singles) -> list[str] | None:
    """The full-budget ranking's order (over the seed replicates' means with `replicates: N`) when every
    fine-tune and its evaluations are in the store, else None."""
    entries, failures = rank(replicate_candidates(store, config, planner, base, singles),
                             [b.benchmark for b in config.benchmarks])
    return None if failures else [e["dataset"] for e in entries]


# ------------------------------------------------------------------------------------------------ the run

def run_strategy(config, store, experiment_id: int, planned, strategy, *, retry_failed: bool = False, rerun=(),
                 display: bool = True, executor=None, top: int = 3, slots: int = 1) -> tuple[int, dict]:
    """`strategy` run live: each observation trains the alive datasets' segments to the iteration (through the
    scheduler; every seed replicate's with `replicates: N`), evaluates them and reads their standings from the
    store (each dataset's mean over its replicates: `replicate_standing`)."""
    planner, plan, base, singles = planned
    benchmarks = [b.benchmark for b in config.benchmarks]
    sched = config.schedule("finetune")
    iters, batch = int(sched.iters), int(sched.batch_size)
    if rerun:
        check_runnable(config)
        reset_nodes(store, plan, rerun, config.runs_dir)
    pretrained = [n.key for n in plan if n.kind == "pretrain"]   # every configured model's baseline
    fixed = pretrained + [e.key for key in pretrained for e in evaluations_of(plan, key)]
    by_name = {ds.name: ds for ds in config.train}
    code = 0
    # one executor for the whole walk, created when an observation first has something to run: its warm worker
    # (the local fork server) starts once per ranking, not at every rung (ASHA observes many times)
    own = executor is None
    shared = {"executor": executor}

    def the_executor():
        if shared["executor"] is None:
            shared["executor"] = create_executor(config)
        return shared["executor"]

    # each dataset's fine-tunes: replicate 0 (the ranked one), then replicates 1..N-1 (`replicates: N`)
    runs = {ds.name: [singles[ds.name]] for ds in config.train}
    for _, nodes in planner.replicates(base):
        for name, node in nodes.items():
            runs[name].append(node)

    def trained_key(node, n: int) -> str:
        return node.key if n == iters else segment_key(node.key, n)

    def observe(n: int, names: list[str]) -> list[Standing]:
        nonlocal code
        keys = []
        for name in names:
            for node in runs[name]:
                key = trained_key(node, n)
                keys += [key] + [e.key for e in evaluations_of(plan, key)]
        sub = subplan(plan, fixed + keys)
        states = store.states(list(sub.nodes))
        todo = rerun or retry_failed or any(states.get(k) != DONE for k in sub.nodes)
        report = execute(config, store, sub, experiment_id, retry_failed=retry_failed, display=display,
                         executor=the_executor() if todo else shared["executor"])
        if display:
            summarize(report, sub)
        code = max(code, report.exit_code)
        return [replicate_standing([read_standing(store, config, by_name[name], trained_key(node, n), n, iters)
                                    for node in runs[name]], benchmarks) for name in names]

    try:
        outcome = drive(strategy, [ds.name for ds in config.train], iters, benchmarks, observe,
                        config.evaluation.at, slots=slots)
    finally:
        if own and shared["executor"] is not None:
            shared["executor"].close()
    if display:
        for step in outcome.steps:
            if step["stopped"]:
                alive = len(step["alive"]) - len(step["stopped"]) - len(step["failed"])
                print(f"{strategy.name} at {step['iteration']}/{iters} iterations: stopped "
                      f"{', '.join(step['stopped'])}; {alive} continue", file=sys.stderr)
    entries, failures = budget_ranking(outcome.final, benchmarks)
    reference = full_order(store, config, planner, base, singles)
    return code, {"entries": entries, "failures": failures, "replicates": int(config.replicates),
                  "budget": budget_figures(strategy.name, outcome.reached, iters, batch, config.replicates),
                  "rungs": outcome.steps,
                  "makespan": {"iterations": outcome.makespan, "slots": outcome.slots},
                  "fidelity": fidelity([e["dataset"] for e in entries], reference, top) if reference else None}
