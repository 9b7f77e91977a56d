"""The local executor: one subprocess per node, on a fixed set of resource slots.

GPUs are detected (CUDA_VISIBLE_DEVICES, else torch) and handed out through CUDA_VISIBLE_DEVICES: a training
takes `gpus` of them (DDP through torch.distributed.run when more than one), an evaluation one. Without GPUs
every node takes one of `slots` CPU slots with `threads` torch threads. Children run in their own session
(Ctrl-C reaches only the orchestrator, which stops them itself) and die with it (parent-death signal), so a
killed orchestrator never leaves a training running that a restarted one would race.
"""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

from orchestrator.executors.base import JOB_LOG, Executor, Job, JobState, Task, read_result

REPO_ROOT = Path(__file__).resolve().parents[2]
PARENT_ENV = "ORCHESTRATOR_PARENT_PID"


def detect_gpus() -> list[str]:
    """Visible GPU ids: CUDA_VISIBLE_DEVICES when set, else what torch counts."""
    env = os.environ.get("CUDA_VISIBLE_DEVICES")
    if env is not None:
        return [g.strip() for g in env.split(",") if g.strip() and g.strip() != "-1"]
    try:
        import torch
        return [str(i) for i in range(torch.cuda.device_count())]
    except Exception:  # no usable CUDA runtime: CPU only
        return []


class LocalJob(Job):
    def __init__(self, task: Task, process: subprocess.Popen | None, pid: int, executor: "LocalExecutor",
                 resources: tuple):
        super().__init__(task, f"local:{socket.gethostname()}:{pid}")
        self.process, self.pid, self.executor, self.resources = process, pid, executor, resources
        self._cancelled = False
        self._state: JobState | None = None

    def _alive(self) -> bool:
        if self.process is not None:
            return self.process.poll() is None
        try:
            os.kill(self.pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:
            return True
        try:  # a zombie or a reused pid is not our job
            stat = Path(f"/proc/{self.pid}/stat").read_text()
            return stat.split(")")[-1].split()[0] != "Z"
        except OSError:
            return True

    def state(self) -> JobState:
        if self._state is not None:
            return self._state
        if self._alive():
            return JobState.RUNNING
        if self._cancelled:
            state = JobState.CANCELLED
        elif read_result(self.task.run_dir) is not None:
            state = JobState.DONE
        else:
            state = JobState.FAILED
        self._state = state
        self.executor._release(self)
        return state

    def exit_detail(self) -> str:
        if self.process is None or self.process.returncode is None:
            return ""
        rc = self.process.returncode
        if rc < 0:
            try:
                return f", killed by {signal.Signals(-rc).name}"
            except ValueError:
                return f", killed by signal {-rc}"
        return f", exit status {rc}"

    def cancel(self, grace: float = 10.0) -> None:
        if not self._alive():
            return
        self._cancelled = True
        try:
            os.killpg(self.pid, signal.SIGTERM)
        except (ProcessLookupError, PermissionError):
            try:
                os.kill(self.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
        if self.process is not None:
            try:
                self.process.wait(grace)
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(self.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                self.process.wait()
        self.state()


class LocalExecutor(Executor):
    """Runs tasks as subprocesses on this machine, within `gpu_ids` (or `cpu_slots` when there are none)."""

    name = "local"

    def __init__(self, gpu_ids: list[str] | None = None, gpus_per_run: int = 1, cpu_slots: int = 1,
                 threads: int | None = None, python: str | None = None):
        self.gpu_ids = list(gpu_ids or [])
        self.gpus_per_run = max(1, gpus_per_run) if self.gpu_ids else 0
        self.cpu_slots = max(1, cpu_slots)
        self.threads = threads
        self.python = python or sys.executable
        self._free_gpus = list(self.gpu_ids)
        self._free_cpu = self.cpu_slots
        self._jobs: dict[int, LocalJob] = {}

    @classmethod
    def from_config(cls, config, gpu_ids: list[str] | None = None) -> "LocalExecutor":
        ex = config.executor
        gpus = [] if ex.gpus == 0 else (detect_gpus() if gpu_ids is None else gpu_ids)
        slots = ex.slots or (1 if not gpus else max(1, (os.cpu_count() or 2) // 4))
        threads = ex.threads or (max(1, (os.cpu_count() or 1) // slots) if not gpus else None)
        return cls(gpus, ex.gpus, slots, threads)

    def capacity(self) -> int:
        return len(self.gpu_ids) + self.cpu_slots if self.gpu_ids else self.cpu_slots

    def _wants(self, task: Task) -> int:
        """GPUs the task gets (0: a CPU slot)."""
        if not self.gpu_ids or task.gpus == 0:
            return 0
        return max(1, min(task.gpus, len(self.gpu_ids)))

    def free_for(self, task: Task) -> bool:
        for job in list(self._jobs.values()):
            job.state()  # releases the resources of jobs that ended
        n = self._wants(task)
        return len(self._free_gpus) >= n if n else self._free_cpu > 0

    def _release(self, job: LocalJob) -> None:
        if self._jobs.pop(job.pid, None) is None:
            return
        kind, value = job.resources
        if kind == "gpu":
            self._free_gpus.extend(value)
        elif kind == "cpu":
            self._free_cpu += 1

    def _environment(self, task: Task, gpus: list[str]) -> dict:
        env = dict(os.environ)
        env.update({k: str(v) for k, v in task.env.items()})
        env[PARENT_ENV] = str(os.getpid())
        env["PYTHONPATH"] = os.pathsep.join([str(REPO_ROOT)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep)
                                                               if p])
        env["PYTHONUNBUFFERED"] = "1"
        if gpus:
            env["CUDA_VISIBLE_DEVICES"] = ",".join(gpus)
        else:
            env["CUDA_VISIBLE_DEVICES"] = ""
            if self.threads:
                for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "ORCHESTRATOR_THREADS"):
                    env[var] = str(self.threads)
        return env

    def submit(self, task: Task) -> LocalJob:
        if not self.free_for(task):
            raise RuntimeError(f"no free slot for {task.name}")
        n = self._wants(task)
        if n:
            gpus, self._free_gpus = self._free_gpus[:n], self._free_gpus[n:]
            resources = ("gpu", gpus)
        else:
            gpus, resources = [], ("cpu", 1)
            self._free_cpu -= 1
        task.write()
        cmd = [self.python, "-m", "orchestrator.jobs", str(task.run_dir)]
        if len(gpus) > 1 and task.kind in ("pretrain", "finetune", "mix"):
            cmd = [self.python, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={len(gpus)}",
                   "-m", "orchestrator.jobs", str(task.run_dir)]
        log = open(task.run_dir / JOB_LOG, "ab")
        try:
            process = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                       env=self._environment(task, gpus), cwd=str(task.run_dir),
                                       start_new_session=True)
        except OSError:
            self._give_back(resources)
            raise
        finally:
            log.close()
        job = LocalJob(task, process, process.pid, self, resources)
        self._jobs[process.pid] = job
        return job

    def _give_back(self, resources: tuple) -> None:
        if resources[0] == "gpu":
            self._free_gpus.extend(resources[1])
        else:
            self._free_cpu += 1

    def attach(self, job_id: str, task: Task) -> LocalJob | None:
        """A still-running job of this host (an orchestrator that died without taking its child along)."""
        try:
            kind, host, pid_text = job_id.split(":")
            pid = int(pid_text)
        except ValueError:
            return None
        if kind != "local" or host != socket.gethostname():
            return None
        try:
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        except OSError:
            return None
        if str(task.run_dir).encode() not in cmdline:
            return None
        job = LocalJob(task, None, pid, self, ("none", None))
        return job if job.state() == JobState.RUNNING else None

    def close(self) -> None:
        for job in list(self._jobs.values()):
            job.cancel()
