"""`orchestrate status`: every node of the experiment with its state, progress, duration and failure reason."""
from __future__ import annotations

import time

from orchestrator.cli.common import emit_json


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "status", help="every node: state, progress, duration, failures",
        description="List the nodes of the experiment in the store (--results / --store): state (pending, running, "
                    "done, failed, interrupted), training progress from the run's log, duration, host, attempts "
                    "and the first line of a failure. Reads the store only.")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.add_argument("--failed", action="store_true", help="only failed and interrupted nodes")
    p.set_defaults(func=run)


def node_rows(store, experiment_id: int) -> list[dict]:
    from pathlib import Path
    from orchestrator.plan import KINDS
    from orchestrator.scheduler import last_log_record
    from orchestrator.store import RUNNING
    now = time.time()
    rows = []
    nodes = store.nodes(experiment_id=experiment_id)
    for n in nodes:
        progress = None
        if n.kind in ("pretrain", "finetune", "mix", "segment") and n.run_dir and n.state != "done":
            rec = last_log_record(Path(n.run_dir))
            iters = (n.spec.get("schedule") or {}).get("iters")
            if rec:
                progress = {"iter": rec.get("iter"), "iters": iters, "loss": rec.get("loss"),
                            "it_s": rec.get("it_s"), "eta_s": rec.get("eta_s")}
        seconds = n.seconds
        if n.state == RUNNING and n.started_at:
            seconds = now - n.started_at
        lease_ok = n.state != RUNNING or (n.lease_expires or 0) > now
        rows.append({"key": n.key, "name": n.name, "kind": n.kind, "state": n.state if lease_ok else "stale",
                     "attempts": n.attempts, "seconds": seconds, "host": n.host, "job_id": n.job_id,
                     "progress": progress, "error": n.error, "code_commit": n.code_commit, "code_dirty": n.code_dirty})
    from orchestrator.executors.slurm import node_slurm_states  # nodes run as Slurm jobs: newest job and its state
    slurm = node_slurm_states((n.key, n.job_id, n.run_dir) for n in nodes if n.state != "done")
    for r in rows:
        r["slurm"] = slurm.get(r["key"])
    order = {kind: i for i, kind in enumerate(KINDS)}
    rows.sort(key=lambda r: (order.get(r["kind"], len(order)), r["name"]))
    return rows


def run(args) -> int:
    from orchestrator.config import load_config_from_args
    from orchestrator.scheduler import format_seconds, open_store, stored_experiment
    config = load_config_from_args(args)
    store = open_store(config, create=False)
    try:
        exp = stored_experiment(store, config)
        rows = node_rows(store, exp.id)
    finally:
        store.close()
    if args.failed:
        rows = [r for r in rows if r["state"] in ("failed", "interrupted", "stale")]
    counts: dict[str, int] = {}
    for r in rows:
        counts[r["state"]] = counts.get(r["state"], 0) + 1
    if args.json:
        emit_json({"experiment": config.name, "store": config.store_display, "counts": counts, "nodes": rows})
        return 0
    print(f"{'node':<28} {'kind':<9} {'state':<12} {'progress':<22} {'time':>8}  {'key':<20} note")
    for r in rows:
        prog = ""
        p = r["progress"]
        if p and p.get("iter") is not None:
            prog = f"{p['iter']}/{p.get('iters') or '?'}"
            if isinstance(p.get("eta_s"), (int, float)) and r["state"] == "running":
                prog += f" ETA {format_seconds(p['eta_s'])}"
        took = format_seconds(r["seconds"]) if r["seconds"] is not None else ""
        note = ((r["error"] or "").strip().splitlines() or [""])[0][:100]
        if r.get("slurm"):
            note = f"slurm {r['slurm']['job_id']} {r['slurm']['state'] or '?'}" + (f"  {note}" if note else "")
        state = r["state"] + (f" ({r['attempts']})" if r["attempts"] and r["attempts"] > 1 else "")
        print(f"{r['name']:<28} {r['kind']:<9} {state:<12} {prog:<22} {took:>8}  {r['key']:<20} {note}")
    print("  ".join(f"{k}: {v}" for k, v in sorted(counts.items())) or "no nodes")
    return 0
