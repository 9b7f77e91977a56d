"""`orchestrate rank`: the baseline, one fine-tune per training dataset, four zero-shot evaluations each; the
ranking (mean of the headline metrics, ascending) is stored for `mix`."""
from __future__ import annotations

import argparse
import sys

from orchestrator.cli.common import emit_json


def add_run_arguments(parser: argparse.ArgumentParser) -> None:
    """Options shared by the commands that run nodes (rank, mix, demo)."""
    parser.add_argument("--retry-failed", action="store_true",
                        help="run failed nodes again (by default a failed node stays failed until asked)")
    parser.add_argument("--rerun", action="append", default=[], metavar="NODE|KIND",
                        help="recompute on purpose: a node key prefix, a node name (finetune:FSD), a kind "
                             "(evaluate) or a row label, with everything that depends on it (repeatable)")
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr")
    parser.add_argument("--json", action="store_true", help="print the outcome as one JSON object on stdout")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "rank", help="fine-tune one model per training dataset, evaluate zero-shot, store the ranking",
        description="Plan and run the baseline (the pretrained model) and one fine-tune per training dataset of "
                    "the configuration, each evaluated on every benchmark; rank the datasets by the mean of the "
                    "benchmarks' headline metrics (ascending, ties by name) and store the ranking. Nodes already "
                    "in the store are reused: a second run costs nothing. Exit 0: all done; 1: some node failed "
                    "(the rest is stored); 2: bad configuration (nothing started).")
    add_run_arguments(p)
    p.set_defaults(func=run)


def model_metrics(store, model_key: str) -> dict[str, float | None]:
    """{benchmark: headline value} of a model node's stored evaluations."""
    return {e.benchmark: e.value for e in store.evaluations(model_keys=[model_key])}


def plan_rank(config):
    """Plan (datasets checked, fingerprints taken) before anything is stored or started:
    (planner, plan, baseline node, singles) of the ranking model; with several models the plan also holds
    every other model's baseline (its pretrained model, evaluated), the SF-only rows of the strategy table."""
    from orchestrator.plan import model_planners
    planner, *others = model_planners(config)
    plan, base, singles = planner.rank_plan()
    for other in others:
        plan.extend(other.baseline_plan()[0])
    return planner, plan, base, singles


def baselines(config, store, planner) -> list[dict]:
    """Every configured model's baseline: {"model", "node", "metrics"} (ranking model first)."""
    out = []
    for model in config.models:
        node = planner.for_model(model).pretrain()
        out.append({"model": model.display, "node": node.key, "metrics": model_metrics(store, node.key)})
    return out


def run_rank(config, store, experiment_id: int, args, planned=None) -> tuple[int, dict]:
    """Run the rank plan and store its ranking; returns (exit code, {"ranking_id", "entries", "failures"})."""
    from orchestrator.ranking import measured_candidates, rank
    from orchestrator.scheduler import execute, summarize
    planner, plan, base, singles = planned or plan_rank(config)
    report = execute(config, store, plan, experiment_id, retry_failed=args.retry_failed, rerun=args.rerun,
                     display=not args.quiet)
    if not args.quiet:
        summarize(report, plan)
    benchmarks = [b.benchmark for b in config.benchmarks]
    entries, failures = rank(measured_candidates(store, config, planner, singles), benchmarks)
    ranking_id = store.add_ranking(experiment_id, entries, failures, source="measured")
    baseline = model_metrics(store, base.key)
    return report.exit_code, {"ranking_id": ranking_id, "entries": entries, "failures": failures,
                              "ranking_model": config.model.display,
                              "baseline": {"node": base.key, "metrics": baseline},
                              "baselines": baselines(config, store, planner)}


def print_ranking(config, outcome: dict, stream=None) -> None:
    stream = stream or sys.stdout
    benchmarks = [b.benchmark for b in config.benchmarks]
    labels = {b.benchmark: b.label for b in config.benchmarks}
    head = f"{'rank':>4}  {'dataset':<24}" + "".join(f"{labels[b]:>9}" for b in benchmarks) + f"{'mean':>9}"
    print(head, file=stream)
    rows = outcome.get("baselines") or [dict(outcome.get("baseline") or {}, model=None)]
    for row in rows:
        base = row.get("metrics") or {}
        if not base:
            continue
        vals = [base.get(b) for b in benchmarks]
        mean = sum(vals) / len(vals) if all(v is not None for v in vals) else None
        name = config.pretrain.label + (f" {row['model']}" if config.multi_model else " (baseline)")
        print(f"{'-':>4}  {name:<24}" + "".join(f"{v:9.2f}" if v is not None else f"{'-':>9}" for v in vals) +
              (f"{mean:9.2f}" if mean is not None else f"{'-':>9}"), file=stream)
    if config.multi_model:
        print(f"ranked with {config.model.display} (the first configured model)", file=stream)
    for e in outcome["entries"]:
        print(f"{e['rank']:>4}  {e['dataset']:<24}" + "".join(f"{e['metrics'][b]:9.2f}" for b in benchmarks) +
              f"{e['mean']:9.2f}", file=stream)
    for f in outcome["failures"]:
        print(f"{'x':>4}  {f['dataset']:<24}  not ranked: {f['reason']}", file=stream)


def run(args) -> int:
    from orchestrator.config import load_config_from_args
    from orchestrator.scheduler import open_store, register_experiment
    config = load_config_from_args(args)
    planned = plan_rank(config)
    store = open_store(config)
    try:
        experiment_id = register_experiment(store, config)
        code, outcome = run_rank(config, store, experiment_id, args, planned)
    finally:
        store.close()
    if args.json:
        emit_json({"experiment": config.name, "exit": code, **outcome})
    else:
        print_ranking(config, outcome)
    return code
