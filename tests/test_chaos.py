"""Chaos: `demo --quick` under a seeded schedule of SIGKILLs (the orchestrator, jobs, the fork server), restarted
until it is done, ends with the same export as an uninterrupted run, and every node has exactly one recorded
result (superseded late finishers aside)."""
from __future__ import annotations

import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from processes import children, cmdline
from orchestrator.store import DONE, Store

REPO = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
# short leases: a killed orchestrator's nodes are taken over within seconds; kills must not exhaust the retries
SETTINGS = ["--set", "executor.lease_seconds=4", "--set", "executor.heartbeat_seconds=1",
            "--set", "executor.max_attempts=50"]
pytestmark = pytest.mark.timeout(1500)


def _demo(results: Path) -> list[str]:
    return [sys.executable, "-m", "orchestrator", "--results", str(results), *SETTINGS, "demo", "--quick",
            "--up-to", "1", "--no-report", "--quiet"]


def _export(results: Path) -> dict:
    out = subprocess.run([sys.executable, "-m", "orchestrator", "--results", str(results), "export", "--format",
                          "json"], env=ENV, capture_output=True, text=True, cwd=REPO, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout)


def _target(kind: str, orchestrator: int) -> int | None:
    """The pid to kill: the orchestrator, its fork server, or one job the fork server runs."""
    if kind == "orchestrator":
        return orchestrator
    servers = [p for p in children(orchestrator) if "orchestrator.running.executors.forkserver" in cmdline(p)]
    if kind == "forkserver":
        return servers[0] if servers else None
    jobs = [j for s in servers for j in children(s)]
    return jobs[0] if jobs else None


@pytest.mark.slow
def test_demo_under_random_kills_ends_like_an_uninterrupted_run(tmp_path):
    results = tmp_path / "results"
    reference = subprocess.run(_demo(results), env=ENV, capture_output=True, text=True, cwd=REPO, timeout=900)
    assert reference.returncode == 0, reference.stderr[-3000:]
    expected = _export(results)
    for path in [results / "runs", *results.glob("experiments.db*")]:   # same corpus and paths: same keys
        shutil.rmtree(path) if path.is_dir() else path.unlink()

    rng = random.Random(11)
    schedule = [rng.choice(["orchestrator", "job", "job", "forkserver"]) for _ in range(12)]
    kills: list[str] = []
    restarts = 0
    while True:
        proc = subprocess.Popen(_demo(results), env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                cwd=REPO)
        try:
            while len(kills) < len(schedule) and proc.poll() is None:
                deadline = time.monotonic() + rng.uniform(1.0, 5.0)
                while time.monotonic() < deadline and proc.poll() is None:
                    time.sleep(0.05)
                kind = schedule[len(kills)]
                pid = _target(kind, proc.pid) if proc.poll() is None else None
                if pid is None:
                    continue   # nothing of that kind right now (warming up, between jobs): later
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    continue
                kills.append(kind)
                if kind == "orchestrator":
                    break
            _, err = proc.communicate(timeout=900)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        if proc.returncode == 0:
            break
        assert proc.returncode in (0, -signal.SIGKILL), err.decode()[-3000:]
        restarts += 1
        assert restarts < 40, "the demo never finished"
    assert len(kills) >= 10 and "orchestrator" in kills and "forkserver" in kills and "job" in kills

    assert _export(results) == expected
    store = Store(f"sqlite:///{results / 'experiments.db'}")
    nodes = store.nodes()
    assert nodes and all(n.state == DONE for n in nodes)
    recorded: dict[str, list] = {}
    for a in store.attempts():
        if a.state == DONE and not a.superseded:
            recorded.setdefault(a.node_key, []).append(a)
    for n in nodes:
        assert len(recorded.get(n.key, [])) == 1, n.name
        assert recorded[n.key][0].result == n.result and recorded[n.key][0].owner == n.lease_owner
