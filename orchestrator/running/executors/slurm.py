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

A training's segments share one job (one queue wait): a segment's job writes its result and waits in its
allocation (`executor.hold_seconds`, the protocol of `executors.base`); `submit` of the next link hands the task
to it through the shared run folders and names the same job id in the new folder; a job whose wait ran out has
ended, and the link gets a job of its own (resuming from the checkpoint, as always).

This module submits and re-attaches; `slurm_setup` checks the `executor.slurm` options and the store's file
system before anything is submitted; `slurm_accounting` asks squeue/sacct what became of the jobs.
"""
from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path
from typing import Any, Mapping

from orchestrator.running.executors.base import (HANDOFF_FILE, HOLD_ENV, JOB_LOG, PARKED_FILE, TAKEN_FILE, Executor, Job,
                                                 JobState, Task, continues, read_json, read_result, write_json_atomic)
from orchestrator.running.executors.slurm_accounting import (  # noqa: F401  (LOST_AFTER_S, node_slurm_states: also here)
    CANCEL_FILE, FINISHED_OK, JOB_ID_FILE, LOST_AFTER_S, PENDING_STATES, REQUEUE_STATES, RUNNING_STATES, StateCache,
    newest_job_id, node_slurm_states, read_job_id, sacct_state, slurm_available, slurm_log_tail, slurm_logs, vanished)
from orchestrator.running.executors.slurm_setup import (  # noqa: F401  (SLURM_OPTIONS, filesystem_type: also here)
    SLURM_OPTIONS, _sbatch_pairs, check_options, filesystem_type, refuse_sqlite_on_network_fs)
from stereo.errors import StereoError

TRAINING_KINDS = ("pretrain", "finetune", "mix", "segment")  # a segment: a training paused at an iteration
TASK_ENV_FILE = "slurm_task_{rank}.json"  # what each Slurm task of a job saw (ranks, GPUs, host)
class CancelRequested(KeyboardInterrupt):
    """`orchestrate cancel` cancelled this orchestrator's jobs: stop as on Ctrl-C (nodes interrupted)."""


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
        from orchestrator.running import jobs  # the job's code (the stereo library, cv2) loads where it runs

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
            if self._parked_now():   # this link is done; the job waits in its allocation for the next one
                self._final = JobState.DONE
                self.executor._parked[self.task.key] = self
                return JobState.DONE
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

    def _parked_now(self) -> bool:
        """The job wrote this task's result and waits for the next link (parked.json names this node)."""
        info = read_json(self.task.run_dir / PARKED_FILE)
        return bool(info) and info.get("key") == self.task.key and read_result(self.task.run_dir) is not None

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

    def __init__(self, folder: Path, options: Mapping[str, Any] | None = None, max_running: int | None = None,
                 hold: float = 0.0):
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
        self._parked: dict[str, SlurmJob] = {}   # node key -> the job that finished it and waits for the next link
        self.hold = max(0.0, float(hold))         # seconds a finished segment's job waits (executor.hold_seconds)
        self.resubmit_hooks: list = []

    @classmethod
    def from_config(cls, config, **kwargs) -> "SlurmExecutor":
        refuse_sqlite_on_network_fs(config.store)
        kwargs.setdefault("hold", config.executor.hold_seconds)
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
        env[HOLD_ENV] = str(self.hold)   # a segment's job waits this long for the next link (jobs._hold_seconds)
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
        handed = self._hand_over(task)
        if handed is not None:
            return handed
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

    def parked_keys(self) -> set[str]:
        """The nodes whose jobs wait for their next link (the scheduler offers those links first)."""
        return {key for key, job in self._parked.items()
                if self.cache.state(job.job_id).split("+")[0] in RUNNING_STATES}

    def _hand_over(self, task: Task) -> SlurmJob | None:
        """Give `task` to the running job that trained the segment it resumes (no new sbatch, no queue wait);
        None when there is none, it is not this training's, or its wait just ran out (then a new job runs it)."""
        parked = self._parked.get(task.spec.get("resume") or "")
        if parked is None or not continues(task.spec, parked.task.key, parked.task.spec):
            return None
        if self.cache.state(parked.job_id).split("+")[0] not in RUNNING_STATES:
            self._parked.pop(parked.task.key, None)
            self.cache.forget(parked.job_id)
            return None
        task.write()
        (task.run_dir / CANCEL_FILE).unlink(missing_ok=True)
        old = parked.task.run_dir
        try:
            os.rename(old / PARKED_FILE, old / TAKEN_FILE)   # claimed: its own expiry can no longer win
        except FileNotFoundError:   # its wait ran out just now: the job ends by itself
            self._parked.pop(parked.task.key, None)
            self.cache.forget(parked.job_id)
            return None
        (task.run_dir / JOB_ID_FILE).write_text(parked.job_id + "\n")   # a later orchestrator re-attaches to it
        write_json_atomic(old / HANDOFF_FILE, {"run_dir": str(task.run_dir), "key": task.key})
        self._parked.pop(parked.task.key, None)
        job = SlurmJob(task, parked.job_id, self, requeues=parked.requeues)
        job.seen = True
        self._active[task.key] = job
        return job

    def _release_parked(self) -> None:
        """Tell every waiting job to end now (its allocation goes back to the cluster)."""
        for job in list(self._parked.values()):
            old = job.task.run_dir
            try:
                os.rename(old / PARKED_FILE, old / TAKEN_FILE)
                write_json_atomic(old / HANDOFF_FILE, {"stop": True})
            except FileNotFoundError:
                pass
            self.cache.forget(job.job_id)
        self._parked.clear()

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
        (Ctrl-C cancels them through the scheduler, which calls `cancel` on each). Jobs waiting for a next link
        that will not come are told to end."""
        self._release_parked()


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


