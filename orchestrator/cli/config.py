"""`orchestrate config show | check | schema`: the resolved configuration with every node's key, a full
validation that starts nothing, and the JSON Schema of experiments.yaml for editors."""
from __future__ import annotations

import sys
from pathlib import Path

import yaml

from orchestrator.cli.common import emit_json


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "config", help="print the resolved configuration with node keys, validate it, or write its JSON Schema",
        description="The configuration the global options name (--config, --results, --set ...), as the "
                    "commands see it.")
    actions = parser.add_subparsers(dest="config_action", metavar="ACTION", required=True)
    show = actions.add_parser(
        "show", help="the configuration after --set overrides, and the key of every node it plans",
        description="Print the configuration after --set overrides (YAML), then the nodes of `rank` (and of "
                    "the mixes, when the store holds a ranking) with their keys. Reads the dataset file lists "
                    "for the keys; starts nothing.")
    show.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    check = actions.add_parser(
        "check", help="validate the configuration, the datasets, the model and the protocol; start nothing",
        description="Everything `rank` and `mix` check before they start: the configuration's keys and types, "
                    "every dataset root and file list, the model and training options, the protocol. "
                    "Exit 0 when all is valid, 2 with the key or file at fault otherwise.")
    check.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    schema = actions.add_parser(
        "schema", help="write the JSON Schema of experiments.yaml (for editors: completion, typos flagged)",
        description="The JSON Schema (draft 2020-12) of an experiment configuration, made from the tables the "
                    "validator uses and the installed models, dataset formats and protocols. Editors with the "
                    "YAML language server (VS Code's YAML extension, ...) use it for a file whose first line is "
                    "`# yaml-language-server: $schema=PATH` (PATH relative to that file), as experiments.yaml "
                    "does. Needs no configuration.")
    schema.add_argument("--out", metavar="FILE", help="write it to FILE (default: stdout)")
    parser.set_defaults(func=run)


def run(args) -> int:
    return {"show": run_show, "check": run_check, "schema": run_schema}[args.config_action](args)


def run_schema(args) -> int:
    from orchestrator.config.schema import schema_text, write_schema
    from stereo.errors import StereoError
    if not args.out:
        sys.stdout.write(schema_text())
        return 0
    out = Path(args.out)
    try:
        written = write_schema(out)
    except OSError as exc:
        raise StereoError(f"cannot write the schema to {out}: {exc.strerror or exc}") from None
    print(f"{out}: {'written' if written else 'up to date'}", file=sys.stderr)
    return 0


def _configured(args):
    from orchestrator.cli._locate import locate
    from orchestrator.config import ConfigError
    located = locate(args)
    if located.config is None:
        raise ConfigError(f"no configuration found ({located.searched}); give --config FILE")
    return located


def planned_nodes(located) -> list[dict]:
    """Name, kind and key of every node of the current plan (`CurrentResults.planned`: every model's rank nodes,
    and the mixes of the ranking `mix` would use, when the store holds one); without a stored experiment, what
    `rank` plans for every model."""
    from orchestrator.planning.plan import model_planners
    from orchestrator.results.current import current_results
    from stereo.errors import StereoError
    config = located.config
    store = None
    try:
        store = located.open_store()
        exp = store.experiment(config.name)
    except StereoError:
        exp = None
    try:
        if exp is not None:
            nodes = current_results(store, config, exp.id).planned()
        else:
            planner, *others = model_planners(config)
            plan, _, _ = planner.rank_plan()
            for other in others:
                plan.extend(other.baseline_plan()[0])
            nodes = list(plan)
    finally:
        if store is not None:
            store.close()
    return [{"name": n.name, "kind": n.kind, "key": n.key} for n in nodes]


def _shown(raw) -> dict:
    """The configuration as data, a store password masked."""
    from orchestrator.secrets import mask_url
    data = dict(raw)
    store = data.get("store")
    if isinstance(store, str):
        data["store"] = mask_url(store)
    elif isinstance(store, dict) and isinstance(store.get("url"), str):
        data["store"] = {**store, "url": mask_url(store["url"])}
    return data


def run_show(args) -> int:
    from stereo.errors import StereoError
    located = _configured(args)
    config = located.config
    try:
        nodes, why = planned_nodes(located), None
    except StereoError as exc:      # the keys need the datasets' file lists
        nodes, why = [], str(exc)
    if args.json:
        emit_json({"config": _shown(config.raw), "path": str(config.path), "store": located.store_display,
                   "nodes": nodes, "keys_unavailable": why})
        return 0
    print(f"# {config.path} (store {located.store_display})")
    sys.stdout.write(yaml.safe_dump(_shown(config.raw), sort_keys=False, allow_unicode=True))
    if why:
        print(f"# node keys unavailable: {why}")
        return 0
    print("# nodes and their keys")
    width = max(len(n["name"]) for n in nodes)
    for n in nodes:
        print(f"#   {n['name']:<{width}}  {n['key']}")
    return 0


def run_check(args) -> int:
    from orchestrator.planning.plan import check_runnable
    located = _configured(args)
    config = located.config
    from orchestrator.cli.rank import require_roots
    require_roots(config)          # every missing root on its own line, with the ways on
    check_runnable(config)
    nodes = planned_nodes(located)
    outcome = {"config": str(config.path), "experiment": config.name, "ok": True,
               "datasets": len(config.all_datasets()), "nodes": len(nodes)}
    if args.json:
        emit_json(outcome)
    else:
        print(f"{config.path}: ok (experiment {config.name!r}, {outcome['datasets']} datasets, "
              f"{outcome['nodes']} nodes planned; nothing started)")
    return 0
