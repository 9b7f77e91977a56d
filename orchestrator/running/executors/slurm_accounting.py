"""Asking Slurm what became of jobs: states from squeue and sacct in one query for every job (cached per poll),
when a job Slurm no longer knows counts as lost, and the job ids and logs a run folder keeps (`status`,
`cancel`, re-attachment)."""
from __future__ import annotations

import re
import shutil
import subprocess
import time
from pathlib import Path
from typing import Iterable

JOB_ID_FILE = "slurm_job_id"          # newest Slurm job id of the node (re-attach, status, cancel)
CANCEL_FILE = "cancel_requested"      # left by `orchestrate cancel`: do not resubmit, stop the orchestrator
FINISHED_OK = {"COMPLETED"}
REQUEUE_STATES = {"PREEMPTED", "TIMEOUT", "CANCELLED", "NODE_FAIL", "BOOT_FAIL", "DEADLINE"}
RUNNING_STATES = {"RUNNING", "COMPLETING", "STAGE_OUT", "SUSPENDED", "SIGNALING"}
PENDING_STATES = {"PENDING", "REQUEUED", "REQUEUE_HOLD", "REQUEUE_FED", "RESIZING", "CONFIGURING", "STOPPED",
                  "RESV_DEL_HOLD"}
LOST_AFTER_S = 600.0                  # a job neither squeue nor sacct has ever known for this long is lost
VANISHED_AFTER_POLLS = 5              # a job Slurm knew that then neither squeue nor sacct knows: lost after
VANISHED_MIN_S = 30.0                 # this many polls, and at least this many seconds (accounting hiccups)


def vanished(seen: bool, submitted: float, unknown_since: float | None, now: float, poll_s: float) -> bool:
    """Whether a job Slurm does not know (any more) counts as lost: one it has reported before after a few
    polls without a trace, one it never reported only after LOST_AFTER_S (accounting may lag behind sbatch)."""
    if unknown_since is None:
        return False
    if seen:
        return now - unknown_since >= max(VANISHED_AFTER_POLLS * poll_s, VANISHED_MIN_S)
    return now - submitted > LOST_AFTER_S


def slurm_available() -> bool:
    return shutil.which("sbatch") is not None


def is_slurm_job_id(job_id: str | None) -> bool:
    """Slurm ids are numbers (arrays: 12_3); the local executor's are `local:HOST:PID`."""
    return bool(job_id) and re.fullmatch(r"\d+(_\d+)?", str(job_id)) is not None


def read_job_id(run_dir: Path) -> str | None:
    """The newest Slurm job id written into a run folder, or None."""
    try:
        text = (Path(run_dir) / JOB_ID_FILE).read_text().strip()
    except OSError:
        return None
    return text if is_slurm_job_id(text) else None


def newest_job_id(run_dir: Path | None, stored: str | None) -> str | None:
    """The job to look at for a node: the run folder's newest id (resubmissions) before the store's."""
    found = read_job_id(run_dir) if run_dir else None
    return found or (stored if is_slurm_job_id(stored) else None)


def _run(cmd: list[str]) -> str:
    try:
        return subprocess.run(cmd, capture_output=True, text=True, timeout=60).stdout
    except (OSError, subprocess.TimeoutExpired):
        return ""


def query_states(job_ids: Iterable[str]) -> dict[str, str]:
    """{job id: Slurm state} in two commands for any number of jobs: squeue (it knows pending jobs that sacct
    may not have recorded yet), then sacct for the rest. Unknown ids are absent."""
    ids = sorted({str(j) for j in job_ids if is_slurm_job_id(j)})
    states: dict[str, str] = {}
    for i in range(0, len(ids), 200):
        chunk = ids[i:i + 200]
        for line in _run(["squeue", "-h", "-o", "%i|%T", "-j", ",".join(chunk)]).splitlines():
            jid, _, state = line.partition("|")
            if jid.strip() in chunk and state:
                states[jid.strip()] = state.strip().upper()
        rest = [j for j in chunk if j not in states]
        if rest:
            for line in _run(["sacct", "-n", "-X", "-P", "-j", ",".join(rest), "-o", "JobID,State"]).splitlines():
                jid, _, state = line.partition("|")
                if jid.strip() in rest and state:
                    states[jid.strip()] = state.split()[0].upper()
    return states


def sacct_state(job_id: str) -> str:
    """One job's state (UNKNOWN when Slurm does not know it)."""
    return query_states([job_id]).get(str(job_id), "UNKNOWN")


class StateCache:
    """Job states shared by all jobs of an executor, refreshed by one query at most every `interval` seconds,
    so polling many jobs costs slurmctld two commands per interval, not two per job per poll."""

    def __init__(self, interval: float = 2.0):
        self.interval = interval
        self.watched: set[str] = set()
        self.states: dict[str, str] = {}
        self.stamp = 0.0

    def watch(self, job_id: str) -> None:
        self.watched.add(str(job_id))
        self.stamp = 0.0  # a new job: the next question refreshes

    def forget(self, job_id: str) -> None:
        self.watched.discard(str(job_id))

    def state(self, job_id: str) -> str:
        job_id = str(job_id)
        if job_id not in self.watched:
            self.watch(job_id)
        if time.monotonic() - self.stamp >= self.interval:
            self.states = query_states(self.watched)
            self.stamp = time.monotonic()
        return self.states.get(job_id, "UNKNOWN")


def slurm_logs(folder: Path, job_id: str) -> list[Path]:
    """The Slurm output files of a job (submitit writes FOLDER/JOBID/JOBID_TASK_log.{out,err})."""
    d = Path(folder) / str(job_id)
    return sorted(d.glob(f"{job_id}_*_log.err")) + sorted(d.glob(f"{job_id}_*_log.out"))


def slurm_log_tail(folder: Path, job_id: str, lines: int = 30) -> str:
    """The last lines of a job's Slurm logs (errors first: they say why it failed)."""
    parts = []
    for path in slurm_logs(folder, job_id):
        try:
            text = path.read_text(errors="replace").strip()
        except OSError:
            continue
        if text:
            parts.append(f"[{path.name}]\n" + "\n".join(text.splitlines()[-lines:]))
    return "\n".join(parts)


def node_slurm_states(nodes: Iterable[tuple[str, str | None, str | None]]) -> dict[str, dict]:
    """For `status`: {node key: {"job_id", "state"}} of nodes given as (key, stored job id, run folder), with
    the newest job id of each run folder and its Slurm state, in one query. Nodes without a Slurm job are absent."""
    ids: dict[str, str] = {}
    for key, stored, run_dir in nodes:
        jid = newest_job_id(Path(run_dir) if run_dir else None, stored)
        if jid:
            ids[key] = jid
    if not ids or shutil.which("squeue") is None:
        return {k: {"job_id": j, "state": None} for k, j in ids.items()}
    states = query_states(ids.values())
    return {k: {"job_id": j, "state": states.get(j)} for k, j in ids.items()}
