"""The Slurm executor: one Slurm job per node, submitted through submitit (the `slurm` extra).

A job runs the same `orchestrator.running.jobs` entry point as a local subprocess, in the node's run folder, and writes
only there; the orchestrator process records the result in the store (compute nodes never touch the
database). A training with `gpus > 1` runs as one Slurm task per GPU with the torch.distributed variables set
from Slurm's (DDP across the job's tasks). A job that Slurm preempts, times out or that someone cancels from
outside is submitted again (at most `max_requeue` times) and resumes from the last checkpoint of its run folder:
the trainer always continues from there. The newest Slurm job id of a node is kept in `RUN_DIR/slurm_job_id`,
so an orchestrator started again while jobs run re-attaches to them instead of submitting twice.
`orchestrate cancel` leaves `RUN_DIR/cancel_requested` before cancelling: a running orchestrator then stops
like on Ctrl-C instead of resubmitting.
"""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import time
from pathlib import Path
from typing import Any, Iterable, Mapping

from orchestrator.running.executors.base import JOB_LOG, Executor, Job, JobState, Task, read_result, write_json_atomic
from stereo.errors import StereoError

#: Keys of the `executor.slurm` block, with what they mean (for validation and --help).
SLURM_OPTIONS = {
    "partition": "partition for trainings",
    "eval_partition": "partition for evaluations and other single-GPU nodes (default: partition)",
    "account": "account to charge",
    "qos": "quality of service",
    "gpus": "GPUs per node of a training job (DDP, one task per GPU); evaluations take eval_gpus",
    "eval_gpus": "GPUs per evaluation job (default 1 when gpus > 0, else 0)",
    "nodes": "nodes per training job",
    "cpus_per_gpu": "CPUs per GPU (per task; default 4)",
    "cpus_per_task": "CPUs per task when the job has no GPU (default 1)",
    "mem": "memory per node, e.g. 64G",
    "time": "time limit per training job in minutes (or D-HH:MM:SS; default 24 h)",
    "eval_time": "time limit of evaluation jobs (default: time, else 4 h)",
    "constraint": "node features, e.g. a100",
    "sbatch": "extra #SBATCH lines, e.g. ['--exclusive', '--mail-type=FAIL']",
    "setup": "shell lines run before the job (module load ..., source venv/bin/activate)",
    "folder": "where submitit keeps job scripts and Slurm logs (default RESULTS/slurm)",
    "max_requeue": "how often a preempted, timed-out or cancelled job is submitted again (default 3)",
    "signal_delay_s": "seconds before the time limit at which Slurm signals the job to checkpoint (default 120)",
    "max_jobs": "most jobs this orchestrator keeps submitted at once (default 256)",
    "poll_s": "seconds between two queries of squeue/sacct (default 2; one query covers every job)",
}

TRAINING_KINDS = ("pretrain", "finetune", "mix", "segment")  # a segment: a training paused at an iteration
JOB_ID_FILE = "slurm_job_id"          # newest Slurm job id of the node (re-attach, status, cancel)
CANCEL_FILE = "cancel_requested"      # left by `orchestrate cancel`: do not resubmit, stop the orchestrator
TASK_ENV_FILE = "slurm_task_{rank}.json"  # what each Slurm task of a job saw (ranks, GPUs, host)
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


class CancelRequested(KeyboardInterrupt):
    """`orchestrate cancel` cancelled this orchestrator's jobs: stop as on Ctrl-C (nodes interrupted)."""


def _minutes(value, key: str) -> int:
    """A Slurm time limit as minutes: an int, or 'MM', 'HH:MM:SS', 'D-HH:MM:SS'."""
    if isinstance(value, bool):
        raise StereoError(f"executor.slurm.{key}: {value!r} is not a time limit (minutes or D-HH:MM:SS)")
    if isinstance(value, (int, float)) and value > 0:
        return max(1, int(round(value)))
    text = str(value).strip()
    if text.isdigit() and int(text) > 0:
        return int(text)
    m = re.fullmatch(r"(?:(\d+)-)?(?:(\d+):)?(\d+):(\d+)", text)
    if m:
        days, hours, mins, secs = (int(g) if g else 0 for g in m.groups())
        total = days * 1440 + hours * 60 + mins + (1 if secs else 0)
        if total > 0:
            return total
    raise StereoError(f"executor.slurm.{key}: {value!r} is not a time limit (minutes or D-HH:MM:SS)")


def check_options(options: Mapping[str, Any]) -> dict:
    """Validate the `executor.slurm` block: unknown keys and wrong types are configuration errors."""
    if not isinstance(options, Mapping):
        raise StereoError(f"executor.slurm: must be a mapping, got {options!r}")
    unknown = sorted(set(options) - set(SLURM_OPTIONS))
    if unknown:
        raise StereoError(f"executor.slurm: unknown key(s) {', '.join(unknown)}; known: {', '.join(SLURM_OPTIONS)}")
    out = dict(options)
    for key in ("gpus", "eval_gpus", "nodes", "cpus_per_gpu", "cpus_per_task", "max_requeue", "signal_delay_s",
                "max_jobs"):
        if key in out and (isinstance(out[key], bool) or not isinstance(out[key], int) or out[key] < 0):
            raise StereoError(f"executor.slurm.{key}: must be a non-negative integer, got {out[key]!r}")
    for key in ("nodes", "max_jobs", "cpus_per_gpu", "cpus_per_task"):
        if out.get(key) == 0:
            raise StereoError(f"executor.slurm.{key}: must be at least 1")
    for key in ("partition", "eval_partition", "account", "qos", "constraint", "folder"):
        if key in out and not isinstance(out[key], str):
            raise StereoError(f"executor.slurm.{key}: must be a string, got {out[key]!r}")
    if "mem" in out and not isinstance(out["mem"], (str, int)):
        raise StereoError(f"executor.slurm.mem: must be like 64G, got {out['mem']!r}")
    if "poll_s" in out and (isinstance(out["poll_s"], bool) or not isinstance(out["poll_s"], (int, float))
                            or out["poll_s"] <= 0):
        raise StereoError(f"executor.slurm.poll_s: must be a positive number, got {out['poll_s']!r}")
    for key in ("sbatch", "setup"):
        if key in out:
            if isinstance(out[key], str):
                out[key] = [out[key]]
            if not isinstance(out[key], list) or not all(isinstance(x, str) for x in out[key]):
                raise StereoError(f"executor.slurm.{key}: must be a list of strings")
    if "sbatch" in out:
        _sbatch_pairs(out["sbatch"])
    for key in ("time", "eval_time"):
        if key in out:
            out[key] = _minutes(out[key], key)
    return out


def _sbatch_pairs(lines: list[str]) -> dict:
    """['--exclusive', '--mail-type=FAIL', '#SBATCH --foo=1'] → submitit's additional parameters."""
    extra = {}
    for line in lines:
        text = line.strip()
        text = text[len("#SBATCH"):].strip() if text.startswith("#SBATCH") else text
        text = text.lstrip("-")
        key, sep, value = text.partition("=")
        if not sep and " " in key:  # '--mail-type FAIL'
            key, _, value = key.partition(" ")
        key, value = key.strip(), value.strip()
        if not key or " " in key:
            raise StereoError(f"executor.slurm.sbatch: cannot read {line!r} (write it as --name=value)")
        extra[key.replace("-", "_")] = value
    return extra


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


class NodeRunner:
    """What a Slurm job runs: the node's entry point in its run folder (submitit pickles this object).

    `checkpoint` makes the job requeueable on preemption or time-out: the trainer resumes from the run folder's
    last checkpoint, so a requeued job simply runs again."""

    def __init__(self, run_dir: str, distributed: bool):
        self.run_dir = run_dir
        self.distributed = distributed

    def __call__(self) -> int:
        import submitit

        env = submitit.JobEnvironment()
        if self.distributed and env.num_tasks > 1:
            submitit.helpers.TorchDistributedEnvironment().export(set_cuda_visible_devices=False, overwrite=True)
        self._record_environment(env)
        from orchestrator.running import jobs

        return jobs.main([self.run_dir])

    def _record_environment(self, env) -> None:
        """What this task got from Slurm (ranks, GPUs, host): the evidence when a DDP job misbehaves."""
        keys = ("RANK", "WORLD_SIZE", "LOCAL_RANK", "LOCAL_WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT",
                "CUDA_VISIBLE_DEVICES", "SLURM_JOB_ID", "SLURM_PROCID", "SLURM_NTASKS", "SLURM_JOB_GPUS",
                "SLURMD_NODENAME", "ORCHESTRATOR_THREADS")
        record = {k: os.environ.get(k) for k in keys}
        record.update(job_id=str(env.job_id), global_rank=env.global_rank, num_tasks=env.num_tasks,
                      hostname=env.hostname, time=time.time())
        write_json_atomic(Path(self.run_dir) / TASK_ENV_FILE.format(rank=env.global_rank), record)

    def checkpoint(self, *args, **kwargs):
        import submitit

        return submitit.helpers.DelayedSubmission(NodeRunner(self.run_dir, self.distributed))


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


class SlurmJob(Job):
    """A node running as a Slurm job. Re-submits itself after preemption, time-out or an outside cancel."""

    def __init__(self, task: Task, job_id: str, executor: "SlurmExecutor", requeues: int = 0,
                 final: JobState | None = None):
        super().__init__(task, str(job_id))
        self.executor = executor
        self.requeues = requeues
        self.submitted = time.time()
        self._cancelled = False
        self._final: JobState | None = None
        self.slurm_state = "PENDING" if final is None else "UNKNOWN"
        self.seen = False                      # Slurm has reported this job at least once
        self.unknown_since: float | None = None
        self.history = [self.job_id]
        if final is not None:
            self._final = final
        else:
            executor.cache.watch(self.job_id)

    def state(self) -> JobState:
        if self._final is not None:
            return self._final
        if self.executor.cancel_requested(self.task.run_dir):
            raise CancelRequested(f"`orchestrate cancel` cancelled {self.task.name} (Slurm job {self.job_id})")
        self.slurm_state = self.executor.cache.state(self.job_id)
        base = self.slurm_state.split("+")[0]
        if base == "UNKNOWN":
            self.unknown_since = self.unknown_since or time.time()
        else:
            self.seen, self.unknown_since = True, None
        if base in RUNNING_STATES:
            return JobState.RUNNING
        if base in PENDING_STATES:
            return JobState.PENDING
        if base == "UNKNOWN":
            if read_result(self.task.run_dir) is not None:
                return self._finish(JobState.DONE)
            if vanished(self.seen, self.submitted, self.unknown_since, time.time(), self.executor.cache.interval):
                return self._finish(JobState.LOST)
            return JobState.PENDING
        if base in FINISHED_OK or read_result(self.task.run_dir) is not None:
            return self._finish(JobState.DONE)
        if self._cancelled:
            return self._finish(JobState.CANCELLED)
        if base in REQUEUE_STATES and self.requeues < self.executor.max_requeue:
            return self._resubmit()
        return self._finish(JobState.FAILED)

    def _finish(self, state: JobState) -> JobState:
        self._final = state
        self.executor.cache.forget(self.job_id)
        self._copy_log()
        return state

    def _resubmit(self) -> JobState:
        self.requeues += 1
        note = (f"\n[orchestrator] Slurm job {self.job_id} ended {self.slurm_state}; submitting again "
                f"({self.requeues}/{self.executor.max_requeue}), resuming from the last checkpoint\n")
        self._copy_log()
        with open(self.task.run_dir / JOB_LOG, "a") as fh:
            fh.write(note)
        self.executor.cache.forget(self.job_id)
        try:
            job_id = self.executor._submit_job(self.task)
        except StereoError as exc:  # sbatch refuses now (partition gone ...): the node fails with why
            with open(self.task.run_dir / JOB_LOG, "a") as fh:
                fh.write(f"[orchestrator] {exc}\n")
            self._final = JobState.FAILED
            return self._final
        self.job_id = job_id
        self.history.append(self.job_id)
        self.submitted, self.seen, self.unknown_since = time.time(), False, None
        self.executor.cache.watch(self.job_id)
        self.executor.on_resubmit(self)
        return JobState.PENDING

    def _copy_log(self) -> None:
        """Append the Slurm job's output to the run folder's job.log (what `orchestrate logs` shows)."""
        try:
            with open(self.task.run_dir / JOB_LOG, "a") as fh:
                for path in slurm_logs(self.executor.folder, self.job_id):
                    fh.write(f"--- {path.name} (Slurm job {self.job_id}) ---\n")
                    fh.write(path.read_text(errors="replace")[-20000:])
        except OSError:
            pass

    def result(self, timeout: float | None = None, poll: float = 0.5) -> dict:
        """The job's result; a failure carries the tail of its Slurm log (the store keeps it with the node)."""
        res = super().result(timeout, poll)
        if res.get("status") != "ok":
            tail = slurm_log_tail(self.executor.folder, self.job_id)
            error = str(res.get("error") or "")
            if tail and tail not in error:
                res = dict(res, error=f"{error}\n--- last lines of the Slurm log of job {self.job_id} "
                                      f"({self.slurm_state}) ---\n{tail}")
        return res

    def exit_detail(self) -> str:
        return f", Slurm state {self.slurm_state}, job {self.job_id}"

    def cancel(self) -> None:
        self._cancelled = True
        if self._final is None:
            subprocess.run(["scancel", self.job_id], capture_output=True)


class SlurmExecutor(Executor):
    """Submits each task as a Slurm job; Slurm decides where and when it runs."""

    name = "slurm"
    jobs_outlive_orchestrator = True   # a stopped orchestrator (store gone) leaves them; the next one re-attaches

    def __init__(self, folder: Path, options: Mapping[str, Any] | None = None, max_running: int | None = None):
        self.options = check_options(options or {})
        if not slurm_available():
            raise StereoError("the slurm executor needs Slurm's sbatch on PATH (is this a Slurm login node?)")
        try:
            import submitit  # noqa: F401
        except ImportError:
            raise StereoError("the slurm executor needs submitit: pip install 'stereo-anything-orchestrator[slurm]'") \
                from None
        self.folder = Path(self.options.get("folder") or folder).resolve()
        self.max_requeue = int(self.options.get("max_requeue", 3))
        self.max_running = int(max_running or self.options.get("max_jobs", 256))
        self.cache = StateCache(float(self.options.get("poll_s", 2.0)))
        self.started = time.time()
        self._active: dict[str, SlurmJob] = {}
        self.resubmit_hooks: list = []

    @classmethod
    def from_config(cls, config, **kwargs) -> "SlurmExecutor":
        refuse_sqlite_on_network_fs(config.store)
        return cls(Path(config.results_dir) / "slurm", config.executor.slurm, **kwargs)

    def capacity(self) -> int:
        return self.max_running

    def free_for(self, task: Task) -> bool:
        for key, job in list(self._active.items()):
            if job.done():
                del self._active[key]
        return len(self._active) < self.max_running

    def cancel_requested(self, run_dir: Path) -> bool:
        """True when `orchestrate cancel` marked this run folder after this executor started."""
        try:
            return (Path(run_dir) / CANCEL_FILE).stat().st_mtime >= self.started - 1.0
        except OSError:
            return False

    def parameters(self, task: Task) -> dict:
        """submitit parameters for a task: trainings get `gpus` (one task per GPU), the rest `eval_gpus`."""
        o = self.options
        training = task.kind in TRAINING_KINDS
        if training:
            gpus = int(o.get("gpus", task.gpus))
        else:
            gpus = int(o.get("eval_gpus", 1 if o.get("gpus", task.gpus) else 0))
        params: dict[str, Any] = {
            "name": f"sa-{task.kind}-{task.key[:8]}",
            "timeout_min": int(o.get("time", 60 * 24) if training else o.get("eval_time", o.get("time", 60 * 4))),
            "nodes": int(o.get("nodes", 1)) if training else 1,
            "slurm_signal_delay_s": int(o.get("signal_delay_s", 120)),
        }
        partition = o.get("partition") if training else o.get("eval_partition", o.get("partition"))
        if partition:
            params["slurm_partition"] = partition
        for key, name in (("account", "slurm_account"), ("qos", "slurm_qos"), ("constraint", "slurm_constraint"),
                          ("mem", "slurm_mem")):
            if o.get(key):
                params[name] = str(o[key])
        if gpus:
            params["gpus_per_node"] = gpus
            params["tasks_per_node"] = gpus if training else 1
            params["cpus_per_task"] = int(o.get("cpus_per_gpu", 4))
        else:
            params["tasks_per_node"] = 1
            params["cpus_per_task"] = int(o.get("cpus_per_task", 1))
        if o.get("setup"):
            params["slurm_setup"] = list(o["setup"])
        if o.get("sbatch"):
            params["slurm_additional_parameters"] = _sbatch_pairs(o["sbatch"])
        return params

    def _submit_job(self, task: Task) -> str:
        """sbatch one job for `task`; its id is written into the run folder before anything else can happen."""
        import submitit

        executor = submitit.AutoExecutor(folder=str(self.folder / "%j"), cluster="slurm")
        params = self.parameters(task)
        executor.update_parameters(**params)
        distributed = task.kind in TRAINING_KINDS and params["tasks_per_node"] * params["nodes"] > 1
        env = {k: str(v) for k, v in task.env.items()}
        env["STEREO_STORE_URL"] = ""   # sbatch copies our environment: jobs never need the store (nor its password)
        env.setdefault("ORCHESTRATOR_THREADS", str(params["cpus_per_task"]))
        env.setdefault("PYTHONUNBUFFERED", "1")
        with _environment(env):
            try:
                job = executor.submit(NodeRunner(str(task.run_dir), distributed))
            except Exception as exc:  # sbatch refused (bad partition, account ...): the node fails with why
                raise StereoError(f"sbatch refused {task.name}: {exc}") from None
        job_id = str(job.job_id)
        (task.run_dir / JOB_ID_FILE).write_text(job_id + "\n")
        return job_id

    def submit(self, task: Task) -> SlurmJob:
        """Submit `task`, unless its run folder names a job Slurm still runs or queues (an orchestrator killed
        between sbatch and recording the id): that one is adopted, never submitted twice."""
        if self.cancel_requested(task.run_dir):
            raise CancelRequested(f"`orchestrate cancel` cancelled {task.name}")
        alive = read_job_id(task.run_dir)
        if alive and sacct_state(alive).split("+")[0] in RUNNING_STATES | PENDING_STATES:
            job = SlurmJob(task, alive, self)
            self._active[task.key] = job
            return job
        task.write()
        (task.run_dir / CANCEL_FILE).unlink(missing_ok=True)  # an older cancel: this run goes on
        job = SlurmJob(task, self._submit_job(task), self)
        self._active[task.key] = job
        return job

    def attach(self, job_id: str, task: Task) -> SlurmJob | None:
        """Re-attach to a job an earlier orchestrator submitted (the run folder names its newest id): ours
        while Slurm still knows it, or already finished when its result is in the run folder."""
        newest = newest_job_id(task.run_dir, job_id)
        if newest is None:
            return None
        state = sacct_state(newest)
        if state == "UNKNOWN":
            if read_result(task.run_dir) is None:
                return None
            job = SlurmJob(task, newest, self, final=JobState.DONE)
        else:
            job = SlurmJob(task, newest, self)
            job.slurm_state = state
        self._active[task.key] = job
        return job

    def on_resubmit(self, job: SlurmJob) -> None:
        """Tell the listeners (e.g. to store the new job id) that a job was submitted again."""
        for hook in self.resubmit_hooks:
            hook(job)

    def close(self) -> None:
        """Jobs keep running on the cluster when the orchestrator stops; a later orchestrator re-attaches
        (Ctrl-C cancels them through the scheduler, which calls `cancel` on each)."""


class _environment:
    """Temporarily set environment variables (sbatch copies the submitting environment into the job)."""

    def __init__(self, env: Mapping[str, str]):
        self.env, self.saved = dict(env), {}

    def __enter__(self):
        for k, v in self.env.items():
            self.saved[k] = os.environ.get(k)
            os.environ[k] = v

    def __exit__(self, *exc):
        for k, v in self.saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


NETWORK_FS = {"nfs", "nfs4", "cifs", "smbfs", "smb3", "lustre", "gpfs", "beegfs", "glusterfs", "fuse.glusterfs",
              "ceph", "fuse.ceph", "9p", "afs", "fuse.sshfs", "panfs", "wekafs", "fuse.beegfs", "orangefs"}


def _read_mounts() -> str:
    try:
        return Path("/proc/mounts").read_text()
    except OSError:
        return ""


def filesystem_type(path: Path, mounts: str | None = None) -> str:
    """The type of the file system holding `path`: the longest mount point of /proc/mounts (or the `mounts`
    text given) that contains it; empty when unknown."""
    path = Path(path).resolve()
    best, fstype = "", ""
    for line in (_read_mounts() if mounts is None else mounts).splitlines():
        parts = line.split()
        if len(parts) < 3:
            continue
        mount = parts[1].replace("\\040", " ")
        inside = str(path) == mount or mount == "/" or str(path).startswith(mount.rstrip("/") + "/")
        if inside and len(mount) >= len(best):
            best, fstype = mount, parts[2]
    return fstype


def sqlite_path(store_url: str) -> Path | None:
    """The database file of a sqlite URL (None for other databases and in-memory SQLite)."""
    if not store_url.startswith("sqlite"):
        return None
    path = store_url.split(":///", 1)[-1] if ":///" in store_url else ""
    path = path.split("?", 1)[0]
    if not path or path == ":memory:":
        return None
    return Path(path)


def refuse_sqlite_on_network_fs(store_url: str, fstype: str | None = None, mounts: str | None = None) -> None:
    """SQLite on a network file system corrupts or locks under many writers: refuse it with the Slurm executor.
    `fstype` or `mounts` replace what /proc/mounts says (tests, other systems)."""
    path = sqlite_path(store_url)
    if path is None:
        return
    if fstype is None:
        where = path.parent
        while mounts is None and not where.exists() and where != where.parent:  # the folder may not exist yet
            where = where.parent
        fstype = filesystem_type(where, mounts)
    if fstype in NETWORK_FS:
        raise StereoError(f"the store {path} is SQLite on a network file system ({fstype}); with the slurm executor "
                          f"use PostgreSQL: --store postgresql+psycopg://USER:PASSWORD@HOST/DB")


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
