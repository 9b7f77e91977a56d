"""The whole document: the top-level keys, each section validated by its module, into an ExperimentConfig."""
from __future__ import annotations

from pathlib import Path
from typing import Any

from orchestrator.config.datasets import check_unique_names, headline_metrics, parse_dataset
from orchestrator.config.executor import parse_executor, parse_tracking
from orchestrator.config.model import EvaluationConfig, ExperimentConfig, PretrainConfig
from orchestrator.config.models import parse_models
from orchestrator.config.reader import Reader
from orchestrator.config.schedule import parse_schedule
from orchestrator.config.store_url import parse_store

TOP_KEYS = ("experiment", "description", "model", "models", "pretrain", "train", "benchmarks", "schedule", "protocol",
            "seed", "revision", "executor", "evaluation", "store", "results", "tracking")


def parse_config(data: Any, *, source: str, lines: dict | None = None, base_dir: Path | None = None,
                 path: Path | None = None) -> ExperimentConfig:
    """Validate loaded YAML data into an ExperimentConfig (locations from `lines` when known)."""
    r = Reader(source, lines or {}, base_dir or Path.cwd())
    top = r.mapping(data, (), TOP_KEYS, required=("experiment", "pretrain", "train", "benchmarks", "schedule"))
    pre = r.mapping(top["pretrain"], ("pretrain",), ("dataset", "checkpoint", "label"))
    models = parse_models(r, top, pretrain_checkpoint=pre.get("checkpoint") is not None)
    if (pre.get("dataset") is None) == (pre.get("checkpoint") is None):
        r.fail(("pretrain",), "give exactly one of pretrain.dataset (train it) or pretrain.checkpoint (a file)")
    pretrain = PretrainConfig(
        dataset=None if pre.get("dataset") is None else parse_dataset(r, pre["dataset"], ("pretrain", "dataset"),
                                                                      benchmark=False),
        checkpoint=None if pre.get("checkpoint") is None else r.path(pre["checkpoint"], ("pretrain", "checkpoint")),
        label=r.string(pre.get("label", "SF"), ("pretrain", "label")))
    train_list = r.typed(top["train"], ("train",), list, "a list of datasets")
    train = tuple(parse_dataset(r, d, ("train", i), benchmark=False) for i, d in enumerate(train_list))
    bench_list = r.typed(top["benchmarks"], ("benchmarks",), list, "a list of benchmarks")
    benchmarks = tuple(parse_dataset(r, d, ("benchmarks", i), benchmark=True) for i, d in enumerate(bench_list))
    if not train:
        r.fail(("train",), "no training datasets")
    if not benchmarks:
        r.fail(("benchmarks",), "no benchmarks")
    check_unique_names(r, pretrain, train, benchmarks)
    bench_ids = [b.benchmark for b in benchmarks]
    if len(set(bench_ids)) != len(bench_ids):
        r.fail(("benchmarks",), f"a benchmark is listed twice: {bench_ids}")
    sched_in = r.mapping(top["schedule"], ("schedule",), ("pretrain", "finetune", "mix"),
                         required=("finetune", "mix") + (("pretrain",) if pretrain.dataset else ()))
    schedules = {k: parse_schedule(r, v, ("schedule", k), k) for k, v in sched_in.items() if v is not None}
    ev = r.mapping(top.get("evaluation"), ("evaluation",), ("save_predictions", "at"))
    at = ev.get("at") or []
    if not (isinstance(at, list) and all(isinstance(f, (int, float)) and not isinstance(f, bool) and 0 < f <= 1
                                         for f in at)):
        r.fail(("evaluation", "at"), f"expected a list of fractions of the schedule in (0, 1], got {at!r}")
    save = ev.get("save_predictions") or []
    if save is True:
        save = list(bench_ids)
    if not (isinstance(save, list) and all(s in bench_ids for s in save)):
        r.fail(("evaluation", "save_predictions"), f"expected true or a list of configured benchmarks {bench_ids}")
    store_url, store_retry = parse_store(r, top.get("store"))
    revision = top.get("revision", 0)
    r.typed(revision, ("revision",), (int, str), "an integer or a string")
    protocol = r.string(top.get("protocol", "stereo-anything"), ("protocol",))
    benchmarks = headline_metrics(r, protocol, benchmarks)
    results = top.get("results")
    tracking = parse_tracking(r, top.get("tracking"), ("tracking",))
    return ExperimentConfig(
        name=r.string(top["experiment"], ("experiment",)),
        description=r.string(top.get("description") or "", ("description",)),
        model=models[0], models=models, pretrain=pretrain, train=train, benchmarks=benchmarks, schedules=schedules,
        protocol=protocol, seed=r.integer(top.get("seed", 0), ("seed",), minimum=0), revision=revision,
        executor=parse_executor(r, top.get("executor"), ("executor",)),
        evaluation=EvaluationConfig(tuple(save), tuple(sorted({float(f) for f in at}))), tracking=tracking,
        store_url=store_url, store_retry_seconds=store_retry,
        results_dir=r.path(results, ("results",)) if results else Path("results"),
        path=path, raw=data)


