"""The runtime sections (never part of a node's key): `executor` (with its `slurm` options) and `tracking`."""
from __future__ import annotations

from orchestrator.config.keys import Key, Section
from orchestrator.config.model import ExecutorConfig, TrackingConfig
from orchestrator.config.reader import Reader
from orchestrator.running.executors.slurm_setup import SLURM_OPTIONS, check_options
from stereo.errors import StereoError


def _slurm_keys() -> dict:
    return {"properties": {k: {"description": doc} for k, doc in SLURM_OPTIONS.items()},
            "additionalProperties": False}


EXECUTOR = Section("Where nodes run (runtime only: never part of a node's key).", {
    "kind": Key("local process slots, or Slurm through submitit (--executor overrides)", "string",
                enum=("local", "slurm")),
    "gpus": Key("GPUs per run (0: CPU)", "integer", schema={"minimum": 0}),
    "slots": Key("concurrent CPU runs", "integer", nullable=True, schema={"minimum": 1}),
    "threads": Key("torch threads per run", "integer", nullable=True, schema={"minimum": 1}),
    "lease_seconds": Key("how long a claim on a node lives without a heartbeat", "number",
                         schema={"exclusiveMinimum": 0}),
    "heartbeat_seconds": Key("seconds between heartbeats (below lease_seconds; default a quarter of it)",
                             "number", nullable=True, schema={"exclusiveMinimum": 0}),
    "max_attempts": Key("how often a node whose job vanished is started in all (each time from its last "
                        "checkpoint)", "integer", schema={"minimum": 1}),
    "hold_seconds": Key("how long the process of a training's finished segment waits for the next segment, to "
                        "go on in the same process (local and Slurm executors: one process, one queue wait; 0: a new process per "
                        "segment)", "number",
                        schema={"minimum": 0}),
    "slurm": Key("options of the Slurm executor (checked whatever the kind)", "object", nullable=True,
                 schema=_slurm_keys),
})

MLFLOW = Section("An MLflow run per node.", {
    "uri": Key("tracking URI: http://HOST:5000, or sqlite:///FILE (relative to this file)", "string",
               required=True),
    "experiment": Key("the MLflow experiment (default: this configuration's experiment)", "string",
                      nullable=True),
})

TRACKING = Section("Where trainings report besides their log.jsonl (runtime only).", {
    "tensorboard": Key("write TensorBoard events (default: when the tensorboard package is installed)",
                       "boolean", nullable=True),
    "mlflow": Key("an MLflow run per node", section=MLFLOW, nullable=True),
})


def parse_executor(r: Reader, value, path) -> ExecutorConfig:
    v = r.section(value, path, EXECUTOR)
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
        gpus_asked=None if v.get("gpus") is None else r.integer(v["gpus"], path + ("gpus",), minimum=0),
        slots=None if v.get("slots") is None else r.integer(v["slots"], path + ("slots",), minimum=1),
        threads=None if v.get("threads") is None else r.integer(v["threads"], path + ("threads",), minimum=1),
        lease_seconds=lease, heartbeat_seconds=heartbeat,
        max_attempts=r.integer(v.get("max_attempts", 3), path + ("max_attempts",), minimum=1),
        hold_seconds=_hold(r, v.get("hold_seconds", 600.0), path + ("hold_seconds",)),
        slurm=slurm_options(r, v.get("slurm"), path + ("slurm",)))



def _hold(r: Reader, value, path) -> float:
    seconds = r.number(value, path)
    if not 0 <= seconds < float("inf"):
        r.fail(path, f"must be 0 or more seconds, got {seconds:g}")
    return seconds


def slurm_options(r: Reader, value, path) -> dict:
    """The `executor.slurm` block, checked whatever the executor kind (a typo must not wait for `--executor
    slurm` on the cluster to show)."""
    options = r.mapping(value, path, SLURM_OPTIONS)
    try:
        check_options(options)
    except StereoError as exc:
        key = next((k for k in options if f"executor.slurm.{k}:" in str(exc)), None)
        r.fail(path + ((key,) if key else ()), str(exc).split(": ", 1)[-1])
    return dict(options)


def parse_tracking(r: Reader, value, path) -> TrackingConfig:
    block = r.section(value, path, TRACKING)
    tensorboard = block.get("tensorboard")
    if tensorboard is not None:
        r.boolean(tensorboard, path + ("tensorboard",))
    mlflow = block.get("mlflow")
    if mlflow is not None:
        mlflow = r.section(mlflow, path + ("mlflow",), MLFLOW)
        mlflow = {k: r.string(v, path + ("mlflow", k)) for k, v in mlflow.items() if v is not None}
        if mlflow["uri"].startswith("sqlite:///") and not mlflow["uri"].startswith("sqlite:////"):
            mlflow["uri"] = "sqlite:///" + str(r.path(mlflow["uri"][len("sqlite:///"):], path + ("mlflow", "uri")))
    return TrackingConfig(tensorboard=tensorboard, mlflow=mlflow)
