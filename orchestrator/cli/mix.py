"""`orchestrate mix --up-to K`: MIX_1..MIX_K, the cumulative mixes of the top-ranked datasets, each fine-tuned
from the pretrained model and evaluated zero-shot. The ranking comes from the store (`rank` runs first when
none is stored) and is stored with every mix, so MIX_k keeps its meaning when datasets are added later."""
from __future__ import annotations

import sys

from stereo.errors import StereoError

from orchestrator.cli.common import emit_json
from orchestrator.cli.rank import add_run_arguments, baselines, model_metrics, require_roots, run_rank


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "mix", help="train the cumulative mixes MIX_1..MIX_K of the ranked datasets",
        description="Fine-tune one model per MIX_k (the k best datasets of the stored ranking, concatenated) for "
                    "k = 1..K and evaluate each on every benchmark. The ranking used must have been made from the "
                    "current fine-tune nodes with the configured metric and protocol per benchmark; otherwise "
                    "`rank` runs first (what is missing is trained, the rest reused), or with --no-run the command "
                    "refuses. With `replicates: N` every mix is trained N times with derived seeds and shown as "
                    "their mean. Exit 0: all done; 1: some node failed, or the ranking left datasets out because "
                    "they failed; 2: bad input (e.g. K larger than the number of ranked datasets).")
    p.add_argument("--up-to", dest="up_to", type=int, required=True, metavar="K",
                   help="largest mix size (MIX_1..MIX_K are trained)")
    p.add_argument("--use-imported-ranking", action="store_true",
                   help="rank from imported single-dataset rows (`orchestrate import`) instead of measured runs, "
                        "e.g. to replay the paper's published ranking with your own model")
    p.add_argument("--no-run", action="store_true",
                   help="run nothing to get a ranking: refuse (exit 2, with the reason) unless the stored ranking "
                        "was made from the current fine-tunes with the configured metrics and protocol")
    p.add_argument("--ranking", choices=["auto", "full", "budget"], default="auto",
                   help="which stored ranking: auto (a full ranking when one is current, else a budgeted one from "
                        "`rank --budget halving`), full, or budget (refused when none of that kind is current)")
    add_run_arguments(p)
    p.set_defaults(func=run)


def resolve_ranking(config, store, experiment_id: int, args, planned=None) -> tuple[int, dict]:
    """(exit code of any rank run, ranking {"ranking_id", "entries", "failures"}) the mixes are built from."""
    from orchestrator.results.ranking import rank
    from orchestrator.results.stored import imported_candidates
    benchmarks = [b.benchmark for b in config.benchmarks]
    if args.use_imported_ranking:
        entries, failures = rank(imported_candidates(store, config), benchmarks)
        if not entries:
            raise StereoError("--use-imported-ranking: the store holds no imported single-dataset rows with a value "
                              "on every benchmark for the configured training datasets (see `orchestrate import`)")
        ranking_id = store.add_ranking(experiment_id, entries, failures, source="imported")
        return 0, {"ranking_id": ranking_id, "entries": entries, "failures": failures}
    from orchestrator.results.current import current_results
    choice = getattr(args, "ranking", "auto") or "auto"
    current = current_results(store, config, experiment_id, planned=planned, ranking=choice)
    stored, reason = current.ranking, current.ranking_problem
    if stored is not None and not stored.entries:
        reason = "the stored ranking ranks no dataset"
    elif stored is not None and args.retry_failed and stored.failures:
        reason = "--retry-failed: the stored ranking left datasets out"
    elif stored is not None:
        return 0, {"ranking_id": stored.id, "entries": stored.entries, "failures": stored.failures,
                   "strategy": current.strategy}
    if choice == "budget":   # a budgeted ranking is made by `rank --budget`, never silently by a full rank
        raise StereoError(f"mix --ranking budget: {reason}")
    if getattr(args, "no_run", False):
        raise StereoError(f"mix --no-run: the stored ranking cannot be used: {reason}; run `orchestrate rank` (or "
                          f"mix without --no-run)")
    if not args.quiet:
        print(f"mix: running `rank` first: {reason}", file=sys.stderr)
    return run_rank(config, store, experiment_id, args, planned)


def run_mix(config, store, experiment_id: int, args, planned=None) -> tuple[int, dict]:
    """MIX_1..MIX_K of every configured model, all from the one stored ranking (the ranking model's)."""
    from orchestrator.planning.plan import Plan, model_planners
    from orchestrator.results.ranking import mean_of, replicate_metrics
    from orchestrator.running.scheduler import execute, summarize
    if args.up_to > len(config.train):
        raise StereoError(f"--up-to {args.up_to} is larger than the number of training datasets "
                          f"({len(config.train)})")
    rank_code, ranking = resolve_ranking(config, store, experiment_id, args, planned)
    strategy = ranking.get("strategy") or (ranking.get("budget") or {}).get("strategy") or "full"
    if not args.quiet:
        print(f"mix: from ranking #{ranking['ranking_id']} ({strategy} ranking)", file=sys.stderr)
    order = [e["dataset"] for e in ranking["entries"]]
    if args.up_to > len(order):
        failed = ", ".join(f"{f['dataset']} ({f['reason']})" for f in ranking["failures"]) or "none"
        raise StereoError(f"--up-to {args.up_to} is larger than the number of ranked datasets ({len(order)}); "
                          f"not ranked: {failed}")
    if ranking["failures"]:  # the mixes are built without them: say so, and do not call it a success
        rank_code = max(rank_code, 1)
        if not args.quiet:
            for f in ranking["failures"]:
                print(f"mix: {f['dataset']} is not in the ranking {ranking['ranking_id']}: {f['reason']}",
                      file=sys.stderr)
    plan, planned = Plan(), []
    planners = model_planners(config)
    for planner in planners:
        model_plan, mixes = planner.mix_plan(order, args.up_to, ranking["ranking_id"])
        plan.extend(model_plan)
        planned += [(planner.model.display, node) for node in mixes]
    report = execute(config, store, plan, experiment_id, retry_failed=args.retry_failed, rerun=args.rerun,
                     display=not args.quiet)
    if not args.quiet:
        summarize(report, plan, label="mix")
    benchmarks = [b.benchmark for b in config.benchmarks]
    rows = []
    by_model = {p.model.display: (p, p.pretrain()) for p in planners}
    for model, node in planned:
        metrics = model_metrics(store, node.key, config)
        row = {"model": model, "k": node.k, "datasets": node.datasets, "node": node.key, "metrics": metrics}
        replicates = by_model[model][0].mix_replicates(node, by_model[model][1])
        if replicates:      # `replicates: N`: the mix's values are the means over its N seed replicates
            runs = [metrics, *(model_metrics(store, r.key, config) for r in replicates)]
            row["replicates"] = [{"replicate": i, "node": n.key, "metrics": m, "mean": mean_of(m, benchmarks)}
                                 for i, (n, m) in enumerate(zip([node, *replicates], runs))]
            row["metrics"] = metrics = replicate_metrics(runs, benchmarks)
        rows.append(dict(row, mean=mean_of(metrics, benchmarks)))
    return max(rank_code, report.exit_code), {"ranking_id": ranking["ranking_id"], "ranking_strategy": strategy,
                                              "ranking": ranking["entries"],
                                              "failures": ranking["failures"], "ranking_model": config.model.display,
                                              "baselines": baselines(config, store, planners[0]), "mixes": rows}


def run(args) -> int:
    from orchestrator.cli._locate import load_config
    from orchestrator.planning.plan import plan_rank
    from orchestrator.running.session import open_store, register_experiment
    config = load_config(args)
    if args.up_to > len(config.train) or args.up_to < 1:
        raise StereoError(f"--up-to must be between 1 and the number of training datasets ({len(config.train)}), "
                          f"got {args.up_to}")
    if args.dry_run:
        if args.use_imported_ranking:
            raise StereoError("--dry-run plans from the measured ranking; leave out --use-imported-ranking")
        from orchestrator.cli import _dryrun
        return _dryrun.run(args, config, "mix", up_to=args.up_to)
    require_roots(config)
    if args.use_imported_ranking:
        from orchestrator.planning.plan import preflight
        preflight(config)
    planned = None if args.use_imported_ranking else plan_rank(config)  # checks the data before anything starts
    store = open_store(config)
    try:
        experiment_id = register_experiment(store, config)
        code, outcome = run_mix(config, store, experiment_id, args, planned)
    finally:
        store.close()
    if args.json:
        emit_json({"experiment": config.name, "exit": code, **outcome})
    else:
        labels = {b.benchmark: b.label for b in config.benchmarks}
        benchmarks = [b.benchmark for b in config.benchmarks]
        models = config.multi_model
        print((f"{'model':<16}" if models else "") + f"{'mix':<8}" + "".join(f"{labels[b]:>9}" for b in benchmarks)
              + f"{'mean':>9}  datasets")
        for r in outcome["mixes"]:
            vals = "".join(f"{r['metrics'][b]:9.2f}" if r["metrics"].get(b) is not None else f"{'-':>9}"
                           for b in benchmarks)
            mean = f"{r['mean']:9.2f}" if r["mean"] is not None else f"{'-':>9}"
            print((f"{r['model']:<16}" if models else "") + f"MIX {r['k']:<4}{vals}{mean}  {'+'.join(r['datasets'])}")
    return code
