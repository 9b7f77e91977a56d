"""`--dry-run` of rank, mix and demo: the command's own plan, compared with the store, printed or as JSON
(`orchestrator.results.dryrun`). The store is opened only when it exists, and only read; nothing is rendered."""
from __future__ import annotations

from pathlib import Path

from orchestrator.cli.common import emit_json


def add_dry_run_argument(parser) -> None:
    parser.add_argument("--dry-run", action="store_true",
                        help="print what would run, what the store already holds, the checkpoints it needs and the "
                             "estimated time (from `orchestrate models bench` measurements), then stop: nothing is "
                             "started, stored or written; missing dataset roots are listed, not refused")


def open_existing(config) -> tuple[object | None, str | None]:
    """(the configuration's store for reading, None) — or (None, why) when it does not exist yet or its schema is
    at an older revision: opening would upgrade it, and a dry run writes nothing (any other command upgrades)."""
    from sqlalchemy import create_engine, inspect, text
    from sqlalchemy.exc import SQLAlchemyError
    from orchestrator.store import Store
    from orchestrator.store.versions import head
    url = config.store
    if url.startswith("sqlite:///") and not Path(url[len("sqlite:///"):]).exists():
        return None, None
    try:
        engine = create_engine(url)
        try:
            with engine.connect() as conn:
                revision = (conn.execute(text("SELECT version_num FROM alembic_version")).scalar()
                            if "alembic_version" in inspect(conn).get_table_names() else None)
        finally:
            engine.dispose()
    except SQLAlchemyError:
        revision = head()        # let Store say what is wrong with it, as the command itself would
    if revision != head():
        return None, (f"the store's schema is at revision {revision or 'from before Alembic'}, older than this "
                      f"program's {head()}: a dry run does not upgrade it, so nothing is counted as reused (any "
                      f"other command upgrades it in place, keeping every row)")
    return Store(url, create=False, retry_seconds=config.store_retry_seconds), None


def rank_plan(config, args):
    """The plan `rank` would run (a budget strategy plans its rungs too: an upper bound of what it trains)."""
    from orchestrator.planning.plan import plan_rank
    fractions = ()
    if getattr(args, "budget", "full") != "full":
        from orchestrator.results.budget import live_strategy
        fractions = live_strategy(args.budget, config, eta=args.eta, keep=args.keep).fractions(config.evaluation.at)
    return plan_rank(config, fractions, dry_run=True)


def mix_plan(config, args, store, up_to: int):
    """(plan, notes) of `mix --up-to K`: its mixes from the stored ranking, or, when `mix` would run `rank` first,
    the rank plan and mixes in the configured order (their keys depend on the ranking: placeholders)."""
    from orchestrator.planning.plan import Plan
    from orchestrator.results.current import current_results
    planned = rank_plan(config, args)
    rank_nodes = planned[1]
    notes, order, ranking_id, plan = [], None, None, Plan()
    experiment = store.experiment(config.name) if store is not None else None
    if experiment is not None:
        current = current_results(store, config, experiment.id, planned=planned)
        if current.ranking is not None and current.ranking.entries:
            order, ranking_id = [e["dataset"] for e in current.ranking.entries], current.ranking.id
        else:
            notes.append(f"mix runs `rank` first: {current.ranking_problem or 'the stored ranking ranks nothing'}")
    else:
        notes.append("mix runs `rank` first: no ranking is stored yet")
    if order is None:
        plan.extend(rank_nodes)
        order = [d.name for d in config.train]
        notes.append(f"the ranking decides which datasets MIX_1..MIX_{up_to} hold: their nodes are counted in the "
                     f"configured order (keys are placeholders until the ranking exists)")
    elif up_to > len(order):
        from stereo.errors import StereoError
        raise StereoError(f"--up-to {up_to} is larger than the number of ranked datasets ({len(order)})")
    from orchestrator.planning.plan import model_planners
    for p in model_planners(config):
        p.dry_run = True
        plan.extend(p.mix_plan(order, up_to, ranking_id)[0])
    return plan, notes


def run(args, config, command: str, *, up_to: int | None = None, notes=()) -> int:
    """Plan, compare with the store, print (or --json) and return 0. Errors of the configuration raise as the
    command itself would (exit 2)."""
    from orchestrator.results.dryrun import print_summary, summary
    store, why = open_existing(config)
    notes = [*notes, why] if why else list(notes)
    try:
        if command == "rank":
            plan, extra = rank_plan(config, args)[1], []
        else:
            plan, extra = mix_plan(config, args, store, up_to)
        out = summary(config, command, plan, store, retry_failed=getattr(args, "retry_failed", False),
                      rerun=getattr(args, "rerun", None) or (), notes=[*notes, *extra],
                      store_exists=store is not None or why is not None)
    finally:
        if store is not None:
            store.close()
    if getattr(args, "json", False):
        emit_json(out)
    else:
        print_summary(out)
    return 0
