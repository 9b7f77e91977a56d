"""Executors never lose a job silently: a SIGKILLed fork server or job is detected, the node is marked with what
happened and retried from its last checkpoint up to `executor.max_attempts`; a store that stays locked ends
the orchestrator with exit status 1 and a clear message; a vanished Slurm job counts as lost after a few polls."""
from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from orchestrator.running.executors.slurm import LOST_AFTER_S, vanished
from processes import children, cwd
from orchestrator.store import DONE, FAILED, INTERRUPTED, Store
from orchestrator_data import tiny_experiment

REPO = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
pytestmark = pytest.mark.timeout(400)


def _wait(what, condition, proc, timeout=180.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        found = condition()
        if found:
            return found
        assert proc.poll() is None, f"the orchestrator ended ({proc.returncode}) before {what}"
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def _fork_server_and_job(orchestrator: int, run_dir: Path):
    """(fork server pid, pid of the job running in run_dir) below the orchestrator, or None."""
    for server in children(orchestrator):
        jobs = [p for p in children(server) if cwd(p) == str(run_dir)]
        if jobs:
            return server, jobs[0]
    return None


def _iters(run_dir: Path) -> list[int]:
    return [json.loads(line)["iter"] for line in (run_dir / "log.jsonl").read_text().splitlines() if line.strip()]


def _start_rank(tmp_path: Path, max_attempts: int, extra: dict | None = None):
    """`rank` on a tiny experiment with a long pretraining, as its own process: (store, process, pretrain node,
    its run folder) once the pretrain node is in the store."""
    cfg = tiny_experiment(tmp_path, train=("alpha",), benchmarks=(("bench1", "eth3d"),), iters=300,
                          checkpoint_every=10, slots=1,
                          extra={"executor.max_attempts": max_attempts, **(extra or {})})
    store = Store(f"sqlite:///{tmp_path / 'results' / 'experiments.db'}")
    proc = subprocess.Popen([sys.executable, "-m", "orchestrator", "--config", str(cfg), "rank", "--quiet"],
                            env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=REPO)
    pretrain = _wait("the pretrain node", lambda: [n for n in store.nodes() if n.kind == "pretrain"], proc)[0]
    return store, proc, pretrain, (tmp_path / "results" / "runs" / pretrain.key).resolve()


@pytest.mark.slow
def test_killed_fork_server_and_killed_job_are_retried_from_their_checkpoint(tmp_path):
    store, proc, pretrain, run_dir = _start_rank(tmp_path, 3)
    try:
        _wait("a checkpoint", lambda: (run_dir / "last.pt").exists(), proc)
        server, job = _fork_server_and_job(proc.pid, run_dir)
        os.kill(server, signal.SIGKILL)                       # the fork server dies; its job with it
        _wait("the retried job", lambda: (lambda f: f and f[1] != job and f)(_fork_server_and_job(proc.pid, run_dir)),
              proc)
        seen = len(_iters(run_dir))
        _wait("training progress after the retry", lambda: len(_iters(run_dir)) > seen + 15, proc)
        _, job = _fork_server_and_job(proc.pid, run_dir)
        os.kill(job, signal.SIGKILL)                          # the job itself, killed from outside
        _, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err.decode()[-3000:]
    node = store.node(pretrain.key)
    assert node.state == DONE and node.attempts == 3
    lost = [a for a in store.attempts(pretrain.key) if a.state == INTERRUPTED]
    assert len(lost) == 2 and all(a.error.startswith("lost: ") for a in lost)
    assert "fork server died" in lost[0].error and "SIGKILL" in lost[1].error
    starts = [json.loads(line) for line in (run_dir / "attempts.jsonl").read_text().splitlines()]
    assert len(starts) == 3 and all("last.pt" in s["checkpoints"] for s in starts[1:])   # retries found it
    assert _iters(run_dir) == list(range(1, 301))   # each step once: the log was cut back to the checkpoint ...
    first = json.loads((run_dir / "log.jsonl").read_text().splitlines()[0])
    assert first["time"] < starts[1]["time"]         # ... not restarted: the first attempt's steps are still there


@pytest.mark.slow
def test_a_job_lost_more_often_than_allowed_fails_with_what_happened(tmp_path):
    store, proc, pretrain, run_dir = _start_rank(tmp_path, 1)
    try:
        found = _wait("the job", lambda: _fork_server_and_job(proc.pid, run_dir), proc)
        os.kill(found[1], signal.SIGKILL)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, err.decode()[-3000:]
    node = store.node(pretrain.key)
    assert node.state == FAILED and node.error.startswith("lost: ") and "SIGKILL" in node.error
    assert "gave up after 1 attempts" in node.error and "executor.max_attempts" in node.error


@pytest.mark.slow
def test_a_stalled_orchestrator_that_wakes_leaves_the_reattached_job_alone(tmp_path):
    """An orchestrator stopped past its lease (SIGSTOP: a frozen VM, a long GC pause) loses its node to a second
    one, which re-attaches to the running job; when the first wakes it must not cancel that job, and the node's
    attempts stay at 1 (a change of owner is not a failed job)."""
    store, a, pretrain, run_dir = _start_rank(tmp_path, 3, extra={"executor.lease_seconds": 2,
                                                                  "executor.heartbeat_seconds": 0.3})
    b = None
    try:
        _, job = _wait("the job", lambda: _fork_server_and_job(a.pid, run_dir), a, timeout=120)
        _wait("some training", lambda: (run_dir / "log.jsonl").exists() and len(_iters(run_dir)) > 5, a)
        os.kill(a.pid, signal.SIGSTOP)
        owner = store.node(pretrain.key).lease_owner
        cfg = next(tmp_path.glob("*.yaml"))
        b = subprocess.Popen([sys.executable, "-m", "orchestrator", "--config", str(cfg), "rank", "--quiet"],
                             env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=REPO)
        _wait("the second orchestrator's claim", lambda: store.node(pretrain.key).lease_owner != owner, b)
        time.sleep(1.0)                                      # it re-attaches right after its claim
        os.kill(a.pid, signal.SIGCONT)
        _wait("the first orchestrator's heartbeat", lambda: len(_iters(run_dir)) > 0 and time.sleep(2) is None, a)
        assert Path(f"/proc/{job}").exists() or store.node(pretrain.key).state == DONE, "the re-attached job died"
        _, err_b = b.communicate(timeout=300)
        _, err_a = a.communicate(timeout=300)
    finally:
        for p in (a, b):
            if p is not None and p.poll() is None:
                os.kill(p.pid, signal.SIGCONT)
                p.kill()
    assert (a.returncode, b.returncode) == (0, 0), (err_a.decode()[-2000:], err_b.decode()[-2000:])
    node = store.node(pretrain.key)
    assert node.state == DONE and node.attempts == 1
    assert len((run_dir / "attempts.jsonl").read_text().splitlines()) == 1   # one job ever started
    assert _iters(run_dir) == list(range(1, 301))


@pytest.mark.slow
def test_a_store_that_stays_locked_ends_the_orchestrator_with_exit_1(tmp_path):
    store, proc, pretrain, run_dir = _start_rank(tmp_path, 3, extra={"store": {"retry_seconds": 2}})
    con = None
    try:
        found = _wait("the job", lambda: _fork_server_and_job(proc.pid, run_dir), proc)
        con = sqlite3.connect(tmp_path / "results" / "experiments.db", timeout=30)
        con.execute("BEGIN EXCLUSIVE")        # another program holds the file for good: no heartbeat gets through
        _, err = proc.communicate(timeout=120)
    finally:
        if con is not None:
            con.rollback()
            con.close()
        if proc.poll() is None:
            proc.kill()
    err = err.decode()
    assert proc.returncode == 1, err[-3000:]
    assert "unreachable for 2 s (database is locked)" in err and "Traceback" not in err
    time.sleep(0.5)
    assert not Path(f"/proc/{found[1]}").exists()        # its local job was stopped with it
    assert store.node(pretrain.key).state == "running"     # nothing written; the lease runs out for the next run


def test_a_slurm_job_that_vanished_is_lost_after_a_few_polls_a_new_one_only_after_long():
    submitted = 1000.0
    assert not vanished(True, submitted, None, 5000.0, 2.0)                 # Slurm knows it
    assert not vanished(True, submitted, 1100.0, 1100.0 + 29.0, 2.0)        # a short accounting hiccup
    assert vanished(True, submitted, 1100.0, 1100.0 + 30.0, 2.0)            # 30 s = max(5 polls, 30 s)
    assert not vanished(True, submitted, 1100.0, 1100.0 + 49.0, 10.0)       # slow polling: 5 polls = 50 s
    assert not vanished(False, submitted, 1000.0, submitted + LOST_AFTER_S - 1, 2.0)   # never seen yet
    assert vanished(False, submitted, 1000.0, submitted + LOST_AFTER_S + 1, 2.0)
