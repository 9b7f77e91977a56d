"""`orchestrate logs NODE`: a node's job log (and training log, result) from its run folder."""
from __future__ import annotations

import json
import sys
from pathlib import Path

from stereo.errors import StereoError


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "logs", help="show a node's logs",
        description="Print the job log of a node (its run folder's job.log), then the last training log line and "
                    "the stored error. NODE is a key (or a unique prefix) or a node name such as finetune:FSD "
                    "(see `orchestrate status`).")
    p.add_argument("node", metavar="NODE", help="node key, key prefix or name")
    p.add_argument("--tail", type=int, default=200, help="last N lines of the job log (0: all; default 200)")
    p.add_argument("--train", action="store_true", help="print the training log (log.jsonl) instead")
    p.set_defaults(func=run)


def find_node(store, experiment_id: int | None, pattern: str):
    matches = store.find_nodes(pattern)
    if experiment_id is not None and len(matches) > 1:
        mine = {n.key for n in store.nodes(experiment_id=experiment_id)}
        matches = [n for n in matches if n.key in mine] or matches
    if not matches:
        raise StereoError(f"no node {pattern!r} in the store (see `orchestrate status` for keys and names)")
    if len(matches) > 1:
        shown = ", ".join(f"{n.name} [{n.key}]" for n in matches[:8])
        raise StereoError(f"{pattern!r} names {len(matches)} nodes ({shown}); give more of the key")
    return matches[0]


def run(args) -> int:
    from orchestrator.cli._locate import locate
    located = locate(args)
    store = located.open_store()
    try:
        exp = store.experiment(located.experiment)
        node = find_node(store, exp.id if exp else None, args.node)
    finally:
        store.close()
    run_dir = Path(node.run_dir) if node.run_dir else located.results / "runs" / node.key
    print(f"# {node.name} [{node.key}] {node.state}, attempts {node.attempts}, run folder {run_dir}", file=sys.stderr)
    name = "log.jsonl" if args.train else "job.log"
    path = run_dir / name
    if path.is_file():
        lines = path.read_text(errors="replace").splitlines()
        if args.tail:
            lines = lines[-args.tail:]
        sys.stdout.write("".join(line + "\n" for line in lines))
    else:
        print(f"# no {name} in {run_dir} (the node has not run here)", file=sys.stderr)
    if node.error:
        print(f"# error:\n{node.error}", file=sys.stderr)
    if node.result and node.state == "done" and not args.train:
        outputs = {k: v for k, v in (node.result.get("outputs") or {}).items() if k != "evaluation"}
        if outputs:
            print(f"# outputs: {json.dumps(outputs)}", file=sys.stderr)
    return 0
