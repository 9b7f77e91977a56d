"""Where nodes run: `base` (the Executor/Job interface, submitit-like), `local` (subprocess slots), and other
back-ends (Slurm) behind the same interface. `create_executor(config)` picks one by name."""
from __future__ import annotations

from orchestrator.running.executors.base import Executor, Job, JobState, Task  # noqa: F401
from stereo.errors import StereoError


def create_executor(config, **kwargs) -> Executor:
    """The executor the configuration's `executor.kind` names (local, slurm)."""
    kind = config.executor.kind
    if kind == "local":
        from orchestrator.running.executors.local import LocalExecutor  # the back-end asked for, only
        return LocalExecutor.from_config(config, **kwargs)
    if kind == "slurm":
        from orchestrator.running.executors.slurm import SlurmExecutor
        return SlurmExecutor.from_config(config, **kwargs)
    raise StereoError(f"unknown executor {kind!r}")
