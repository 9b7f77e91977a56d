"""Where nodes run: `base` (the Executor/Job interface, submitit-like), `local` (subprocess slots), and other
back-ends (Slurm) behind the same interface. `create_executor(config)` picks one by name."""
from __future__ import annotations

from orchestrator.running.executors.base import Executor, Job, JobState, Task  # noqa: F401


def create_executor(config, **kwargs) -> Executor:
    """The executor the configuration's `executor.kind` names (local, slurm)."""
    from stereo.errors import StereoError
    kind = config.executor.kind
    if kind == "local":
        from orchestrator.running.executors.local import LocalExecutor
        return LocalExecutor.from_config(config, **kwargs)
    if kind == "slurm":
        try:
            from orchestrator.running.executors import slurm
        except ImportError as exc:
            raise StereoError(f"the slurm executor is not available: {exc}") from None
        return slurm.SlurmExecutor.from_config(config, **kwargs)
    raise StereoError(f"unknown executor {kind!r}")
