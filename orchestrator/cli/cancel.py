"""`orchestrate cancel`: cancel the Slurm jobs of the store's running nodes (from any terminal or host).

Why a command: the orchestrator may run in a detached session, or have been killed while its jobs go on.
Each running node's run folder gets `cancel_requested` first (a running orchestrator then stops as on Ctrl-C
instead of resubmitting), then its newest Slurm job is cancelled and the node is marked interrupted: the next
`rank`/`mix` resumes it from its last checkpoint.
"""
from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

from orchestrator.cli.common import emit_json


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "cancel", help="cancel the Slurm jobs of the store's running nodes",
        description="Cancel (scancel) the Slurm job of every running node in the store (--results / --store), or "
                    "of the nodes named. A running orchestrator notices and stops as on Ctrl-C; the nodes are "
                    "marked interrupted and resume from their last checkpoint on the next run. Nodes run by the "
                    "local executor are listed as skipped (stop their orchestrator with Ctrl-C).")
    p.add_argument("nodes", nargs="*", metavar="NODE",
                   help="only these nodes: a key prefix, a node name (finetune:FSD) or a kind (default: all running)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.set_defaults(func=run)


def running_nodes(store, patterns: list[str]):
    from orchestrator.store import RUNNING
    if not patterns:
        return [n for n in store.nodes() if n.state == RUNNING]
    chosen: dict[str, object] = {}
    for pattern in patterns:
        for n in store.find_nodes(pattern):
            if n.state == RUNNING:
                chosen[n.key] = n
    return list(chosen.values())


def cancel_nodes(store, nodes, runs_dir: Path) -> tuple[list[dict], list[dict]]:
    """Mark, scancel and release `nodes`; returns (cancelled, skipped) as rows for the output."""
    from orchestrator.running.executors.slurm_accounting import CANCEL_FILE, newest_job_id
    from orchestrator.store import INTERRUPTED
    from orchestrator.store.engine import run_folder
    cancelled, skipped, ids = [], [], []
    for n in nodes:
        run_dir = run_folder(n.run_dir, runs_dir.parent, n.key)
        job_id = newest_job_id(run_dir, n.job_id)
        if job_id is None:
            skipped.append({"key": n.key, "name": n.name, "job_id": n.job_id,
                            "reason": "not a Slurm job" if n.job_id else "no job submitted yet"})
            continue
        if run_dir.is_dir():
            (run_dir / CANCEL_FILE).write_text(f"{time.time()}\n")
        ids.append(job_id)
        cancelled.append({"key": n.key, "name": n.name, "job_id": job_id, "owner": n.lease_owner})
    if ids:
        done = subprocess.run(["scancel", *ids], capture_output=True, text=True)
        if done.returncode != 0 and done.stderr.strip():
            print(f"scancel: {done.stderr.strip()}", file=sys.stderr)
    for row in cancelled:
        store.release(row["key"], row.pop("owner"), INTERRUPTED, error="cancelled by `orchestrate cancel`")
    return cancelled, skipped


def run(args) -> int:
    import shutil

    from orchestrator.running.session import open_store
    from stereo.errors import StereoError
    from orchestrator.cli._locate import load_config
    config = load_config(args)
    store = open_store(config, create=False)
    try:
        nodes = running_nodes(store, list(args.nodes))
        if any(n.job_id for n in nodes) and shutil.which("scancel") is None:
            raise StereoError("orchestrate cancel needs Slurm's scancel on PATH (run it on a Slurm login node)")
        cancelled, skipped = cancel_nodes(store, nodes, config.runs_dir)
    finally:
        store.close()
    if args.json:
        emit_json({"store": config.store_display, "cancelled": cancelled, "skipped": skipped})
        return 0
    for row in cancelled:
        print(f"cancelled {row['name']} (Slurm job {row['job_id']})")
    for row in skipped:
        print(f"skipped   {row['name']}: {row['reason']}")
    if not cancelled and not skipped:
        print("no running nodes in the store")
    return 0
