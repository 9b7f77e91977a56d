"""The local executor: one subprocess per node, on a fixed set of resource slots.

GPUs are detected (CUDA_VISIBLE_DEVICES, else torch) and handed out through CUDA_VISIBLE_DEVICES: a training
takes `gpus` of them (DDP through torch.distributed.run when more than one), an evaluation one. Without GPUs
every node takes one of `slots` CPU slots with `threads` torch threads. Children run in their own session
(Ctrl-C reaches only the orchestrator, which stops them itself) and die with it (parent-death signal), so a
killed orchestrator never leaves a training running that a restarted one would race.

One process per training across its segments: a segment's job that finished parks (`executors.base`); its
Job is then done (the scheduler records the segment) while the process lives on. `submit` of the next link (a
task whose `resume` names a parked job's node and `continues` it) hands the task to that process instead of
starting one: the new Job tracks the same pid. A parked CPU process gives its slot back at once (it sleeps;
the handoff takes a free slot again; at most PARKED_CPU wait); one on GPUs keeps them only while nothing else
needs them: when a task cannot be placed, the longest-parked is told to stop (`free_for`), so one GPU never
deadlocks (the evaluations of segment n may need it before n+1). `close` stops every parked process; they die
with the orchestrator like every child.
"""
from __future__ import annotations

import ctypes
import json
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Callable

from orchestrator.running.executors.base import (HANDOFF_FILE, HOLD_ENV, JOB_LOG, PARKED_FILE, TAKEN_FILE, Executor, Job,
                                                 JobState, Task, continues, read_json, read_result,
                                                 write_json_atomic)

REPO_ROOT = Path(__file__).resolve().parents[3]
PARENT_ENV = "ORCHESTRATOR_PARENT_PID"
UNKNOWN_EXIT = -1000   # a process that is not our child ended: gone, exit status unknown
PARKED_UNREAD_SECONDS = 5.0   # a parked job whose result nobody read yields its slot after this all the same
PARKED_CPU = 16               # CPU processes that may wait for their next link at once (each holds its memory)
NO_JOB_ENV = ("STEREO_STORE_URL",)   # jobs never touch the store: its URL (and password) stays out of them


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


def local_resources(config, gpu_ids: list[str] | None = None) -> tuple[list[str], int, int | None]:
    """(GPU ids, CPU slots, torch threads per CPU run) the local executor uses for a configuration."""
    ex = config.executor
    gpus = [] if ex.gpus == 0 else (detect_gpus() if gpu_ids is None else gpu_ids)
    # CPU only: up to 4 runs at once with 2 or more torch threads each; beside GPUs: a quarter of the cores
    slots = ex.slots or (max(1, min(4, (os.cpu_count() or 1) // 2)) if not gpus else max(1, (os.cpu_count() or 2) // 4))
    threads = ex.threads or (max(1, (os.cpu_count() or 1) // slots) if not gpus else None)
    return gpus, slots, threads


def _parent_death_signal() -> None:
    """In a child before exec: receive SIGTERM when the orchestrator dies (Linux)."""
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(signal.SIGTERM))
        except OSError:
            pass


class ForkServer:
    """Client of `orchestrator.running.executors.forkserver`: starts jobs by forking a warm process (milliseconds
    instead of the seconds a fresh Python with torch takes)."""

    def __init__(self, python: str, env: dict, timeout: float = 300.0):
        self.proc = subprocess.Popen([python, "-m", "orchestrator.running.executors.forkserver"], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env=env,
                                     preexec_fn=_parent_death_signal)
        self.exits: dict[int, int] = {}
        self.closed = False   # the server's output ended: it died (or was closed); no more exit reports come
        self._replies: "queue.Queue[dict]" = queue.Queue()
        self._lock = threading.Lock()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self._timeout = timeout
        self._ready = False

    def wait_ready(self) -> None:
        """Block until the server has imported everything (it warms up while the orchestrator plans)."""
        if not self._ready:
            first = self._reply(self._timeout)
            if "ready" not in first:
                raise RuntimeError(f"fork server did not start: {first}")
            self._ready = True

    def _read(self) -> None:
        for line in self.proc.stdout:
            try:
                msg = json.loads(line)
            except ValueError:
                continue
            if "exit" in msg:
                self.exits[int(msg["exit"])] = int(msg["status"])
            else:
                self._replies.put(msg)
        self.closed = True
        self._replies.put({"closed": True})

    def _reply(self, timeout: float) -> dict:
        try:
            return self._replies.get(timeout=timeout)
        except queue.Empty:
            raise RuntimeError("fork server did not answer") from None

    def alive(self) -> bool:
        return self.proc.poll() is None and not self.closed

    def poller(self, pid: int, run_dir: Path) -> Callable[[], int | None]:
        """Exit status of a forked job: from the server's reports; once the server is dead (its children got
        SIGTERM by the parent-death signal), from /proc: gone means UNKNOWN_EXIT, never 'running forever'."""
        orphan = _proc_poll(pid, Path(run_dir).resolve())

        def poll() -> int | None:
            closed = self.closed          # read before the reports: every report came before the close
            code = self.exits.get(pid)
            if code is not None:
                return code
            return orphan() if closed or self.proc.poll() is not None else None
        return poll

    def spawn(self, run_dir: Path, env: dict, log: Path) -> int:
        self.wait_ready()
        with self._lock:
            self.proc.stdin.write((json.dumps({"run_dir": str(run_dir), "env": env, "log": str(log)}) + "\n").encode())
            self.proc.stdin.flush()
            reply = self._reply(60.0)
        if "pid" not in reply:
            raise RuntimeError(f"fork server failed: {reply}")
        return int(reply["pid"])

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self.proc.stdin.close()  # the server stops its children and exits at end of input
                self.proc.wait(5)
            except (OSError, subprocess.TimeoutExpired):
                self.proc.kill()
                self.proc.wait()


class LocalJob(Job):
    """A job on this machine. `poll()` gives its exit status (None while it runs): from the Popen, from the
    fork server's reports, or (re-attached) from /proc."""

    def __init__(self, task: Task, pid: int, executor: "LocalExecutor", resources: tuple,
                 poll: Callable[[], int | None]):
        super().__init__(task, f"local:{socket.gethostname()}:{pid}")
        self.pid, self.executor, self.resources, self._poll = pid, executor, resources, poll
        self.returncode: int | None = None
        self.note = ""          # how an unknown exit came about (its fork server died ...)
        self.forked = False     # started by the fork server (whose exit reports it reads)
        self.parked_at: float | None = None   # when its process parked after this task (monotonic)
        self.collected = False  # its result was read (the scheduler recorded it and may hand on the next link)
        self._cancelled = False
        self._state: JobState | None = None

    def _alive(self) -> bool:
        if self.returncode is None:
            self.returncode = self._poll()
        return self.returncode is None

    def _parked_now(self) -> bool:
        """The process wrote this task's result and waits for the next link (parked.json names its pid)."""
        info = read_json(self.task.run_dir / PARKED_FILE)
        return bool(info) and info.get("pid") == self.pid and read_result(self.task.run_dir) is not None

    def state(self) -> JobState:
        if self._state is not None:
            return self._state
        if self._alive():
            if self.parked_at is not None or self._parked_now():   # done: the process waits for a handoff
                self.executor._park(self)
                return JobState.DONE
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

    def result(self, timeout: float | None = None, poll: float = 0.1) -> dict:
        out = super().result(timeout, poll)
        self.collected = True
        return out

    def exit_detail(self) -> str:
        rc = self.returncode
        if rc is None:
            return ""
        if rc == UNKNOWN_EXIT:
            return f", process {self.pid} gone, exit status unknown" + (f" ({self.note})" if self.note else "")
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
        self._end(grace)

    def _end(self, grace: float = 10.0) -> None:
        """SIGTERM the process group, SIGKILL after `grace` seconds; then the state (which frees the slot)."""
        for sig, wait in ((signal.SIGTERM, grace), (signal.SIGKILL, 10.0)):
            try:
                os.killpg(self.pid, sig)
            except (ProcessLookupError, PermissionError):
                try:
                    os.kill(self.pid, sig)
                except ProcessLookupError:
                    pass
            deadline = time.monotonic() + wait
            while time.monotonic() < deadline and self._alive():
                time.sleep(0.02)
            if not self._alive():
                break
        self.state()


def _proc_poll(pid: int, run_dir: Path) -> Callable[[], int | None]:
    """Exit status of a process that is not our child: None while it runs in `run_dir`, else UNKNOWN_EXIT."""
    def poll() -> int | None:
        try:
            stat = Path(f"/proc/{pid}/stat").read_text()
            if stat.split(")")[-1].split()[0] == "Z":
                return UNKNOWN_EXIT
            return None if os.readlink(f"/proc/{pid}/cwd") == str(run_dir) else UNKNOWN_EXIT
        except OSError:
            return UNKNOWN_EXIT
    return poll


class LocalExecutor(Executor):
    """Runs tasks as subprocesses on this machine, within `gpu_ids` (or `cpu_slots` when there are none)."""

    name = "local"

    def __init__(self, gpu_ids: list[str] | None = None, gpus_per_run: int = 1, cpu_slots: int = 1,
                 threads: int | None = None, python: str | None = None, warm: bool = True, hold: float = 600.0):
        self.gpu_ids = list(gpu_ids or [])
        self.gpus_per_run = max(1, gpus_per_run) if self.gpu_ids else 0
        self.cpu_slots = max(1, cpu_slots)
        self.threads = threads
        self.python = python or sys.executable
        self._free_gpus = list(self.gpu_ids)
        self._free_cpu = self.cpu_slots
        self._jobs: dict[int, LocalJob] = {}
        self._parked: dict[str, LocalJob] = {}   # node key -> the job whose process parked after it
        self.hold = max(0.0, float(hold))        # seconds a finished segment's process waits for its next link
        self.warm = warm and sys.platform.startswith("linux")
        self._fork: ForkServer | None = None

    @classmethod
    def from_config(cls, config, gpu_ids: list[str] | None = None) -> "LocalExecutor":
        gpus, slots, threads = local_resources(config, gpu_ids)
        return cls(gpus, config.executor.gpus, slots, threads, hold=config.executor.hold_seconds).start()

    def capacity(self) -> int:
        return len(self.gpu_ids) + self.cpu_slots if self.gpu_ids else self.cpu_slots

    def _wants(self, task: Task) -> int:
        """GPUs the task gets (0: a CPU slot): at most what it asks and what exists, and a divisor of its batch
        size (DDP splits the global batch evenly over the ranks)."""
        if not self.gpu_ids or task.gpus == 0:
            return 0
        n = max(1, min(task.gpus, len(self.gpu_ids)))
        batch = int((task.spec.get("schedule") or {}).get("batch_size") or 0)
        while batch and n > 1 and batch % n:
            n -= 1
        return n

    def free_for(self, task: Task) -> bool:
        for job in list(self._jobs.values()):
            job.state()  # releases the resources of jobs that ended
        parked = self._parked_for(task)
        if parked is not None:   # handed to the process that trained the segment it resumes: that one's slot
            return parked.resources[0] != "none" or self._fits(0)   # (a CPU one gave its slot back: needs one)
        n = self._wants(task)
        while not self._fits(n):   # a parked process yields its slot to work that needs it
            # not one whose result its scheduler has not read yet: that one may be handed its next link first
            yielding = [j for j in self._parked.values() if j.resources[0] != "none"
                        and (j.collected or time.monotonic() - j.parked_at > PARKED_UNREAD_SECONDS)]
            if not yielding:
                break
            self._stop_parked(min(yielding, key=lambda j: j.parked_at))
        return self._fits(n)

    def _fits(self, n: int) -> bool:
        return len(self._free_gpus) >= n if n else self._free_cpu > 0

    def _parked_for(self, task: Task) -> LocalJob | None:
        job = self._parked.get(task.spec.get("resume") or "")
        return job if job is not None and job._alive() else None

    def _park(self, job: LocalJob) -> None:
        """A job's process parked: a CPU slot goes back at once (a sleeping process needs no core; its handoff
        takes a free one), a GPU stays with it until another task needs it. At most `PARKED_CPU` sleep slotless."""
        if job.parked_at is not None:
            return
        job.parked_at = time.monotonic()
        self._parked[job.task.key] = job
        if job.resources[0] == "cpu":
            self._give_back(job.resources)
            job.resources = ("none", None)
            slotless = sorted((j for j in self._parked.values() if j.resources[0] == "none"),
                              key=lambda j: j.parked_at)
            for old in slotless[:max(0, len(slotless) - max(PARKED_CPU, self.cpu_slots))]:
                self._stop_parked(old)

    def parked_keys(self) -> set[str]:
        """The nodes whose processes wait for their next link (the scheduler offers those links first)."""
        return {key for key, job in self._parked.items() if job._alive()}

    def _stop_parked(self, job: LocalJob, grace: float = 10.0) -> None:
        """End a parked process (its wait claimed, then `stop` handed to it; a signal if it does not go)."""
        self._parked.pop(job.task.key, None)
        run_dir = job.task.run_dir
        try:
            os.rename(run_dir / PARKED_FILE, run_dir / TAKEN_FILE)
            write_json_atomic(run_dir / HANDOFF_FILE, {"stop": True})
        except FileNotFoundError:   # its wait ran out just now: it ends by itself
            pass
        deadline = time.monotonic() + grace
        while job._alive() and time.monotonic() < deadline:
            time.sleep(0.02)
        if job._alive():
            job._end()
        job.state()

    def _hand_over(self, parked: LocalJob, task: Task) -> LocalJob | None:
        """Give `task` (the next link of `parked`'s training) to its process; None when its wait just ran out."""
        task.write()
        old = parked.task.run_dir
        try:
            os.rename(old / PARKED_FILE, old / TAKEN_FILE)
        except FileNotFoundError:
            return None
        write_json_atomic(old / HANDOFF_FILE, {"run_dir": str(task.run_dir), "key": task.key})
        poll = parked._poll
        if parked.forked and self._fork is not None and self._fork.alive():
            poll = self._fork.poller(parked.pid, task.run_dir)   # (an orphan is found by its new folder)
        resources = parked.resources
        if resources[0] == "none":   # a CPU job gave its slot back when it parked: it takes a free one again
            self._free_cpu -= 1
            resources = ("cpu", 1)
        job = LocalJob(task, parked.pid, self, resources, poll)
        job.forked, job.note = parked.forked, parked.note
        parked._state = JobState.DONE        # its own task is done; the process is the new job's now
        self._parked.pop(parked.task.key, None)
        self._jobs[parked.pid] = job
        return job

    def _release(self, job: LocalJob) -> None:
        if self._parked.get(job.task.key) is job:
            del self._parked[job.task.key]
        if self._jobs.get(job.pid) is not job:
            return
        del self._jobs[job.pid]
        kind, value = job.resources
        if kind == "gpu":
            self._free_gpus.extend(value)
        elif kind == "cpu":
            self._free_cpu += 1

    def _environment(self, task: Task, gpus: list[str]) -> dict:
        env = self._environment_base()
        env.update({k: str(v) for k, v in task.env.items()})
        env[PARENT_ENV] = str(os.getpid())
        env["PYTHONUNBUFFERED"] = "1"
        env[HOLD_ENV] = str(self.hold)
        if gpus:
            env["CUDA_VISIBLE_DEVICES"] = ",".join(gpus)
        else:
            env["CUDA_VISIBLE_DEVICES"] = ""
            if self.threads:
                for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "ORCHESTRATOR_THREADS"):
                    env[var] = str(self.threads)
        return env

    def _server(self) -> ForkServer | None:
        """The fork server (started on first use); None when disabled or it cannot start (plain processes)."""
        if not self.warm:
            return None
        if self._fork is None or not self._fork.alive():
            if self._fork is not None:   # it died (killed from outside): a new one serves the next jobs
                self._fork.close()
            try:
                self._fork = ForkServer(self.python, self._environment_base())
            except (OSError, RuntimeError):
                self.warm = False
                self._fork = None
        return self._fork

    def start(self) -> "LocalExecutor":
        """Start warming the fork server now, in the background, while the orchestrator plans."""
        self._server()
        return self

    def _environment_base(self) -> dict:
        env = {k: v for k, v in os.environ.items() if k not in NO_JOB_ENV}
        env["PYTHONPATH"] = os.pathsep.join([str(REPO_ROOT)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep)
                                                               if p])
        return env

    def submit(self, task: Task) -> LocalJob:
        parked = self._parked_for(task)
        if parked is not None and parked.resources[0] == "none" and not self._fits(0):
            raise RuntimeError(f"no free slot for {task.name}")
        if parked is not None:
            if continues(task.spec, parked.task.key, parked.task.spec):
                job = self._hand_over(parked, task)
                if job is not None:
                    return job
            self._stop_parked(parked)   # not its continuation after all (or its wait ran out): a process of its own
        if not self.free_for(task):
            raise RuntimeError(f"no free slot for {task.name}")
        n = self._wants(task)
        if n:
            gpus, self._free_gpus = self._free_gpus[:n], self._free_gpus[n:]
            resources = ("gpu", gpus)
        else:
            gpus, resources = [], ("cpu", 1)
            self._free_cpu -= 1
        try:
            task.write()
            env = self._environment(task, gpus)
            ddp = len(gpus) > 1 and task.kind in ("pretrain", "finetune", "mix", "segment")
            server = None if ddp else self._server()
            pid, forked = None, False
            if server is not None:
                try:
                    pid = server.spawn(task.run_dir, env, task.run_dir / JOB_LOG)
                    poll, forked = server.poller(pid, task.run_dir), True
                except (OSError, RuntimeError, ValueError):  # the server died while starting: a plain process
                    self._fork, pid = None, None
            if pid is None:
                cmd = [self.python, "-m", "orchestrator.running.jobs", str(task.run_dir)]
                if ddp:
                    cmd = [self.python, "-m", "torch.distributed.run", "--standalone",
                           f"--nproc_per_node={len(gpus)}", "-m", "orchestrator.running.jobs", str(task.run_dir)]
                with open(task.run_dir / JOB_LOG, "ab") as log:
                    process = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                               env=env, cwd=str(task.run_dir), start_new_session=True,
                                               preexec_fn=_parent_death_signal)
                pid, poll = process.pid, process.poll
        except BaseException:
            self._give_back(resources)
            raise
        job = LocalJob(task, pid, self, resources, poll)
        if forked:
            job.note, job.forked = "its fork server died", True
        self._jobs[pid] = job
        return job

    def _give_back(self, resources: tuple) -> None:
        if resources[0] == "gpu":
            self._free_gpus.extend(resources[1])
        elif resources[0] == "cpu":
            self._free_cpu += 1

    def attach(self, job_id: str, task: Task) -> LocalJob | None:
        """A still-running job of this host (an orchestrator that died without taking its child along): a
        process with that pid whose working directory is the task's run folder."""
        try:
            kind, host, pid_text = job_id.split(":")
            pid = int(pid_text)
        except ValueError:
            return None
        if kind != "local" or host != socket.gethostname():
            return None
        poll = _proc_poll(pid, Path(task.run_dir).resolve())
        if poll() is not None:
            return None
        return LocalJob(task, pid, self, ("none", None), poll)

    def close(self) -> None:
        for job in list(self._jobs.values()):
            job.cancel()
        if self._fork is not None:
            self._fork.close()
            self._fork = None
