"""The Slurm executor: one Slurm job per node, submitted through submitit (the `slurm` extra).

A job runs the same `orchestrator.jobs` entry point as a local subprocess, in the node's run folder, and writes
only there; the orchestrator process records the result in the store (compute nodes never touch the
database). A training with `gpus > 1` runs as one Slurm task per GPU with the torch.distributed variables set
from Slurm's (DDP across the job's tasks). A job that Slurm preempts, times out or that someone cancels is
submitted again (at most `max_requeue` times) and resumes from the last checkpoint of its run folder: the trainer
always continues from there. Re-attaching after an orchestrator restart goes by the job id stored on the node.
"""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import time
from pathlib import Path
from typing import Any, Mapping

from orchestrator.executors.base import JOB_LOG, Executor, Job, JobState, Task, read_result
from stereo.errors import StereoError

#: Keys of the `executor.slurm` block, with what they mean (for validation and --help).
SLURM_OPTIONS = {
    "partition": "partition for trainings",
    "eval_partition": "partition for evaluations and other single-GPU nodes (default: partition)",
    "account": "account to charge",
    "qos": "quality of service",
    "gpus": "GPUs per training job (DDP across them); evaluations take eval_gpus",
    "eval_gpus": "GPUs per evaluation job (default 1 when gpus > 0, else 0)",
    "nodes": "nodes per training job",
    "cpus_per_gpu": "CPUs per GPU (per task)",
    "cpus_per_task": "CPUs per task when the job has no GPU",
    "mem": "memory per node, e.g. 64G",
    "time": "time limit per job in minutes (or D-HH:MM:SS)",
    "eval_time": "time limit of evaluation jobs (default: time)",
    "constraint": "node features, e.g. a100",
    "sbatch": "extra #SBATCH lines, e.g. ['--exclusive', '--mail-type=FAIL']",
    "setup": "shell lines run before the job (module load ..., source venv/bin/activate)",
    "folder": "where submitit keeps job scripts and Slurm logs (default RESULTS/slurm)",
    "max_requeue": "how often a preempted, timed-out or cancelled job is submitted again (default 3)",
    "signal_delay_s": "seconds before the time limit at which Slurm signals the job to checkpoint (default 120)",
}

TRAINING_KINDS = ("pretrain", "finetune", "mix", "train", "custom")
FINISHED_OK = {"COMPLETED"}
REQUEUE_STATES = {"PREEMPTED", "TIMEOUT", "CANCELLED", "NODE_FAIL", "BOOT_FAIL", "DEADLINE"}
RUNNING_STATES = {"RUNNING", "COMPLETING", "STAGE_OUT", "SUSPENDED"}
PENDING_STATES = {"PENDING", "REQUEUED", "REQUEUE_HOLD", "REQUEUE_FED", "RESIZING", "CONFIGURING", "UNKNOWN",
                  "SIGNALING", "STOPPED", "RESV_DEL_HOLD"}


def _minutes(value, key: str) -> int:
    """A Slurm time limit as minutes: an int, or 'MM', 'HH:MM:SS', 'D-HH:MM:SS'."""
    if isinstance(value, (int, float)) and value > 0:
        return int(value)
    m = re.fullmatch(r"(?:(\d+)-)?(?:(\d+):)?(\d+):(\d+)", str(value).strip())
    if m:
        days, hours, mins, secs = (int(g) if g else 0 for g in m.groups())
        return max(1, days * 1440 + hours * 60 + mins + (1 if secs else 0))
    if str(value).strip().isdigit():
        return int(str(value).strip())
    raise StereoError(f"executor.slurm.{key}: {value!r} is not a time limit (minutes or D-HH:MM:SS)")


def check_options(options: Mapping[str, Any]) -> dict:
    """Validate the `executor.slurm` block: unknown keys and wrong types are configuration errors."""
    unknown = sorted(set(options) - set(SLURM_OPTIONS))
    if unknown:
        raise StereoError(f"executor.slurm: unknown key(s) {', '.join(unknown)}; known: {', '.join(SLURM_OPTIONS)}")
    out = dict(options)
    for key in ("gpus", "eval_gpus", "nodes", "cpus_per_gpu", "cpus_per_task", "max_requeue"):
        if key in out and (not isinstance(out[key], int) or out[key] < 0):
            raise StereoError(f"executor.slurm.{key}: must be a non-negative integer, got {out[key]!r}")
    for key in ("sbatch", "setup"):
        if key in out:
            if isinstance(out[key], str):
                out[key] = [out[key]]
            if not all(isinstance(x, str) for x in out[key]):
                raise StereoError(f"executor.slurm.{key}: must be a list of strings")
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
        key, _, value = text.partition("=")
        if not key:
            raise StereoError(f"executor.slurm.sbatch: cannot read {line!r}")
        extra[key.replace("-", "_")] = value if value else ""
    return extra


def slurm_available() -> bool:
    return shutil.which("sbatch") is not None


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
            submitit.helpers.TorchDistributedEnvironment().export(set_cuda_visible_devices=False)
        from orchestrator import jobs

        return jobs.main([self.run_dir])

    def checkpoint(self, *args, **kwargs):
        import submitit

        return submitit.helpers.DelayedSubmission(NodeRunner(self.run_dir, self.distributed))


def sacct_state(job_id: str) -> str:
    """The job's state from Slurm accounting (squeue first: it knows pending jobs sacct has not seen yet)."""
    out = subprocess.run(["squeue", "-h", "-j", job_id, "-o", "%T"], capture_output=True, text=True).stdout.split()
    if out:
        return out[0].upper()
    out = subprocess.run(["sacct", "-n", "-X", "-P", "-j", job_id, "-o", "State"], capture_output=True,
                         text=True).stdout.split()
    return out[0].split()[0].upper() if out else "UNKNOWN"


class SlurmJob(Job):
    """A node running as a Slurm job. Re-submits itself after preemption, time-out or an outside cancel."""

    def __init__(self, task: Task, job, executor: "SlurmExecutor", attempts: int = 0):
        super().__init__(task, str(job.job_id))
        self._job = job
        self.executor = executor
        self.requeues = attempts
        self._cancelled = False
        self._final: JobState | None = None
        self.slurm_state = "PENDING"

    def state(self) -> JobState:
        if self._final is not None:
            return self._final
        self.slurm_state = sacct_state(self.job_id)
        base = self.slurm_state.split("+")[0]
        if base in RUNNING_STATES:
            return JobState.RUNNING
        if base in PENDING_STATES and base != "UNKNOWN":
            return JobState.PENDING
        if base == "UNKNOWN":
            return JobState.PENDING if read_result(self.task.run_dir) is None else JobState.DONE
        if base in FINISHED_OK or read_result(self.task.run_dir) is not None:
            return self._finish(JobState.DONE)
        if self._cancelled:
            return self._finish(JobState.CANCELLED)
        if base in REQUEUE_STATES and self.requeues < self.executor.max_requeue:
            self._resubmit()
            return JobState.PENDING
        return self._finish(JobState.FAILED)

    def _finish(self, state: JobState) -> JobState:
        self._final = state
        self._copy_log()
        return state

    def _resubmit(self) -> None:
        self.requeues += 1
        note = f"\n[orchestrator] Slurm job {self.job_id} ended {self.slurm_state}; submitting again " \
               f"({self.requeues}/{self.executor.max_requeue}), resuming from the last checkpoint\n"
        with open(self.task.run_dir / JOB_LOG, "a") as fh:
            fh.write(note)
        self._copy_log()
        self._job = self.executor._submit_job(self.task)
        self.job_id = str(self._job.job_id)
        self.executor.on_resubmit(self)

    def _copy_log(self) -> None:
        """Append the Slurm job's output to the run folder's job.log (the store keeps its tail on failure)."""
        try:
            paths = [Path(self._job.paths.stdout), Path(self._job.paths.stderr)]
        except Exception:  # submitit could not name the paths: nothing to copy
            return
        with open(self.task.run_dir / JOB_LOG, "a") as fh:
            for path in paths:
                if path.exists():
                    fh.write(f"--- {path.name} (Slurm job {self.job_id}) ---\n")
                    fh.write(path.read_text(errors="replace")[-20000:])

    def exit_detail(self) -> str:
        return f", Slurm state {self.slurm_state}, job {self.job_id}"

    def cancel(self) -> None:
        self._cancelled = True
        subprocess.run(["scancel", self.job_id], capture_output=True)


class SlurmExecutor(Executor):
    """Submits each task as a Slurm job; Slurm decides where and when it runs."""

    name = "slurm"

    def __init__(self, folder: Path, options: Mapping[str, Any] | None = None, max_running: int = 256):
        if not slurm_available():
            raise StereoError("the slurm executor needs Slurm's sbatch on PATH (is this a Slurm login node?)")
        try:
            import submitit  # noqa: F401
        except ImportError:
            raise StereoError("the slurm executor needs submitit: pip install 'stereo-anything-orchestrator[slurm]'") \
                from None
        self.options = check_options(options or {})
        self.folder = Path(self.options.get("folder") or folder)
        self.max_requeue = int(self.options.get("max_requeue", 3))
        self.max_running = max_running
        self._active: dict[str, SlurmJob] = {}
        self.resubmit_hooks: list = []

    @classmethod
    def from_config(cls, config, **kwargs) -> "SlurmExecutor":
        store_url = getattr(config, "store_url", None) or ""
        refuse_sqlite_on_network_fs(store_url)
        return cls(Path(config.results_dir) / "slurm", config.executor.slurm, **kwargs)

    def capacity(self) -> int:
        return self.max_running

    def free_for(self, task: Task) -> bool:
        for key, job in list(self._active.items()):
            if job.done():
                del self._active[key]
        return len(self._active) < self.max_running

    def parameters(self, task: Task) -> dict:
        """submitit parameters for a task: trainings get `gpus` (one task per GPU), the rest `eval_gpus`."""
        o = self.options
        training = task.kind in TRAINING_KINDS
        gpus = int(o.get("gpus", task.gpus) if training else o.get("eval_gpus", 1 if o.get("gpus", 0) else 0))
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

    def _submit_job(self, task: Task):
        import submitit

        executor = submitit.AutoExecutor(folder=str(self.folder / "%j"), cluster="slurm")
        params = self.parameters(task)
        executor.update_parameters(**params)
        distributed = task.kind in TRAINING_KINDS and params["tasks_per_node"] * params["nodes"] > 1
        env = {k: str(v) for k, v in task.env.items()}
        with _environment(env):
            return executor.submit(NodeRunner(str(task.run_dir), distributed))

    def submit(self, task: Task) -> SlurmJob:
        task.write()
        job = SlurmJob(task, self._submit_job(task), self)
        self._active[task.key] = job
        return job

    def attach(self, job_id: str, task: Task) -> SlurmJob | None:
        """Re-attach to a job an earlier orchestrator submitted: it is ours while Slurm still knows it."""
        import submitit

        state = sacct_state(job_id)
        if state == "UNKNOWN":
            return None
        job = SlurmJob(task, submitit.SlurmJob(folder=str(self.folder / job_id), job_id=job_id), self)
        self._active[task.key] = job
        return job

    def on_resubmit(self, job: SlurmJob) -> None:
        """Tell the listeners (the scheduler stores the new job id on the node) that a job was submitted again."""
        for hook in self.resubmit_hooks:
            hook(job)

    def close(self) -> None:
        """Jobs keep running on the cluster when the orchestrator stops; a later orchestrator re-attaches."""


class _environment:
    """Temporarily set environment variables (submitit copies the submitting environment into the job)."""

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
              "ceph", "fuse.ceph", "9p", "afs", "fuse.sshfs", "panfs", "wekafs"}


def filesystem_type(path: Path) -> str:
    """The type of the file system holding `path` (from /proc/mounts; the longest matching mount point)."""
    path = Path(path).resolve()
    best, fstype = "", ""
    try:
        mounts = Path("/proc/mounts").read_text().splitlines()
    except OSError:
        return ""
    for line in mounts:
        parts = line.split()
        if len(parts) < 3:
            continue
        mount = parts[1].replace("\\040", " ")
        if (str(path) == mount or str(path).startswith(mount.rstrip("/") + "/")) and len(mount) > len(best):
            best, fstype = mount, parts[2]
    return fstype


def refuse_sqlite_on_network_fs(store_url: str) -> None:
    """SQLite on a network file system corrupts or locks under many writers: refuse it with the Slurm executor."""
    if not store_url.startswith("sqlite"):
        return
    path = store_url.split(":///", 1)[-1]
    if not path or path == ":memory:":
        return
    fstype = filesystem_type(Path(path).parent if Path(path).parent.exists() else Path.cwd())
    if fstype in NETWORK_FS:
        raise StereoError(f"the store {path} is SQLite on a network file system ({fstype}); with the slurm executor "
                          f"use PostgreSQL: --store postgresql+psycopg://USER@HOST/DB")


def wait_for_state(job: SlurmJob, states: set[str], timeout: float = 60.0) -> str:
    """Poll until the Slurm job reaches one of `states` (for tests and `status`)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        state = sacct_state(job.job_id)
        if state.split("+")[0] in states:
            return state
        time.sleep(0.5)
    raise TimeoutError(f"Slurm job {job.job_id} not in {states} after {timeout} s (now {sacct_state(job.job_id)})")
