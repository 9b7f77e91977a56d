"""The whole document: the top-level keys, each section validated by its module, into an ExperimentConfig."""
from __future__ import annotations

from pathlib import Path
from typing import Any

from orchestrator.config.datasets import BENCHMARK, DATASET, check_unique_names, headline_metrics, parse_dataset
from orchestrator.config.executor import EXECUTOR, TRACKING, parse_executor, parse_tracking
from orchestrator.config.keys import Key, Section
from orchestrator.config.model import BENCHMARKS, EvaluationConfig, ExperimentConfig, PretrainConfig
from orchestrator.config.models import MODEL, MODEL_ENTRY, parse_models
from orchestrator.config.reader import Reader
from orchestrator.config.schedule import SCHEDULES, parse_schedule
from orchestrator.config.store_url import STORE, parse_store

def _protocols() -> dict:
    from stereo.protocols import list_protocols
    return list_protocols()


PRETRAIN = Section("Where the common initial model comes from: trained on a dataset, or a checkpoint file.", {
    "dataset": Key("the pre-training dataset (SceneFlow)", section=DATASET),
    "checkpoint": Key("a checkpoint file, relative to this file", "string"),
    "label": Key("the initial model's name in tables (default SF)", "string"),
    "strict": Key("false: load only the tensors of the checkpoint file (pretrain.checkpoint or a model's own) that "
                  "fit the configured model by name and shape, e.g. one with another head, and print the missing "
                  "and unexpected keys; the rest keeps the model's initialisation under the experiment's seed "
                  "(default true: every key must match)", "boolean"),
}, rules=({"oneOf": [{"required": ["dataset"]}, {"required": ["checkpoint"]}]},))

EVALUATION = Section("Evaluation settings.", {
    "save_predictions": Key("keep the predictions of these benchmarks (true: all) for the qualitative figure",
                            ("boolean", "array"), nullable=True, items=Key("a configured benchmark", "string",
                                                                            enum=BENCHMARKS)),
    "at": Key("fractions of its schedule at which a fine-tune or mix is also evaluated (learning curves, "
              "rank --budget)", "array", nullable=True,
              items=Key("a fraction in (0, 1]", "number", schema={"exclusiveMinimum": 0, "maximum": 1})),
})

TOP = Section("An experiment of orchestrate (experiments.yaml): models, datasets, benchmarks, schedules.", {
    "experiment": Key("the experiment's name (its results in the store are found by it)", "string", required=True),
    "description": Key("one line about the experiment", "string", nullable=True),
    "model": Key("the model (or give models: a list)", section=MODEL),
    "models": Key("several models: the first ranks the datasets, each gets its baseline and mixes", "array",
                  items=MODEL_ENTRY, schema={"minItems": 1}),
    "pretrain": Key("the common initial model", section=PRETRAIN, required=True),
    "train": Key("the training datasets to rank", "array", required=True, items=DATASET,
                 schema={"minItems": 1}),
    "benchmarks": Key("the zero-shot benchmarks, each at most once", "array", required=True, items=BENCHMARK,
                      schema={"minItems": 1}),
    "schedule": Key("training schedules per node kind", section=SCHEDULES, required=True),
    "protocol": Key("the evaluation protocol (masks, padding, headline metrics)", "string", enum=_protocols),
    "seed": Key("the seed of every run", "integer", schema={"minimum": 0}),
    "replicates": Key("train each fine-tune N times with derived seeds (replicate 0 keeps the seed and its key); "
                      "the ranking uses each dataset's mean over them and rank prints the noise ceiling",
                      "integer", schema={"minimum": 1}),
    "revision": Key("change to recompute everything on purpose (every node's key includes it)",
                    ("integer", "string")),
    "executor": Key("where nodes run", section=EXECUTOR, nullable=True),
    "evaluation": Key("evaluation settings", section=EVALUATION, nullable=True),
    "store": Key("the result store: a URL, or {url | url_file, retry_seconds} (default: "
                 "RESULTS/experiments.db; $STEREO_STORE_URL and --store override)", "string", section=STORE,
                 nullable=True),
    "results": Key("the results folder (store, run folders, reports), relative to this file", "string",
                   nullable=True),
    "tracking": Key("TensorBoard / MLflow reporting", section=TRACKING, nullable=True),
}, rules=({"oneOf": [{"required": ["model"]}, {"required": ["models"]}]},
          {"if": {"properties": {"pretrain": {"required": ["dataset"]}}, "required": ["pretrain"]},
           "then": {"properties": {"schedule": {"required": ["pretrain"]}}}}))


def parse_config(data: Any, *, source: str, lines: dict | None = None, base_dir: Path | None = None,
                 path: Path | None = None) -> ExperimentConfig:
    """Validate loaded YAML data into an ExperimentConfig (locations from `lines` when known)."""
    r = Reader(source, lines or {}, base_dir or Path.cwd())
    top = r.section(data, (), TOP)
    pre = r.section(top["pretrain"], ("pretrain",), PRETRAIN)
    models = parse_models(r, top, pretrain_checkpoint=pre.get("checkpoint") is not None)
    if (pre.get("dataset") is None) == (pre.get("checkpoint") is None):
        r.fail(("pretrain",), "give exactly one of pretrain.dataset (train it) or pretrain.checkpoint (a file)")
    pretrain = PretrainConfig(
        dataset=None if pre.get("dataset") is None else parse_dataset(r, pre["dataset"], ("pretrain", "dataset"),
                                                                      benchmark=False),
        checkpoint=None if pre.get("checkpoint") is None else r.path(pre["checkpoint"], ("pretrain", "checkpoint")),
        label=r.string(pre.get("label", "SF"), ("pretrain", "label")),
        strict=r.boolean(pre.get("strict", True), ("pretrain", "strict")))
    if not pretrain.strict and pretrain.checkpoint is None and all(m.pretrain_checkpoint is None for m in models):
        r.fail(("pretrain", "strict"), "strict: false applies to a checkpoint file (pretrain.checkpoint or "
                                       "models[i].pretrain.checkpoint); pretrain.dataset trains from scratch")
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
    sched_in = r.mapping(top["schedule"], ("schedule",), SCHEDULES.allowed,
                         required=SCHEDULES.required + (("pretrain",) if pretrain.dataset else ()))
    schedules = {k: parse_schedule(r, v, ("schedule", k), k) for k, v in sched_in.items() if v is not None}
    ev = r.section(top.get("evaluation"), ("evaluation",), EVALUATION)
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
        replicates=r.integer(top.get("replicates", 1), ("replicates",), minimum=1),
        executor=parse_executor(r, top.get("executor"), ("executor",)),
        evaluation=EvaluationConfig(tuple(save), tuple(sorted({float(f) for f in at}))), tracking=tracking,
        store_url=store_url, store_retry_seconds=store_retry,
        results_dir=r.path(results, ("results",)) if results else Path("results"),
        path=path, raw=data)


