"""Experiment trackers a training reports to, besides its own log.jsonl: TensorBoard scalars (on by default when
the tensorboard package is installed) and, when asked, an MLflow run.

Tracking is runtime-only: it never changes a result, so it is never part of a node's key nor of what a resumed
run must match. An MLflow run is found again by its `node_key` tag, so a resumed training continues its run.

`mlflow` settings (a dict): uri (tracking URI: sqlite:///mlflow.db, http://host:5000, file:./mlruns ...),
experiment (MLflow experiment name, default "stereo-anything"), run_name, key (the node key; default: the
output folder's name), tags, params (extra parameters besides the training configuration's).
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from stereo.errors import TrainingError


class TensorBoardTracker:
    """Scalars (loss, lr, it/s) to OUT/tb, read by `tensorboard --logdir OUT`."""

    def __init__(self, out_dir: Path):
        from torch.utils.tensorboard import SummaryWriter
        self.writer = SummaryWriter(str(Path(out_dir) / "tb"))

    def log(self, record: dict, step: int) -> None:
        for name in ("loss", "lr", "it_s"):
            if isinstance(record.get(name), (int, float)):
                self.writer.add_scalar(name, record[name], step)

    def finish(self, summary: dict) -> None:
        self.writer.close()


class MlflowTracker:
    """One MLflow run per training: parameters, loss/lr/it_s per log step, final figures, checkpoint path."""

    def __init__(self, settings: dict, out_dir: Path, params: dict):
        self.client, experiment_id = _client(settings, create=True)
        key = str(settings.get("key") or Path(out_dir).name)
        runs = self.client.search_runs([experiment_id], filter_string=f"tags.node_key = '{key}'", max_results=1)
        if runs:
            self.run_id = runs[0].info.run_id
            self.client.update_run(self.run_id, status="RUNNING")
        else:
            tags = {"node_key": key, "run_folder": str(Path(out_dir).resolve()), **(settings.get("tags") or {})}
            run = self.client.create_run(experiment_id, run_name=settings.get("run_name") or key,
                                         tags={k: str(v) for k, v in tags.items()})
            self.run_id = run.info.run_id
            flat = {**_flatten(params), **_flatten(settings.get("params") or {})}
            from mlflow.entities import Param
            self.client.log_batch(self.run_id, params=[Param(k, str(v)[:6000]) for k, v in sorted(flat.items())])

    def log(self, record: dict, step: int) -> None:
        from mlflow.entities import Metric
        stamp = int(1000 * record.get("time", 0)) or None
        metrics = [Metric(name, float(record[name]), stamp or 0, step) for name in ("loss", "lr", "it_s")
                   if isinstance(record.get(name), (int, float))]
        if metrics:
            self.client.log_batch(self.run_id, metrics=metrics)

    def finish(self, summary: dict) -> None:
        for name in ("final_loss", "train_seconds"):
            if isinstance(summary.get(name), (int, float)):
                self.client.log_metric(self.run_id, name, float(summary[name]))
        if summary.get("checkpoint"):
            path = Path(summary["checkpoint"]).resolve()
            self.client.set_tag(self.run_id, "checkpoint", path.as_uri())
        self.client.set_terminated(self.run_id, status="FINISHED" if summary.get("ok", True) else "FAILED")


def _flatten(value: Any, prefix: str = "") -> dict:
    if isinstance(value, dict):
        out = {}
        for k, v in value.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: value} if prefix else {}


def open_trackers(out_dir: Path, *, tensorboard: bool | None, mlflow: dict | None, params: dict) -> list:
    """The trackers a training writes to. tensorboard None: on when the package is installed."""
    trackers = []
    if tensorboard or tensorboard is None:
        try:
            trackers.append(TensorBoardTracker(out_dir))
        except ImportError:
            if tensorboard:
                raise TrainingError("tensorboard=True needs the tensorboard package "
                                    "(pip install -e '.[tensorboard]')") from None
    if mlflow:
        trackers.append(MlflowTracker(mlflow, out_dir, params))
    return trackers


def log_evaluation(settings: dict, model_key: str, benchmark: str, metrics: dict) -> bool:
    """Add an evaluation's mean metrics (as BENCHMARK.METRIC) to the MLflow run of the model it scored;
    False when no such run exists (the model was trained without MLflow)."""
    client, experiment_id = _client(settings, create=False)
    if experiment_id is None:
        return False
    runs = client.search_runs([experiment_id], filter_string=f"tags.node_key = '{model_key}'", max_results=1)
    if not runs:
        return False
    from mlflow.entities import Metric
    client.log_batch(runs[0].info.run_id, metrics=[
        Metric(f"{benchmark}.{name}", float(v), 0, 0) for name, v in metrics.items() if isinstance(v, (int, float))])
    return True


def _client(settings: dict, *, create: bool):
    """(MlflowClient, experiment id or None) for the settings' uri and experiment."""
    try:
        from mlflow.tracking import MlflowClient
    except ImportError:
        raise TrainingError("tracking.mlflow needs the mlflow package (pip install -e '.[mlflow]')") from None
    uri = settings.get("uri")
    if not uri:
        raise TrainingError("tracking.mlflow needs a uri, e.g. sqlite:///mlflow.db or http://host:5000")
    if str(uri).startswith(("file:", "/", ".")):
        os.environ.setdefault("MLFLOW_ALLOW_FILE_STORE", "true")   # MLflow 3 asks before using a folder store
    client = MlflowClient(tracking_uri=str(uri))
    name = settings.get("experiment") or "stereo-anything"
    found = client.get_experiment_by_name(name)
    if found is not None:
        return client, found.experiment_id
    return client, client.create_experiment(name) if create else None
