"""Where nodes run: `base` (the Executor/Job interface, submitit-like), `local` (subprocess slots), and other
back-ends (Slurm) behind the same interface. `create_executor(config)` picks one by name."""
from __future__ import annotations

from orchestrator.running.executors.base import Executor, Job, JobState, Task  # noqa: F401
from orchestrator.running.executors.local import LocalExecutor
from orchestrator.running.executors.slurm import SlurmExecutor  # submitit itself loads only when a job is submitted
from stereo.errors import StereoError


def create_executor(config, **kwargs) -> Executor:
    """The executor the configuration's `executor.kind` names (local, slurm)."""
    kind = config.executor.kind
    if kind == "local":
        return LocalExecutor.from_config(config, **kwargs)
    if kind == "slurm":
        return SlurmExecutor.from_config(config, **kwargs)
    raise StereoError(f"unknown executor {kind!r}")
