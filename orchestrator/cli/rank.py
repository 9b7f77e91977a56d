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
    parser.add_argument("--json", action="store_true", help="print one JSON object on stdout: the outcome")
    from orchestrator.cli._dryrun import add_dry_run_argument
    add_dry_run_argument(parser)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "rank", help="fine-tune one model per training dataset, evaluate zero-shot, store the ranking",
        description="Plan and run the baseline (the pretrained model) and one fine-tune per training dataset of "
                    "the configuration, each evaluated on every benchmark; rank the datasets by the mean of the "
                    "benchmarks' headline metrics (ascending, ties by name) and store the ranking. Nodes already "
                    "in the store are reused: a second run costs nothing. With `replicates: N` (N >= 2) every "
                    "fine-tune is trained N times with derived seeds, each dataset is ranked by its mean over "
                    "them, and the noise ceiling (Kendall's tau and top-3 agreement between the rankings of "
                    "disjoint replicate halves) is printed and stored with the ranking. Exit 0: all done; 1: some "
                    "node failed (the rest is stored); 2: bad configuration (nothing started).")
    add_run_arguments(p)
    p.add_argument("--budget", default="full", metavar="STRATEGY",
                   help="full (default): every fine-tune runs its whole schedule; halving: pause every fine-tune "
                        "at the rungs (evaluation.at fractions below 1, else 1/eta^2 and 1/eta), stop the datasets "
                        "whose mean is confidently (95 %% bootstrap over the benchmark images) worse than the "
                        "K-th best, and train only the rest further; asha: asynchronous successive halving on "
                        "the same rungs (a dataset goes on as soon as it is in the top 1/eta of those that "
                        "finished its rung, in the order a schedule on --slots slots finishes them); any strategy "
                        "of `budget simulate` with its parameters (NAME:key=value,...: extrapolate:rungs=0.2/0.5, "
                        "topk:k=5,f=0.2, hyperband, halving:eta=2,keep=4), run by the code the simulator "
                        "replays; `--budget full` later continues the stopped fine-tunes. With `replicates: N` "
                        "every seed replicate of a dataset still in the race trains to each rung and the strategy "
                        "decides on their mean (compute counts all N)")
    p.add_argument("--eta", type=float, default=3.0,
                   help="halving's reduction factor: K = max(--keep, ceil(datasets still running / eta)) and the "
                        "default rungs 1/eta^2, 1/eta (default 3)")
    p.add_argument("--keep", type=int, default=3, metavar="K",
                   help="halving never stops a dataset that may be among the best K (default 3); also the k of "
                        "the top-k agreement with the full ranking")
    p.add_argument("--slots", type=int, default=None, metavar="N",
                   help="asha: the slots of the schedule whose finishing order decides the promotions (default: "
                        "executor.slots, else 1); `budget simulate --slots N` replays the same decisions")
    p.set_defaults(func=run)


def model_metrics(store, model_key: str, config) -> dict[str, float | None]:
    """{benchmark: headline value by the configured metric} of a model node's stored evaluations."""
    from orchestrator.results.stored import headline
    metric = {b.benchmark: b.metric for b in config.benchmarks}
    return {e.benchmark: headline(e, metric.get(e.benchmark, e.metric))
            for e in store.evaluations(model_keys=[model_key])}


def baselines(config, store, planner) -> list[dict]:
    """Every configured model's baseline: {"model", "node", "metrics"} (ranking model first)."""
    out = []
    for model in config.models:
        node = planner.for_model(model).pretrain()
        out.append({"model": model.display, "node": node.key, "metrics": model_metrics(store, node.key, config)})
    return out


def run_rank(config, store, experiment_id: int, args, planned=None) -> tuple[int, dict]:
    """Run the rank plan and store its ranking; returns (exit code, {"ranking_id", "entries", "failures",
    "baseline", "budget"}; halving adds "rungs" and "fidelity")."""
    from orchestrator.planning.plan import plan_rank
    from orchestrator.results import budget
    from orchestrator.results.current import ranked_nodes, ranking_basis, replicate_keys
    budgeted = getattr(args, "budget", "full") != "full"
    if budgeted:
        strategy = budget.live_strategy(args.budget, config, eta=args.eta, keep=args.keep)
        planned = plan_rank(config, strategy.fractions(config.evaluation.at))
        code, outcome = budget.run_strategy(config, store, experiment_id, planned, strategy,
                                            retry_failed=args.retry_failed, rerun=args.rerun,
                                            display=not args.quiet, top=args.keep,
                                            slots=args.slots or config.executor.slots or 1)
        planner, base = planned[0], planned[2]
        # the basis names each dataset's fine-tune (a stopped one's entry names the segment it reached), so
        # `mix` builds on a halving ranking as on a full one
        finetunes = {name: planned[3][name].key for name in ranked_nodes(outcome["entries"], outcome["failures"])}
    else:
        code, outcome = _run_full(config, store, experiment_id, args, planned)
        planner, base = outcome.pop("planner"), outcome.pop("base")
        finetunes = ranked_nodes(outcome["entries"], outcome["failures"])
    # the basis says how the ranking was made: a budgeted one never passes for a full one (results.current);
    # both record the seed replicates they trained and ranked the means of
    outcome["basis"] = ranking_basis(planner, finetunes, outcome["budget"]["strategy"], outcome["entries"],
                                     outcome["failures"], replicates=replicate_keys(planner.replicates(base)),
                                     noise_ceiling=outcome.get("noise_ceiling"))
    ranking_id = store.add_ranking(experiment_id, outcome["entries"], outcome["failures"], source="measured",
                                   basis=outcome["basis"])
    if outcome["budget"]["strategy"] != "full":  # kept apart too: the report's budget table after a full run
        store.add_ranking(experiment_id, outcome["entries"], outcome["failures"], source=outcome["budget"]["strategy"],
                          basis=outcome["basis"])
    baseline = model_metrics(store, base.key, config)
    return code, {"ranking_id": ranking_id, **outcome, "ranking_model": config.model.display,
                  "baseline": {"node": base.key, "metrics": baseline},
                  "baselines": baselines(config, store, planner)}


def _run_full(config, store, experiment_id: int, args, planned) -> tuple[int, dict]:
    """Every fine-tune to the end of its schedule (a run paused by halving continues from its last segment)."""
    from orchestrator.planning.earlier import adopt_earlier
    from orchestrator.planning.plan import plan_rank
    from orchestrator.results.budget import budget_figures
    from orchestrator.results.curves import stored_fractions
    from orchestrator.results.ranking import rank
    from orchestrator.results.stored import replicate_candidates
    from orchestrator.running.scheduler import execute, summarize
    planner, plan, base, singles = planned or plan_rank(config)
    adopt_earlier(store, config, plan)     # an old store's paused runs under their current keys, found below
    paused = {key: [f for f in fs if f not in planner.fractions]
              for key, fs in stored_fractions(store, experiment_id, singles).items()}
    if any(paused.values()):
        planner, plan, base, singles = plan_rank(config, paused=paused)
    report = execute(config, store, plan, experiment_id, retry_failed=args.retry_failed, rerun=args.rerun,
                     display=not args.quiet)
    if not args.quiet:
        summarize(report, plan, label="rank")
    benchmarks = [b.benchmark for b in config.benchmarks]
    candidates = replicate_candidates(store, config, planner, base, singles)
    entries, failures = rank(candidates, benchmarks)
    entries = [dict(e, fraction_reached=1.0) for e in entries]
    sched = config.schedule("finetune")
    replicates = config.replicates
    figures = budget_figures("full", {ds.name: sched.iters for ds in config.train}, sched.iters, sched.batch_size,
                             replicates)
    return report.exit_code, {"entries": entries, "failures": failures, "budget": figures, "base": base,
                              "planner": planner, "replicates": replicates,
                              "noise_ceiling": ranking_noise_ceiling(entries, replicates)}


def ranking_noise_ceiling(entries: list[dict], replicates: int, top: int = 3) -> dict | None:
    """`stats.noise_ceiling` of a ranking's entries (each ranked dataset's replicate means); None below 2."""
    from orchestrator.stats import noise_ceiling
    if replicates < 2:
        return None
    return noise_ceiling({e["dataset"]: [r["mean"] for r in e.get("replicates", [])] for e in entries}, top=top)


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
    partial = any(e.get("fraction_reached", 1.0) < 1 for e in outcome["entries"])
    spent = outcome.get("budget")
    for e in outcome["entries"]:
        reached = f"  (stopped at {e['fraction_reached']:.0%})" if e.get("fraction_reached", 1.0) < 1 else ""
        spread = (f"  (replicates {e['spread'][0]:.2f}..{e['spread'][1]:.2f})" if e.get("spread") else "")
        print(f"{e['rank']:>4}  {e['dataset']:<24}" + "".join(f"{e['metrics'][b]:9.2f}" for b in benchmarks) +
              f"{e['mean']:9.2f}{reached}{spread}", file=stream)
    for f in outcome["failures"]:
        print(f"{'x':>4}  {f['dataset']:<24}  not ranked: {f['reason']}", file=stream)
    if outcome.get("replicates", 1) > 1:
        print(f"means over {outcome['replicates']} seed replicates per dataset", file=stream)
        if not spent or spent["strategy"] == "full":   # a budgeted run's means are not all at the full schedule
            print(noise_ceiling_line(outcome.get("noise_ceiling")), file=stream)
    if spent and (partial or spent["strategy"] != "full"):
        times = f" x {spent['replicates']} replicates" if spent.get("replicates") else ""
        print(f"budget {spent['strategy']}: {spent['iterations_spent']:,} of {spent['iterations_full']:,} "
              f"iterations x batch{times} ({spent['fraction']:.0%})", file=stream)
    fid = outcome.get("fidelity")
    if fid:
        tau = "-" if fid["kendall_tau"] is None else f"{fid['kendall_tau']:.2f}"
        print(f"against the full ranking: Kendall's tau {tau}, top-{fid['top_k']} "
              f"{'identical' if fid['top_k_identical'] else 'different'} ({fid['top_k_overlap']} in common)",
              file=stream)


def noise_ceiling_line(ceiling: dict | None) -> str:
    """One line for `stats.noise_ceiling`: what two full rankings with other seeds agree on."""
    if not ceiling:
        return "noise ceiling: not measured (needs 2 ranked datasets with every replicate done)"
    splits = ("replicate 0 against 1" if ceiling["replicates"] == 2 else
              f"mean over {ceiling['splits']} {'' if ceiling['split_rule'] == 'all' else 'random '}splits into "
              f"halves of {ceiling['half']}")
    lo, hi = ceiling["kendall_tau_range"]
    spread = f" [{lo:.2f}, {hi:.2f}]" if ceiling["splits"] > 1 else ""
    return (f"noise ceiling (rankings of disjoint replicate halves, {splits}): Kendall's tau "
            f"{ceiling['kendall_tau']:.2f}{spread}, top-{ceiling['top_k']} agreement {ceiling['top_k_agreement']:.2f}")


def require_roots(config) -> None:
    """Refuse (exit 2) when dataset roots are missing: several each on its own line with its key and line, then
    the two ways on (edit the roots; or continue with the demo's configuration when a demo was run); a single
    one as its one-line error."""
    from orchestrator.results.dryrun import missing_roots, shown_path
    missing = missing_roots(config)
    if len(missing) < 2:
        config.check_roots()        # one missing root: its one line, with its key and line
        return
    from orchestrator.config import DEMO_CONFIG, ConfigError
    where = "\n".join(f"  {m['key']}" + (f" (line {m['line']})" if m["line"] else "") + f": {m['root']}"
                      for m in missing)
    demo = config.results_dir / DEMO_CONFIG
    if config.path is not None and config.path.name != DEMO_CONFIG and demo.is_file():
        other = f"continue the demo with `--config {shown_path(demo)}` (e.g. `orchestrate --config {shown_path(demo)} rank`)"
    else:
        other = "try the whole experiment on built-in stand-ins first: `orchestrate demo`"
    raise ConfigError(f"{len(missing)} dataset roots do not exist:\n{where}\nTwo ways on: edit these roots in "
                      f"{config.path} (the folders the official archives extract into; `orchestrate datasets check "
                      f"NAME` verifies one), or {other}. `--dry-run` shows the plan without the data.",
                      source=str(config.path))


def run(args) -> int:
    from orchestrator.cli._locate import load_config
    from orchestrator.planning.plan import plan_rank
    from orchestrator.running.session import open_store, register_experiment
    config = load_config(args)
    if args.budget != "full":
        if args.eta <= 1 or args.keep < 1 or (args.slots or 1) < 1:
            from orchestrator.config import ConfigError
            raise ConfigError(f"--budget {args.budget} needs --eta > 1, --keep >= 1 and --slots >= 1 "
                              f"(got --eta {args.eta}, --keep {args.keep}, --slots {args.slots})")
        from orchestrator.results.budget import live_strategy
        live_strategy(args.budget, config, eta=args.eta, keep=args.keep)      # a bad strategy: exit 2 now
    if args.dry_run:
        from orchestrator.cli import _dryrun
        return _dryrun.run(args, config, "rank")
    require_roots(config)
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
