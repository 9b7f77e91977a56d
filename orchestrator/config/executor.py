"""The runtime sections (never part of a node's key): `executor` (with its `slurm` options) and `tracking`."""
from __future__ import annotations

from orchestrator.config.model import ExecutorConfig, TrackingConfig
from orchestrator.config.reader import Reader
from stereo.errors import StereoError


def parse_executor(r: Reader, value, path) -> ExecutorConfig:
    v = r.mapping(value, path, ("kind", "gpus", "slots", "threads", "lease_seconds", "heartbeat_seconds",
                                "max_attempts", "slurm"))
    kind = r.string(v.get("kind", "local"), path + ("kind",))
    if kind not in ("local", "slurm"):
        r.fail(path + ("kind",), f"unknown executor {kind!r}; known: local, slurm")
    lease = r.number(v.get("lease_seconds", 60.0), path + ("lease_seconds",), positive=True)
    heartbeat = None if v.get("heartbeat_seconds") is None else \
        r.number(v["heartbeat_seconds"], path + ("heartbeat_seconds",), positive=True)
    if heartbeat is not None and heartbeat >= lease:
        r.fail(path + ("heartbeat_seconds",), f"must be below executor.lease_seconds ({lease:g}), got {heartbeat:g}: "
                                              f"a lease would expire before its renewal")
    return ExecutorConfig(
        kind=kind,
        gpus=r.integer(v.get("gpus", 1), path + ("gpus",), minimum=0),
        slots=None if v.get("slots") is None else r.integer(v["slots"], path + ("slots",), minimum=1),
        threads=None if v.get("threads") is None else r.integer(v["threads"], path + ("threads",), minimum=1),
        lease_seconds=lease, heartbeat_seconds=heartbeat,
        max_attempts=r.integer(v.get("max_attempts", 3), path + ("max_attempts",), minimum=1),
        slurm=slurm_options(r, v.get("slurm"), path + ("slurm",)))



def slurm_options(r: Reader, value, path) -> dict:
    """The `executor.slurm` block, checked whatever the executor kind (a typo must not wait for `--executor
    slurm` on the cluster to show)."""
    from orchestrator.running.executors.slurm import SLURM_OPTIONS, check_options
    options = r.mapping(value, path, SLURM_OPTIONS)
    try:
        check_options(options)
    except StereoError as exc:
        key = next((k for k in options if f"executor.slurm.{k}:" in str(exc)), None)
        r.fail(path + ((key,) if key else ()), str(exc).split(": ", 1)[-1])
    return dict(options)


def parse_tracking(r: Reader, value, path) -> TrackingConfig:
    block = r.mapping(value, path, ("tensorboard", "mlflow"))
    tensorboard = block.get("tensorboard")
    if tensorboard is not None:
        r.boolean(tensorboard, path + ("tensorboard",))
    mlflow = block.get("mlflow")
    if mlflow is not None:
        mlflow = r.mapping(mlflow, path + ("mlflow",), ("uri", "experiment"), required=("uri",))
        mlflow = {k: r.string(v, path + ("mlflow", k)) for k, v in mlflow.items() if v is not None}
        if mlflow["uri"].startswith("sqlite:///") and not mlflow["uri"].startswith("sqlite:////"):
            mlflow["uri"] = "sqlite:///" + str(r.path(mlflow["uri"][len("sqlite:///"):], path + ("mlflow", "uri")))
    return TrackingConfig(tensorboard=tensorboard, mlflow=mlflow)
