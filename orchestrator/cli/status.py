"""`orchestrate status`: a summary per kind of node, then every node in plan order with its state, progress,
duration and failure reason. Reads the store (and the run folders' training logs) only."""
from __future__ import annotations

import re
import sys
import time
from pathlib import Path

from orchestrator.cli.common import emit_json

KIND_ORDER = ("synth", "pretrain", "finetune", "mix", "segment", "evaluate")    # the order nodes are planned in
TRAINED = ("pretrain", "finetune", "mix", "segment")                 # nodes with a training log
STATES = ("pending", "running", "done", "failed", "interrupted", "stale")
FAILED = ("failed", "interrupted", "stale")
WIDTH = 100
EPILOG = """\
States: pending (not started), running, done, failed, interrupted (stopped; resumes on the next run), stale
(running, but its lease expired: the orchestrator that ran it is gone). The summary's ETA is the remaining work
at the measured speed (training iterations per second, seconds per evaluation), as if run one after another.

Examples:
  orchestrate status --kind mix
  orchestrate status --failed
  orchestrate status --watch 10
  orchestrate status --json
"""


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "status", help="every node: state, progress, duration, failures",
        description="Summarise the experiment's nodes per kind (done, running, failed, pending, ETA), then list "
                    "them in plan order: state, training progress from the run's log, duration, key and the "
                    "first line of a failure. Reads the store only.", epilog=EPILOG)
    p.add_argument("--kind", action="append", default=[], choices=KIND_ORDER,
                   help="only nodes of this kind (repeatable)")
    p.add_argument("--state", action="append", default=[], choices=STATES,
                   help="only nodes in this state (repeatable)")
    p.add_argument("--failed", action="store_true", help="only failed, interrupted and stale nodes")
    p.add_argument("--all", action="store_true",
                   help="the nodes the experiment's latest run linked, whatever configuration it ran (default: "
                        "the current configuration's plan)")
    p.add_argument("--watch", nargs="?", type=float, const=5.0, default=None, metavar="SECONDS",
                   help="refresh in place every SECONDS (5 when not given) until nothing runs or is pending")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.set_defaults(func=run)


def natural_key(text: str) -> list:
    """Sort key under which mix:2 comes before mix:10."""
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", text)]


def node_rows(store, experiment_id: int, results=None, keys=None) -> list[dict]:
    """Every node of the experiment (or the stored nodes of `keys`: a plan's) as a plain row, in plan order
    (kind, then name in natural order); run folders are read under `results` (default: the store's folder)."""
    from orchestrator.running.display import last_log_record
    from orchestrator.store.engine import results_folder_of, run_folder
    from orchestrator.store import RUNNING
    now = time.time()
    rows = []
    nodes = store.nodes(list(keys)) if keys is not None else store.nodes(experiment_id=experiment_id)
    results = results if results is not None else (results_folder_of(store.url) or Path("results"))
    folders = {n.key: run_folder(n.run_dir, results, n.key) for n in nodes}
    for n in nodes:
        progress = None
        iters = (n.spec.get("stop_at") or (n.spec.get("schedule") or {}).get("iters")) if n.kind in TRAINED else None
        if n.kind in TRAINED and n.run_dir and n.state != "done":
            rec = last_log_record(folders[n.key])
            if rec:
                progress = {"iter": rec.get("iter"), "iters": iters, "loss": rec.get("loss"),
                            "it_s": rec.get("it_s"), "eta_s": rec.get("eta_s")}
        seconds = n.seconds
        if n.state == RUNNING and n.started_at:
            seconds = now - n.started_at
        lease_ok = n.state != RUNNING or (n.lease_expires or 0) > now
        rows.append({"key": n.key, "name": n.name, "kind": n.kind, "state": n.state if lease_ok else "stale",
                     "attempts": n.attempts, "seconds": seconds, "host": n.host, "job_id": n.job_id,
                     "iters": iters, "progress": progress, "error": n.error, "code_commit": n.code_commit,
                     "code_dirty": n.code_dirty})
    # nodes run as Slurm jobs: newest job and its state
    from orchestrator.running.executors.slurm_accounting import node_slurm_states
    slurm = node_slurm_states((n.key, n.job_id, str(folders[n.key]) if n.run_dir else None) for n in nodes
                              if n.state != "done")
    for r in rows:
        r["slurm"] = slurm.get(r["key"])
    order = {kind: i for i, kind in enumerate(KIND_ORDER)}
    rows.sort(key=lambda r: (order.get(r["kind"], len(order)), natural_key(r["name"])))
    return rows


def summary(rows: list[dict]) -> list[dict]:
    """Per kind: done, running, failed (failed, stale), pending (pending, interrupted) and the ETA in seconds
    (None when nothing has been measured yet)."""
    trained = [r for r in rows if r["state"] == "done" and r["iters"] and r["seconds"]]
    speed_all = sum(r["iters"] for r in trained) / sum(r["seconds"] for r in trained) if trained else None
    out = []
    for kind in KIND_ORDER:
        mine = [r for r in rows if r["kind"] == kind]
        if not mine:
            continue
        count = {s: sum(r["state"] in group for r in mine)
                 for s, group in (("done", ("done",)), ("running", ("running",)), ("failed", ("failed", "stale")),
                                  ("pending", ("pending", "interrupted")))}
        out.append({"kind": kind, "nodes": len(mine), **count, "eta_s": _eta(mine, speed_all)})
    return out


def _eta(rows: list[dict], speed_all: float | None) -> float | None:
    """Remaining seconds of these nodes at the measured speed (0 when nothing is left)."""
    left = [r for r in rows if r["state"] in ("running", "pending", "interrupted")]
    if not left:
        return 0.0
    done = [r for r in rows if r["state"] == "done" and r["seconds"]]
    if rows[0]["iters"] is None:     # evaluations and synth: seconds per node
        per_node = sum(r["seconds"] for r in done) / len(done) if done else None
        if per_node is None:
            return None
        running = [r for r in left if r["state"] == "running"]
        return per_node * (len(left) - len(running)) + sum(max(0.0, per_node - (r["seconds"] or 0)) for r in running)
    measured = [r for r in done if r["iters"]]
    speed = sum(r["iters"] for r in measured) / sum(r["seconds"] for r in measured) if measured else speed_all
    total = 0.0
    for r in left:
        p = r["progress"] or {}
        rate = p.get("it_s") or speed
        if rate is None or not r["iters"]:
            return None
        total += max(0, r["iters"] - (p.get("iter") or 0)) / rate
    return total


def select(rows: list[dict], kinds, states, failed: bool) -> list[dict]:
    if kinds:
        rows = [r for r in rows if r["kind"] in kinds]
    if states:
        rows = [r for r in rows if r["state"] in states]
    if failed:
        rows = [r for r in rows if r["state"] in FAILED]
    return rows


def render(name: str, summ: list[dict], rows: list[dict], total: int) -> list[str]:
    """The text view: summary table, then one row per node, no line wider than WIDTH."""
    from orchestrator.running.display import format_seconds
    lines = [f"experiment {name}: {total} nodes",
             f"{'kind':<9}{'nodes':>6}{'done':>6}{'running':>8}{'failed':>7}{'pending':>8}  {'ETA':>8}"]
    for s in summ:
        eta = "-" if s["eta_s"] is None else ("" if s["eta_s"] == 0 else format_seconds(s["eta_s"]))
        lines.append(f"{s['kind']:<9}{s['nodes']:>6}{s['done']:>6}{s['running']:>8}{s['failed']:>7}"
                     f"{s['pending']:>8}  {eta:>8}")
    lines.append("")
    lines.append(f"{'node':<24} {'kind':<8} {'state':<11} {'progress':<15} {'time':>7}  {'key':<10} note")
    for r in rows:
        prog = ""
        p = r["progress"]
        if p and p.get("iter") is not None:
            prog = f"{p['iter']}/{p.get('iters') or '?'}"
            if isinstance(p.get("eta_s"), (int, float)) and r["state"] == "running":
                prog += f" {format_seconds(p['eta_s'])}"
        took = format_seconds(r["seconds"]) if r["seconds"] is not None else ""
        note = ((r["error"] or "").strip().splitlines() or [""])[0]
        if r.get("slurm"):
            note = f"slurm {r['slurm']['job_id']} {r['slurm']['state'] or '?'}" + (f" {note}" if note else "")
        state = r["state"] + (f" ({r['attempts']})" if r["attempts"] and r["attempts"] > 1 else "")
        node = r["name"] if len(r["name"]) <= 24 else r["name"][:23] + "…"
        line = f"{node:<24} {r['kind']:<8} {state:<11} {prog:<15} {took:>7}  {r['key'][:10]:<10} {note}"
        lines.append(line if len(line) <= WIDTH else line[:WIDTH - 1] + "…")
    if not rows:
        lines.append("(no node matches the filters)")
    return lines


def snapshot(located, args) -> tuple[dict, list[str]]:
    """(JSON object, text lines) of the experiment now."""
    store = located.open_store()
    try:
        exp = located.stored_experiment(store)
        current = None if getattr(args, "all", False) else located.current_plan(store, exp, "status")
        # the current configuration's plan, read by key (the experiment links the latest run's nodes, which may
        # be another configuration's); what the latest run linked beyond it is counted
        rows = node_rows(store, exp.id, located.results, keys=current)
        other = 0 if current is None else sum(n.key not in current for n in store.nodes(experiment_id=exp.id))
    finally:
        store.close()
    summ = summary(rows)
    shown = select(rows, args.kind, args.state, args.failed)
    counts: dict[str, int] = {}
    for r in shown:
        counts[r["state"]] = counts.get(r["state"], 0) + 1
    obj = {"experiment": exp.name, "store": located.store_display, "counts": counts, "summary": summ, "nodes": shown,
           "other_nodes": other}
    lines = render(exp.name, summ, shown, len(rows))
    if other:
        lines.append(f"({other} node(s) of another configuration's latest run of {exp.name!r} not shown; --all "
                     f"shows that run's nodes)")
    earlier = earlier_plan(located, exp.id)
    if earlier:
        obj["earlier_plan"] = earlier
        lines.append(earlier["note"])
    return obj, lines


def earlier_plan(located, experiment_id: int) -> dict | None:
    """The stored results of an earlier plan (`CurrentResults.earlier_summary`), when the configuration is at hand
    and its data can be read here; looked at once per command (`--watch` repeats the rest)."""
    if located.config is None:
        return None
    if not hasattr(located, "_earlier_plan"):
        from orchestrator.results.current import current_results
        from stereo.errors import StereoError
        store = located.open_store()
        try:
            located._earlier_plan = current_results(store, located.config, experiment_id).earlier_summary()
        except StereoError:
            located._earlier_plan = None
        finally:
            store.close()
    return located._earlier_plan


def run(args) -> int:
    from orchestrator.cli._locate import locate
    located = locate(args)
    if args.watch is None:
        obj, lines = snapshot(located, args)
        if args.json:
            emit_json(obj)
        else:
            print("\n".join(lines))
        return 0
    if args.json:
        from stereo.errors import StereoError
        raise StereoError("--watch refreshes a text view; use --json without --watch (one object per call)")
    tty = sys.stdout.isatty()
    try:
        while True:
            obj, lines = snapshot(located, args)
            stamp = time.strftime("%H:%M:%S")
            text = "\n".join(lines + [f"({stamp}, every {args.watch:g} s; Ctrl-C stops)"])
            sys.stdout.write(("\033[H\033[J" if tty else "") + text + "\n")
            sys.stdout.flush()
            if not any(s["running"] or s["pending"] for s in obj["summary"]):
                return 0
            time.sleep(max(0.2, args.watch))
    except KeyboardInterrupt:
        return 0
