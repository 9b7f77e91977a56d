"""A warm process that forks jobs: `python -m orchestrator.running.executors.forkserver`.

Why: a job's own start (Python, torch, the stereo library) costs seconds, more than a small evaluation or a
demo training. The fork server imports all of that once, then forks one child per job; the child is exactly
what `python -m orchestrator.running.jobs RUN_DIR` would be (own session, its run folder as working directory, its
environment, output to job.log). It never initialises CUDA, so CUDA_VISIBLE_DEVICES set in a child still
decides which GPUs that child sees. Protocol: JSON lines; the orchestrator writes {"run_dir", "env", "log"},
the server answers {"pid"} and later {"exit": pid, "status": code or -signal}. The server dies with the
orchestrator, and its children with it (parent-death signals).
"""
from __future__ import annotations

import ctypes
import json
import os
import select
import signal
import sys
import traceback


def _die_with_parent() -> None:
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(signal.SIGTERM))
        except OSError:
            pass


def _warm_up() -> None:
    """Import what jobs use, without touching CUDA."""
    import torch  # noqa: F401
    from stereo.datasets import list_formats
    from stereo.models import list_models
    import stereo.evaluate  # noqa: F401
    import stereo.train  # noqa: F401
    import orchestrator.running.jobs  # noqa: F401
    list_formats()
    list_models()
    # the optimizer's first construction imports torch._dynamo (seconds): do it once here
    param = torch.nn.Parameter(torch.zeros(1))
    optimizer = torch.optim.AdamW([param], lr=1e-3)
    torch.optim.lr_scheduler.OneCycleLR(optimizer, max_lr=1e-3, total_steps=10)
    try:  # the metrics' compiled kernels load on first call (seconds)
        import numpy as np
        from stereo.metrics import error_counts
        ones = np.ones((2, 2), np.float32)
        error_counts(ones, ones, ones > 0, 0, 192)
    except Exception:  # a warm-up only: the job itself reports any real problem
        pass


def _child(request: dict) -> None:
    """In the forked child: become the job and never return."""
    code = 1
    try:
        os.setsid()
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        signal.signal(signal.SIGCHLD, signal.SIG_DFL)
        _die_with_parent()
        fd = os.open(request["log"], os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        null = os.open(os.devnull, os.O_RDONLY)
        os.dup2(null, 0)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        os.close(fd)
        os.close(null)
        os.environ.clear()
        os.environ.update(request["env"])
        os.chdir(request["run_dir"])
        threads = os.environ.get("ORCHESTRATOR_THREADS")
        if threads:
            import torch
            torch.set_num_threads(int(threads))
        from orchestrator.running import jobs
        code = jobs.main([request["run_dir"]])
    except BaseException:  # the job's own errors are in result.json; this is a failure to become the job
        traceback.print_exc()
    finally:
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(code)


def serve() -> int:
    _die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the orchestrator's to handle (it stops the jobs)
    _warm_up()
    out = sys.stdout
    out.write(json.dumps({"ready": os.getpid()}) + "\n")
    out.flush()
    stdin = sys.stdin.buffer
    buffer = b""
    children: set[int] = set()
    while True:
        ready, _, _ = select.select([stdin], [], [], 0.05)
        if ready:
            chunk = os.read(stdin.fileno(), 65536)
            if not chunk:  # the orchestrator closed the pipe: stop the children, then ourselves
                for pid in children:
                    try:
                        os.killpg(pid, signal.SIGTERM)
                    except (ProcessLookupError, PermissionError):
                        pass
                os._exit(0)  # no interpreter teardown (seconds with torch loaded)
            buffer += chunk
            while b"\n" in buffer:
                line, buffer = buffer.split(b"\n", 1)
                request = json.loads(line)
                out.flush()
                sys.stderr.flush()
                pid = os.fork()
                if pid == 0:
                    _child(request)
                children.add(pid)
                out.write(json.dumps({"pid": pid, "id": request.get("id")}) + "\n")
                out.flush()
        while children:
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                break
            if pid == 0:
                break
            children.discard(pid)
            code = os.waitstatus_to_exitcode(status)
            out.write(json.dumps({"exit": pid, "status": code}) + "\n")
            out.flush()


if __name__ == "__main__":
    sys.exit(serve())
