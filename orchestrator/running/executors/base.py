"""The executor interface (the shape of submitit's): `Executor.submit(task) -> Job`; `Job.done()`, `.state()`,
`.result()`, `.cancel()`, `.job_id`; `Executor.attach(job_id, task)` re-attaches to a job an earlier
orchestrator submitted (its id is stored on the node).

A job runs `python -m orchestrator.running.jobs RUN_DIR`: it reads `RUN_DIR/task.json`, writes only into RUN_DIR and
ends by writing `RUN_DIR/result.json` atomically. The orchestrator reads that file and records it in the store.

One job, several segments (`orchestrator.planning.segments`): a job whose segment finished writes its
result.json, then `parked.json` ({pid, key}) and waits up to `HOLD_ENV` seconds (`executor.hold_seconds`) for
`handoff.json` in the same folder: {"run_dir": the next link's folder} (whose task.json `continues` it) goes on
training in the same process, {"stop": true} ends it. Whoever hands off first renames parked.json away (the
job does the same when its wait runs out), so a handoff and an expiry never both win. Correctness never
depends on it: a fresh job resumes the same segment exactly from its checkpoint.
"""
from __future__ import annotations

import json
import os
import sys
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any

TASK_FILE = "task.json"
RESULT_FILE = "result.json"
JOB_LOG = "job.log"
PARKED_FILE = "parked.json"      # a finished segment's job waits here for the next link (pid, key)
HANDOFF_FILE = "handoff.json"    # what it waits for: {"run_dir": next link's folder} or {"stop": true}
TAKEN_FILE = ".parked.taken"     # parked.json renamed by the one (executor or expiring job) that ends the wait
HOLD_ENV = "ORCHESTRATOR_HOLD"   # seconds a finished segment's job waits for its next link (unset or 0: none)
CHAIN_FIELDS = ("model", "init", "datasets", "synth", "schedule", "seed")


class JobState(str, Enum):
    PENDING = "pending"
    RUNNING = "running"
    DONE = "done"          # the job ended and wrote a result (which may report an error)
    FAILED = "failed"      # the job ended without a usable result (crash, kill, non-zero exit)
    CANCELLED = "cancelled"
    LOST = "lost"          # the job cannot be found any more (re-attach after a reboot)

    @property
    def terminal(self) -> bool:
        return self not in (JobState.PENDING, JobState.RUNNING)


@dataclass
class Task:
    """What one job must do: the node's key, kind, spec (with its dependencies' results under `inputs`), the
    run folder it owns, and the resources it wants."""

    key: str
    kind: str
    name: str
    spec: dict
    run_dir: Path
    gpus: int = 0
    env: dict = field(default_factory=dict)

    def write(self) -> Path:
        """Write `task.json` (atomically) into the run folder, which the job reads."""
        self.run_dir.mkdir(parents=True, exist_ok=True)
        for stale in (RESULT_FILE, PARKED_FILE, HANDOFF_FILE, TAKEN_FILE):  # a new attempt: the old outcome and
            (self.run_dir / stale).unlink(missing_ok=True)                   # any old wait no longer hold
        return write_json_atomic(self.run_dir / TASK_FILE, {"key": self.key, "kind": self.kind, "name": self.name,
                                                             "spec": self.spec})

    def command(self) -> list[str]:
        return [sys.executable, "-m", "orchestrator.running.jobs", str(self.run_dir)]


def write_json_atomic(path: Path, obj: Any) -> Path:
    """Write JSON to a temporary file beside `path`, fsync, then rename: readers see the old or the new file."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w") as fh:
        json.dump(obj, fh, indent=1, default=str)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    return path


def continues(spec: dict, previous_key: str, previous_spec: dict) -> bool:
    """Whether `spec` is the next link of the training whose segment `previous_key` ran `previous_spec`: it
    resumes that segment and trains the same model from the same start on the same data, schedule and seed."""
    if spec.get("resume") != previous_key or spec.get("kind") not in ("segment", "finetune", "mix"):
        return False
    if previous_spec.get("kind") != "segment" or any(spec.get(k) != previous_spec.get(k) for k in CHAIN_FIELDS):
        return False
    inputs, before = spec.get("inputs") or {}, previous_spec.get("inputs") or {}
    return all(inputs.get(k) == before.get(k) for k in [spec.get("init"), *(spec.get("synth") or {}).values()] if k)


def read_json(path: Path) -> dict | None:
    """A JSON file written with `write_json_atomic`, or None when it is not there (or not complete)."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


def read_result(run_dir: Path) -> dict | None:
    """The job's result.json, or None when it has not (completely) been written."""
    return read_json(Path(run_dir) / RESULT_FILE)


def log_tail(run_dir: Path, lines: int = 20) -> str:
    try:
        text = (Path(run_dir) / JOB_LOG).read_text(errors="replace")
    except OSError:
        return ""
    return "\n".join(text.splitlines()[-lines:])


class Job(ABC):
    """A submitted task. `state()` polls; `result()` waits for the end and returns the job's result dict
    ({"status": "ok", "outputs": {...}} or {"status": "error", "error": text})."""

    def __init__(self, task: Task, job_id: str):
        self.task = task
        self.job_id = job_id

    @abstractmethod
    def state(self) -> JobState:
        """The job's current state (cheap enough to call several times a second)."""

    @abstractmethod
    def cancel(self) -> None:
        """Stop the job (a training job keeps its last checkpoint)."""

    def done(self) -> bool:
        return self.state().terminal

    def result(self, timeout: float | None = None, poll: float = 0.1) -> dict:
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self.done():
            if deadline is not None and time.monotonic() > deadline:
                raise TimeoutError(f"job {self.job_id} ({self.task.name}) still running after {timeout} s")
            time.sleep(poll)
        found = read_result(self.task.run_dir)
        if found is not None:
            return found
        state = self.state()
        tail = log_tail(self.task.run_dir)
        return {"status": "error", "error": f"job {self.job_id} ended ({state.value}{self.exit_detail()}) without "
                                            f"writing a result" + (f"; last lines of its log:\n{tail}" if tail else "")}

    def exit_detail(self) -> str:
        """Extra words on how the job ended (exit status, signal); empty when unknown."""
        return ""


class Executor(ABC):
    """Runs tasks. `free_for(task)` says whether a task fits now (slots, GPUs); `submit` starts it."""

    name = "executor"

    @abstractmethod
    def free_for(self, task: Task) -> bool:
        """True when `task` can start now without exceeding the executor's resources."""

    @abstractmethod
    def submit(self, task: Task) -> Job:
        """Start `task` (its task.json is written first) and return its Job."""

    @abstractmethod
    def attach(self, job_id: str, task: Task) -> Job | None:
        """The job `job_id` (stored on the node by an earlier orchestrator), or None when it is gone."""

    def capacity(self) -> int:
        """How many tasks can run at once at most (for progress display and planning)."""
        return 1

    def close(self) -> None:
        """Release what the executor holds (nothing for most)."""
