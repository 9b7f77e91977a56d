"""Chaos: `demo --quick` under a seeded schedule of SIGKILLs (the orchestrator, jobs, the fork server), restarted
until it is done, ends with the same export as an uninterrupted run, and every node has exactly one recorded
result (superseded late finishers aside); so does the budgeted ranking after it (`rank --budget halving`: the same
rungs, decisions and fractions). Then the data copied to a new root (new mtimes), the configuration's roots
pointed there: `rank` runs nothing and no key changes (content fingerprints)."""
from __future__ import annotations

import json
import os
import random
import re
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


def _cli(results: Path, *argv: str, config: Path | None = None) -> list[str]:
    """An orchestrate command line on the demo's results folder (its demo.yaml, or `config`)."""
    chosen = ["--config", str(config)] if config is not None else []
    return [sys.executable, "-m", "orchestrator", "--results", str(results), *chosen, *SETTINGS, *argv]


def _under_kills(argv: list[str], rng: random.Random, schedule: list[str]) -> tuple[list[str], str]:
    """Run `argv` while killing what `schedule` names at seeded moments (an orchestrator kill ends that run), and
    restart it until it exits 0; (the kills made, the finishing run's stdout)."""
    kills: list[str] = []
    restarts = 0
    while True:
        proc = subprocess.Popen(argv, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=REPO)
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
            out, err = proc.communicate(timeout=900)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        if proc.returncode == 0:
            return kills, out.decode()
        assert proc.returncode in (0, -signal.SIGKILL), err.decode()[-3000:]
        restarts += 1
        assert restarts < 40, f"{argv[4:]} never finished"


def _one_result_per_node(results: Path) -> list:
    """Every node of the store is done with exactly one non-superseded result, its own; the nodes."""
    store = Store(f"sqlite:///{results / 'experiments.db'}")
    try:
        nodes = store.nodes()
        attempts = store.attempts()
    finally:
        store.close()
    assert nodes and all(n.state == DONE for n in nodes)
    recorded: dict[str, list] = {}
    for a in attempts:
        if a.state == DONE and not a.superseded:
            recorded.setdefault(a.node_key, []).append(a)
    for n in nodes:
        assert len(recorded.get(n.key, [])) == 1, n.name
        assert recorded[n.key][0].result == n.result and recorded[n.key][0].owner == n.lease_owner
    return nodes


def _halving(results: Path) -> list[str]:
    return _cli(results, "rank", "--budget", "halving", "--quiet", "--json")


def _ranking(stdout: str) -> dict:
    """A `rank --json` outcome without the snapshot's id (a restarted run may store its snapshot anew)."""
    outcome = json.loads(stdout)
    outcome.pop("ranking_id")
    return outcome


@pytest.mark.slow
def test_demo_under_random_kills_ends_like_an_uninterrupted_run(tmp_path):
    results = tmp_path / "results"
    reference = subprocess.run(_demo(results), env=ENV, capture_output=True, text=True, cwd=REPO, timeout=900)
    assert reference.returncode == 0, reference.stderr[-3000:]
    expected = _export(results)
    reference = subprocess.run(_halving(results), env=ENV, capture_output=True, text=True, cwd=REPO, timeout=900)
    assert reference.returncode == 0, reference.stderr[-3000:]
    expected_halving, expected_after = _ranking(reference.stdout), _export(results)
    assert expected_halving["budget"]["strategy"] == "halving" and expected_halving["rungs"]
    for path in [results / "runs", *results.glob("experiments.db*")]:   # same corpus and paths: same keys
        shutil.rmtree(path) if path.is_dir() else path.unlink()

    rng = random.Random(11)
    schedule = [rng.choice(["orchestrator", "job", "job", "forkserver"]) for _ in range(12)]
    kills, _ = _under_kills(_demo(results), rng, schedule)
    assert len(kills) >= 10 and "orchestrator" in kills and "forkserver" in kills and "job" in kills
    assert _export(results) == expected
    _one_result_per_node(results)

    # the budgeted ranking under kills too: its paused segments, rungs and decisions as uninterrupted
    schedule = ["orchestrator", "job", "forkserver", "job"]
    rng.shuffle(schedule)
    kills, out = _under_kills(_halving(results), rng, schedule)
    assert len(kills) >= 2 and {"orchestrator", "job"} & set(kills), kills
    assert _ranking(out) == expected_halving
    assert _export(results) == expected_after
    nodes = _one_result_per_node(results)

    # the data copied to a new root (new mtimes), the configuration pointed there: nothing is rekeyed or rerun
    data = (results / "demo-data").resolve()
    moved = tmp_path / "moved-data"
    subprocess.run(["cp", "-r", str(data), str(moved)], check=True)
    text = (results / "demo.yaml").read_text()
    assert str(data) in text
    config = results / "moved.yaml"
    config.write_text(text.replace(str(data), str(moved.resolve())))
    for argv in (["rank"], ["rank", "--budget", "halving"]):
        again = subprocess.run(_cli(results, *argv, config=config), env=ENV, capture_output=True, text=True,
                               cwd=REPO, timeout=900)
        assert again.returncode == 0, again.stderr[-3000:]
        ran = re.findall(r"\((\d+) run now\)", again.stderr)
        assert ran and set(ran) == {"0"}, again.stderr[-3000:]
    after = _one_result_per_node(results)
    assert {n.key: n.result for n in after} == {n.key: n.result for n in nodes}
    exported = _export(results)   # the same ranking (`rank` after a halving one stores no second copy of it)
    exported["ranking"].pop("id"), expected_after["ranking"].pop("id")
    assert exported == expected_after
