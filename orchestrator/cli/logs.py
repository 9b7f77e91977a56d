"""`orchestrate logs NODE`: a node's training log (iteration, loss, lr, it/s, ETA) from its run folder's
log.jsonl, the same for local and Slurm runs; --job for the job's own output (job.log); -f follows."""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from stereo.errors import StereoError

TRAIN_LOG = "log.jsonl"
EPILOG = """\
Examples:
  orchestrate logs finetune:FSD            # the last 20 training log lines of that fine-tune
  orchestrate logs mix:3 -f                # follow a running training until it ends (Ctrl-C stops)
  orchestrate logs eval:SF@kitti15 --job   # the job's output (evaluations have no training log)
"""


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "logs", help="a node's training log (iteration, loss, lr, it/s), or its job output",
        description="Print the tail of a node's training log (its run folder's log.jsonl: iteration, loss, "
                    "learning rate, iterations per second, ETA), or with --job the job's output (job.log); then "
                    "the stored error. NODE is a key, a unique key prefix or a node name such as finetune:FSD "
                    "(see `orchestrate status`). Nodes without a training log (evaluations) show their job "
                    "output.", epilog=EPILOG)
    p.add_argument("node", metavar="NODE", help="node key, key prefix or name")
    p.add_argument("--tail", type=int, default=20, metavar="N",
                   help="last N lines (default 20; 0: all); a cut log says so on stderr")
    p.add_argument("-f", "--follow", action="store_true",
                   help="keep printing new lines while the node runs")
    p.add_argument("--job", action="store_true", help="the job's output (job.log) instead of the training log")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout: the node and its log records")
    p.set_defaults(func=run)


def find_node(store, experiment_id: int | None, pattern: str, current: dict | None = None):
    """The node `pattern` names (a key prefix or a name). Of several, the current plan's (`current`: its keys),
    then the experiment's; the others are listed on stderr."""
    matches = store.find_nodes(pattern)
    if current is not None and len(matches) > 1 and sum(n.key in current for n in matches) == 1:
        chosen = next(n for n in matches if n.key in current)
        others = ", ".join(f"[{n.key}]" for n in matches if n is not chosen)
        print(f"# {pattern!r}: showing the current configuration's node [{chosen.key}]; also stored under this "
              f"name: {others} (give more of the key to see one)", file=sys.stderr)
        return chosen
    if experiment_id is not None and len(matches) > 1:   # else the experiment's (its latest run's) nodes
        mine = {n.key for n in store.nodes(experiment_id=experiment_id)}
        matches = [n for n in matches if n.key in mine] or matches
    if not matches:
        from orchestrator.secrets import mask_url
        raise StereoError(f"no node {pattern!r} in the store {mask_url(store.url)} (`orchestrate status` lists "
                          "the keys and names)")
    if len(matches) > 1:
        shown = ", ".join(f"{n.name} [{n.key}]" for n in matches[:8])
        raise StereoError(f"{pattern!r} names {len(matches)} nodes ({shown}); give more of the key")
    return matches[0]


HEADER = f"{'iter':>8} {'loss':>10} {'lr':>10} {'it/s':>7} {'ETA':>8}"


def format_record(line: str) -> str:
    """One log.jsonl line as a table row (the raw line when it is not a training record)."""
    from orchestrator.running.display import format_seconds
    try:
        rec = json.loads(line)
    except ValueError:
        return line
    if not isinstance(rec, dict) or "iter" not in rec:
        return line

    def num(key: str, fmt: str) -> str:
        v = rec.get(key)
        return format(v, fmt) if isinstance(v, (int, float)) else "-"
    eta = rec.get("eta_s")
    return (f"{rec['iter']:>8} {num('loss', '.4f'):>10} {num('lr', '.3e'):>10} {num('it_s', '.2f'):>7} "
            f"{format_seconds(eta) if isinstance(eta, (int, float)) else '-':>8}")


def run(args) -> int:
    from orchestrator.cli._locate import locate
    located = locate(args)
    store = located.open_store()
    try:
        exp = store.experiment(located.experiment)
        if exp is None and not store.find_nodes(args.node):
            located.stored_experiment(store)          # says what was looked for and which command makes it
        current = located.current_plan(store, exp, "logs") if len(store.find_nodes(args.node)) > 1 else None
        node = find_node(store, exp.id if exp else None, args.node, current)
    finally:
        store.close()
    from orchestrator.store.engine import run_folder
    run_dir = run_folder(node.run_dir, located.results, node.key)
    training = not args.job and (node.kind in ("pretrain", "finetune", "mix") or (run_dir / TRAIN_LOG).is_file())
    path = run_dir / (TRAIN_LOG if training else "job.log")
    print(f"# {node.name} [{node.key}] {node.state}, attempts {node.attempts}: {path}", file=sys.stderr)
    if args.json:
        lines = path.read_text(errors="replace").splitlines() if path.is_file() else []
        records = [json.loads(x) for x in lines if x.strip().startswith("{")] if training else lines
        from orchestrator.cli.common import emit_json
        emit_json({"node": node.key, "name": node.name, "state": node.state, "log": str(path),
                   "records" if training else "lines": records[-args.tail:] if args.tail else records,
                   "error": node.error})
        return 0
    show = format_record if training else (lambda line: line)
    if training:
        print(HEADER)
    offset = _print_tail(path, args.tail, show)
    if offset is None and not args.follow:
        what = "training log" if training else "job output"
        print(f"# no {what} yet at {path} (the node has not run here; `orchestrate status` shows its state)",
              file=sys.stderr)
    if args.follow:
        _follow(located, node.key, path, offset or 0, show)
    if node.error:
        print(f"# error:\n{node.error}", file=sys.stderr)
    return 0


def _print_tail(path: Path, tail: int, show) -> int | None:
    """Print the last `tail` lines (all with 0); return the byte offset read up to, None without a file."""
    try:
        data = path.read_bytes()
    except OSError:
        return None
    end = data.rfind(b"\n") + 1                  # a line still being written is printed when complete
    lines = data[:end].decode(errors="replace").splitlines()
    if tail and len(lines) > tail:               # say that it cut, and how to see everything
        print(f"# the last {tail} of {len(lines)} lines (--tail 0 shows all)", file=sys.stderr)
        sys.stderr.flush()
    for line in lines[-tail:] if tail else lines:
        print(show(line))
    sys.stdout.flush()
    return end


def _follow(located, key: str, path: Path, offset: int, show, poll: float = 1.0) -> None:
    """Print complete new lines as they arrive until the node is no longer pending or running."""
    last_check, finished = 0.0, False
    try:
        while True:
            try:
                with open(path, "rb") as fh:
                    fh.seek(offset)
                    chunk = fh.read()
            except OSError:
                chunk = b""
            end = chunk.rfind(b"\n") + 1
            for line in chunk[:end].decode(errors="replace").splitlines():
                print(show(line))
            sys.stdout.flush()
            offset += end
            if finished:
                return
            if time.monotonic() - last_check > 3 * poll:
                last_check = time.monotonic()
                store = located.open_store()
                try:
                    finished = store.states([key]).get(key) not in ("pending", "running")
                finally:
                    store.close()
                if finished:
                    continue            # one more read: the lines written just before the end
            time.sleep(poll)
    except KeyboardInterrupt:
        return
