"""The experiment configuration: `experiments.yaml` validated into typed, frozen objects.

Why a hand-written validator: every mistake must name the YAML line and the key path (`train[3].root`, line 42),
and unknown keys must be rejected (a typo such as `iter:` would otherwise silently train with the default).
The YAML is read with `yaml.safe_load` semantics; the composed node tree supplies the line numbers.
"""
from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping

import yaml

from stereo.errors import StereoError

BENCHMARKS = ("kitti12", "kitti15", "middlebury", "eth3d")
HEADLINE_METRIC = {"kitti12": "d1", "kitti15": "d1", "middlebury": "bad2", "eth3d": "bad1"}
METRICS = ("epe", "d1", "bad1", "bad2", "bad3")
OPTION_KEYS = {"pass": "pass_", "pass_": "pass_", "resolution": "resolution", "split": "split", "subset": "subset",
               "decoder": "decoder", "scale": "scale", "params": "params"}
DEFAULT_CONFIG = "experiments.yaml"
DEMO_CONFIG = "demo.yaml"


class ConfigError(StereoError):
    """A configuration mistake, located by file, line and key path."""

    def __init__(self, message: str, *, source: str | None = None, line: int | None = None, key: str | None = None):
        where = source or "configuration"
        if line is not None:
            where += f", line {line}"
        if key:
            where += f", key {key}"
        self.source, self.line, self.key = source, line, key
        super().__init__(f"{where}: {message}")


# ---------------------------------------------------------------------------------------------- typed objects

@dataclass(frozen=True)
class DatasetConfig:
    """One dataset: training set, pretraining set or benchmark (then `benchmark` and `metric` are set)."""

    name: str
    label: str
    format: str
    root: Path
    options: Mapping[str, Any] = field(default_factory=dict)   # DatasetOptions field names (pass_, resolution, ...)
    metadata: Mapping[str, Any] = field(default_factory=dict)  # descriptive columns for the report
    benchmark: str | None = None
    metric: str | None = None
    synth: Mapping[str, Any] | None = None                     # a pseudo-stereo source synthesised by a plan node
    fingerprint: str = "stat"                                  # stat (path, size, mtime) | content (file bytes)
    line: int | None = None
    key: str = ""                                              # where it is configured: train[2], pretrain.dataset
    all_pixels: bool = False                                   # benchmark: score every GT pixel where masks lack

    def build(self, **option_fields):
        """The dataset's loader (`StereoDataset`); `option_fields` override the configured options."""
        from stereo.datasets import build_dataset
        options = {**self.option_fields(), **option_fields}
        return build_dataset(self.format, self.root, name=self.name, **options)

    def option_fields(self) -> dict:
        """Configured options as `DatasetOptions` keyword arguments (split as a Path)."""
        out = dict(self.options)
        if out.get("split") is not None:
            out["split"] = Path(out["split"])
        return out

    def to_spec(self) -> dict:
        """Plain data describing the dataset, as jobs receive it."""
        return {"name": self.name, "label": self.label, "format": self.format, "root": str(self.root),
                "options": {k: (str(v) if isinstance(v, Path) else v) for k, v in self.options.items()},
                "benchmark": self.benchmark, "synth": dict(self.synth) if self.synth else None}


@dataclass(frozen=True)
class ModelConfig:
    """The model to fine-tune: a registered name (or `target` import path) with arguments, or an external trainer
    given as command templates (`train_command`, `predict_command`: argument lists with {placeholders})."""

    name: str
    args: Mapping[str, Any] = field(default_factory=dict)
    target: str | None = None
    train_command: tuple[str, ...] | None = None
    predict_command: tuple[str, ...] | None = None
    decoder: str | None = None          # how an external predict_command's outputs are read (default pfm)
    label: str | None = None            # short name in tables and node names (default: name); not in any key
    pretrain_checkpoint: Path | None = None   # this model's own SceneFlow checkpoint (instead of pretrain:)

    @property
    def external(self) -> bool:
        return self.train_command is not None

    @property
    def display(self) -> str:
        """The model's name in tables, node names and `--json` output."""
        return self.label or self.name

    def to_spec(self) -> dict:
        return {"name": self.name, "args": dict(self.args), "target": self.target,
                "train_command": list(self.train_command) if self.train_command else None,
                "predict_command": list(self.predict_command) if self.predict_command else None,
                "decoder": self.decoder}


#: Gradient clipping per schedule when none is configured (the released configs): by value 0.1 for SceneFlow
#: pre-training and the mixes, by norm 1.0 for single-dataset fine-tunes. (mode, threshold).
DEFAULT_CLIP = {"pretrain": ("value", 0.1), "finetune": ("norm", 1.0), "mix": ("value", 0.1)}
#: `stereo.train.TrainConfig`'s own clipping defaults: a schedule that matches them adds nothing to its spec
#: (so the keys of runs made before clipping was configurable stay the same).
TRAINER_CLIP = ("value", 0.1)
CLIP_MODES = ("value", "norm", "none")


@dataclass(frozen=True)
class ScheduleConfig:
    """One training schedule (iterations and the trainer arguments that differ from the paper's defaults).
    `clip`: (mode, threshold) of gradient clipping, mode value | norm | none; None leaves it to `args`."""

    iters: int
    batch_size: int = 16
    lr: float | None = None
    crop: tuple[int, int] | None = None
    checkpoint_every: int | None = None
    args: Mapping[str, Any] = field(default_factory=dict)   # any other `stereo.train.TrainConfig` field
    clip: tuple[str, float | None] | None = None

    def to_spec(self) -> dict:
        out = {"iters": self.iters, "batch_size": self.batch_size}
        if self.lr is not None:
            out["lr"] = self.lr
        if self.crop is not None:
            out["crop"] = list(self.crop)
        if self.checkpoint_every is not None:
            out["checkpoint_every"] = self.checkpoint_every
        out.update(self.args)
        if self.clip is not None and self.clip != TRAINER_CLIP:
            mode, limit = self.clip
            out["clip_mode"] = mode
            if mode != "none":
                out["clip_value" if mode == "value" else "max_norm"] = limit
        return out


@dataclass(frozen=True)
class PretrainConfig:
    """Where the common initial model comes from: trained on `dataset`, or a given `checkpoint` file."""

    dataset: DatasetConfig | None = None
    checkpoint: Path | None = None
    label: str = "SF"


@dataclass(frozen=True)
class ExecutorConfig:
    """Where nodes run. `gpus` per run (0: CPU); `slots`: concurrent CPU runs; `threads`: torch threads per run;
    `lease_seconds`: how long a claim lives without a heartbeat (below it: `heartbeat_seconds`);
    `max_attempts`: how often a node whose job vanished (killed, fork server dead, lost by Slurm) is started in
    all, each time from its last checkpoint; `slurm`: options for the Slurm executor."""

    kind: str = "local"
    gpus: int = 1
    slots: int | None = None
    threads: int | None = None
    lease_seconds: float = 60.0
    heartbeat_seconds: float | None = None
    max_attempts: int = 3
    slurm: Mapping[str, Any] = field(default_factory=dict)

    @property
    def heartbeat(self) -> float:
        return self.heartbeat_seconds if self.heartbeat_seconds else max(0.05, self.lease_seconds / 4)


@dataclass(frozen=True)
class EvaluationConfig:
    """Evaluation settings: which benchmarks keep their predictions (for the qualitative figure), and at which
    fractions of its schedule a fine-tune or mix is also evaluated (learning curves, `rank --budget halving`)."""

    save_predictions: tuple[str, ...] = ()
    at: tuple[float, ...] = ()


@dataclass(frozen=True)
class TrackingConfig:
    """Where trainings report besides their log.jsonl (runtime-only: never part of a node's key).
    tensorboard None: on when the tensorboard package is installed. mlflow: {uri, experiment} or None."""

    tensorboard: bool | None = None
    mlflow: Mapping[str, Any] | None = None

    def to_spec(self) -> dict:
        return {"tensorboard": self.tensorboard, "mlflow": dict(self.mlflow) if self.mlflow else None}


@dataclass(frozen=True)
class ExperimentConfig:
    """The validated experiment. `models` lists every configured model (`model:` spells a list of one); `model`
    is the first, the ranking model: `rank` fine-tunes it per training dataset, every model gets its baseline
    and its mixes (the paper ranks with NMRF-SwinT and trains the best mix for each model of its ablation)."""

    name: str
    model: ModelConfig
    pretrain: PretrainConfig
    train: tuple[DatasetConfig, ...]
    benchmarks: tuple[DatasetConfig, ...]
    schedules: Mapping[str, ScheduleConfig]
    protocol: str = "stereo-anything"
    seed: int = 0
    revision: int | str = 0
    executor: ExecutorConfig = field(default_factory=ExecutorConfig)
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    store_url: str | None = None
    store_retry_seconds: float = 60.0
    results_dir: Path = Path("results")
    description: str = ""
    path: Path | None = None
    raw: Mapping[str, Any] = field(default_factory=dict, repr=False)
    # dataset fingerprints taken while this configuration is in use, by dataset identity (orchestrator.planning.plan)
    fingerprints: dict = field(default_factory=dict, repr=False, compare=False)
    models: tuple[ModelConfig, ...] = ()
    lines: Mapping = field(default_factory=dict, repr=False, compare=False)  # key path tuple -> YAML line

    def __post_init__(self):
        if not self.models:
            object.__setattr__(self, "models", (self.model,))

    @property
    def multi_model(self) -> bool:
        """Several models: node names and row labels then carry the model's label."""
        return len(self.models) > 1

    def fail(self, path: tuple, message: str):
        """Raise a ConfigError located at a key path of this configuration (its YAML line when known)."""
        raise ConfigError(message, source=str(self.path or "configuration"), line=_line_of(self.lines, path),
                          key=_fmt(path))

    def all_datasets(self) -> list[DatasetConfig]:
        out = [self.pretrain.dataset] if self.pretrain.dataset else []
        return out + list(self.train) + list(self.benchmarks)

    def dataset(self, name: str) -> DatasetConfig:
        """A configured dataset by name or label (case-insensitive)."""
        for ds in self.all_datasets():
            if name in (ds.name, ds.label) or name.lower() in (ds.name.lower(), ds.label.lower()):
                return ds
        known = ", ".join(d.name for d in self.all_datasets())
        raise ConfigError(f"no dataset named {name!r}; configured: {known}", source=str(self.path or "configuration"))

    def benchmark(self, benchmark_id: str) -> DatasetConfig:
        for ds in self.benchmarks:
            if ds.benchmark == benchmark_id or ds.name == benchmark_id:
                return ds
        raise ConfigError(f"no benchmark {benchmark_id!r} configured", source=str(self.path or "configuration"))

    def schedule(self, kind: str) -> ScheduleConfig:
        try:
            return self.schedules[kind]
        except KeyError:
            raise ConfigError(f"no schedule.{kind} block", source=str(self.path), key=f"schedule.{kind}") from None

    def check_roots(self, datasets: Iterable[DatasetConfig] | None = None) -> None:
        """Reject datasets whose root does not exist, every one at once, each under its key path and line
        (called by the commands that read the data, before anything is fingerprinted or started)."""
        missing = [ds for ds in (self.all_datasets() if datasets is None else datasets)
                   if not ds.synth and not ds.root.exists()]  # a pseudo-stereo source is written by its synth node
        if not missing:
            return
        where = [f"{ds.key or ds.name}.root" + (f" (line {_line_of(self.lines, key_path(ds.key, 'root'))})"
                                                if ds.key else "") + f": {ds.root}" for ds in missing]
        if len(missing) == 1:
            ds = missing[0]
            raise ConfigError(f"dataset {ds.name!r}: root {ds.root} does not exist", source=str(self.path),
                              line=_line_of(self.lines, key_path(ds.key, "root")) if ds.key else ds.line,
                              key=f"{ds.key or ds.name}.root")
        raise ConfigError(f"{len(missing)} dataset roots do not exist: " + "; ".join(where), source=str(self.path))

    @property
    def store(self) -> str:
        """The store URL to connect to (with its password: never print it, use `store_display`)."""
        return self.store_url or f"sqlite:///{(self.results_dir / 'experiments.db').resolve()}"

    @property
    def store_display(self) -> str:
        """The store URL as messages and outputs show it (password masked)."""
        from orchestrator.secrets import mask_url
        return mask_url(self.store)

    @property
    def runs_dir(self) -> Path:
        return self.results_dir / "runs"


# ---------------------------------------------------------------------------------------------- YAML with lines

def _line_map(node, path: tuple = (), out: dict | None = None) -> dict:
    """Map each key path (tuple of keys / indices) to its 1-based line in the YAML text."""
    out = {} if out is None else out
    out.setdefault(path, node.start_mark.line + 1)
    if isinstance(node, yaml.MappingNode):
        for key_node, value_node in node.value:
            key = key_node.value
            out[path + (key,)] = key_node.start_mark.line + 1
            _line_map(value_node, path + (key,), out)
            out[path + (key,)] = key_node.start_mark.line + 1
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            _line_map(item, path + (i,), out)
    return out


def _fmt(path: tuple) -> str:
    s = ""
    for p in path:
        s += f"[{p}]" if isinstance(p, int) else (f".{p}" if s else str(p))
    return s or "(top level)"


def key_path(key: str, *more) -> tuple:
    """The key path tuple of a `_fmt` string (`train[2]` -> ("train", 2)), with `more` appended."""
    out: list = []
    for part in key.replace("[", ".[").split("."):
        if part.startswith("["):
            out.append(int(part[1:-1]))
        elif part:
            out.append(part)
    return tuple(out) + more


def _line_of(lines: Mapping, path: tuple) -> int | None:
    while path not in lines and path:
        path = path[:-1]
    return lines.get(path)


class _Reader:
    """Walks the loaded data with the line map, raising ConfigError with locations."""

    def __init__(self, source: str, lines: dict, base_dir: Path):
        self.source, self.lines, self.base_dir = source, lines, base_dir

    def line(self, path: tuple) -> int | None:
        return _line_of(self.lines, path)

    def fail(self, path: tuple, message: str):
        raise ConfigError(message, source=self.source, line=self.line(path), key=_fmt(path))

    def mapping(self, value, path, allowed: Iterable[str], required: Iterable[str] = ()) -> dict:
        if value is None:
            value = {}
        if not isinstance(value, dict):
            self.fail(path, f"expected a mapping, got {type(value).__name__}")
        allowed = set(allowed)
        for key in value:
            if key not in allowed:
                self.fail(path + (key,), f"unknown key {key!r}; allowed here: {', '.join(sorted(allowed))}")
        for key in required:
            if value.get(key) is None:
                self.fail(path + (key,) if key in value else path, f"missing value for {key!r}")
        return value

    def typed(self, value, path, types, what: str):
        if isinstance(value, bool) and bool not in (types if isinstance(types, tuple) else (types,)):
            self.fail(path, f"expected {what}, got {value!r}")
        if not isinstance(value, types):
            self.fail(path, f"expected {what}, got {type(value).__name__} {value!r}")
        return value

    def string(self, value, path):
        return self.typed(value, path, str, "a string")

    def integer(self, value, path, minimum: int | None = None):
        v = self.typed(value, path, int, "an integer")
        if minimum is not None and v < minimum:
            self.fail(path, f"must be at least {minimum}, got {v}")
        return v

    def number(self, value, path, positive: bool = False):
        v = float(self.typed(value, path, (int, float), "a number"))
        if positive and not v > 0:
            self.fail(path, f"must be positive, got {v}")
        return v

    def boolean(self, value, path):
        return self.typed(value, path, bool, "true or false")

    def path(self, value, path) -> Path:
        p = Path(os.path.expanduser(self.string(value, path)))
        return p if p.is_absolute() else (self.base_dir / p)

    def command(self, value, path) -> tuple[str, ...]:
        import shlex
        if isinstance(value, str):
            try:
                parts = shlex.split(value)
            except ValueError as exc:
                self.fail(path, f"cannot split the command: {exc}")
        elif isinstance(value, list) and all(isinstance(v, (str, int, float)) for v in value):
            parts = [str(v) for v in value]
        else:
            self.fail(path, "expected a command: a list of arguments or one string (split like a shell, never run "
                            "by one)")
        if not parts:
            self.fail(path, "empty command")
        return tuple(parts)


_DATASET_KEYS = ("name", "label", "format", "root", "options", "metadata", "benchmark", "metric", "synth",
                 "fingerprint", "all_pixels")
FINGERPRINT_MODES = ("stat", "content")


def _dataset(r: _Reader, value, path, *, benchmark: bool) -> DatasetConfig:
    allowed = _DATASET_KEYS if benchmark else tuple(k for k in _DATASET_KEYS
                                                    if k not in ("benchmark", "metric", "all_pixels"))
    v = r.mapping(value, path, allowed, required=("name", "format") + (("benchmark",) if benchmark else ()))
    name = r.string(v["name"], path + ("name",))
    label = r.string(v.get("label") or name, path + ("label",))
    fmt = r.string(v["format"], path + ("format",))
    synth = v.get("synth")
    if synth is not None:  # arguments of stereo.pseudo.synthesize; its folders are relative to this file
        from stereo.pseudo.synth import SYNTH_KEYS
        synth = dict(r.mapping(synth, path + ("synth",), allowed=SYNTH_KEYS))
        for key in ("images_dir", "depth_dir"):
            if synth.get(key) is not None:
                synth[key] = str(r.path(synth[key], path + ("synth", key)))
    if v.get("root") is None:
        if synth is None:
            r.fail(path + ("root",) if "root" in v else path, f"dataset {name!r}: missing value for 'root'")
        root = None
    else:
        root = r.path(v["root"], path + ("root",))
    opts_in = r.mapping(v.get("options"), path + ("options",), allowed=OPTION_KEYS)
    options: dict[str, Any] = {}
    for key, val in opts_in.items():
        p = path + ("options", key)
        field_name = OPTION_KEYS[key]
        if field_name == "pass_":
            if val not in ("clean", "final"):
                r.fail(p, f"expected 'clean' or 'final', got {val!r}")
        elif field_name == "resolution":
            if val not in ("Q", "H", "F"):
                r.fail(p, f"expected Q, H or F, got {val!r}")
        elif field_name == "split":
            val = str(r.path(val, p))
        elif field_name == "subset":
            r.boolean(val, p)
        elif field_name == "decoder":
            r.string(val, p)
        elif field_name == "scale":
            val = r.number(val, p, positive=True)
        elif field_name == "params":
            r.typed(val, p, dict, "a mapping")
        options[field_name] = val
    metadata = r.typed(v.get("metadata") or {}, path + ("metadata",), dict, "a mapping")
    bench = metric = None
    if benchmark:
        bench = r.string(v["benchmark"], path + ("benchmark",))
        if bench not in BENCHMARKS:
            r.fail(path + ("benchmark",), f"unknown benchmark {bench!r}; known: {', '.join(BENCHMARKS)}")
        if v.get("metric") is not None:  # default: the protocol's headline (filled in by parse_config)
            metric = r.string(v["metric"], path + ("metric",))
            if metric not in METRICS:
                r.fail(path + ("metric",), f"unknown metric {metric!r}; known: {', '.join(METRICS)}")
    if root is None:
        root = r.base_dir / "data" / "pseudo" / name
    mode = r.string(v.get("fingerprint") or "stat", path + ("fingerprint",))
    if mode not in FINGERPRINT_MODES:
        r.fail(path + ("fingerprint",), f"expected {' or '.join(FINGERPRINT_MODES)}, got {mode!r} (content: hash "
                                        f"every file's bytes, for file systems that do not keep mtimes)")
    return DatasetConfig(name=name, label=label, format=fmt, root=root, options=options, metadata=dict(metadata),
                         benchmark=bench, metric=metric, synth=dict(synth) if synth else None, fingerprint=mode,
                         line=r.line(path), key=_fmt(path),
                         all_pixels=r.boolean(v.get("all_pixels", False), path + ("all_pixels",)))


_SCHEDULE_KEYS = ("iters", "batch_size", "lr", "crop", "checkpoint_every", "args", "clip")


def _clip(r: _Reader, v: dict, path, kind: str, args: dict) -> tuple[str, float | None] | None:
    """The schedule's clipping: `clip: {mode: value|norm|none, max: X}`, else the kind's default (unless
    `args` sets the trainer's clip fields itself)."""
    given = v.get("clip")
    if given is None:
        if {"clip_mode", "clip_value", "max_norm"} & set(args):
            return None
        return DEFAULT_CLIP.get(kind)
    if {"clip_mode", "clip_value", "max_norm"} & set(args):
        r.fail(path + ("clip",), "give clipping either as clip or as args.clip_mode/clip_value/max_norm, not both")
    c = r.mapping(given, path + ("clip",), ("mode", "max"), required=("mode",))
    mode = r.string(c["mode"], path + ("clip", "mode"))
    if mode not in CLIP_MODES:
        r.fail(path + ("clip", "mode"), f"expected one of {', '.join(CLIP_MODES)}, got {mode!r}")
    if mode == "none":
        if c.get("max") is not None:
            r.fail(path + ("clip", "max"), "mode none takes no max")
        return ("none", None)
    default = 0.1 if mode == "value" else 1.0
    return (mode, default if c.get("max") is None else r.number(c["max"], path + ("clip", "max"), positive=True))


def _schedule(r: _Reader, value, path, kind: str = "") -> ScheduleConfig:
    v = r.mapping(value, path, _SCHEDULE_KEYS, required=("iters",))
    args = _schedule_args(r, v.get("args"), path + ("args",))
    crop = v.get("crop")
    if crop is not None:
        if not (isinstance(crop, list) and len(crop) == 2 and all(isinstance(c, int) and not isinstance(c, bool)
                                                                  and c > 0 for c in crop)):
            r.fail(path + ("crop",), f"expected [height, width] in pixels, got {crop!r}")
        crop = (crop[0], crop[1])
    return ScheduleConfig(
        iters=r.integer(v["iters"], path + ("iters",), minimum=1),
        batch_size=r.integer(v.get("batch_size", 16), path + ("batch_size",), minimum=1),
        lr=None if v.get("lr") is None else r.number(v["lr"], path + ("lr",), positive=True),
        crop=crop,
        checkpoint_every=None if v.get("checkpoint_every") is None else
        r.integer(v["checkpoint_every"], path + ("checkpoint_every",), minimum=1),
        args=args, clip=_clip(r, v, path, kind, args))



# training options the orchestrator sets itself, and those the schedule block has its own key for
RESERVED_ARGS = {"seed": "the top-level seed", "model": "model.name", "model_args": "model.args",
                 "init": "the pretrained model (pretrain)"}
SCHEDULE_OWN_KEYS = ("iters", "batch_size", "lr", "crop", "checkpoint_every")


def _schedule_args(r: _Reader, value, path) -> dict:
    args = dict(r.typed(value or {}, path, dict, "a mapping"))
    for key in args:
        if key in RESERVED_ARGS:
            r.fail(path + (key,), f"{key!r} is set by the orchestrator from {RESERVED_ARGS[key]}, not per schedule")
        if key in SCHEDULE_OWN_KEYS:
            r.fail(path + (key,), f"{key!r} is a key of the schedule itself: write {_fmt(path[:-1] + (key,))}, "
                                  f"not {_fmt(path + (key,))}")
    return args


_MODEL_KEYS = ("name", "args", "target", "train_command", "predict_command", "decoder", "label")


def _model(r: _Reader, value, path, *, entry: bool = False) -> ModelConfig:
    """A `model:` block, or (`entry`) one item of `models:`, which may also name its own pretrain checkpoint."""
    v = r.mapping(value, path, _MODEL_KEYS + (("pretrain",) if entry else ()), required=("name",))
    checkpoint = None
    if v.get("pretrain") is not None:
        pre = r.mapping(v["pretrain"], path + ("pretrain",), ("checkpoint",), required=("checkpoint",))
        checkpoint = r.path(pre["checkpoint"], path + ("pretrain", "checkpoint"))
    train_cmd = None if v.get("train_command") is None else r.command(v["train_command"], path + ("train_command",))
    pred_cmd = None if v.get("predict_command") is None else r.command(v["predict_command"],
                                                                        path + ("predict_command",))
    if (train_cmd is None) != (pred_cmd is None):
        r.fail(path, "an external model needs both train_command and predict_command")
    return ModelConfig(name=r.string(v["name"], path + ("name",)),
                       args=dict(r.typed(v.get("args") or {}, path + ("args",), dict, "a mapping")),
                       target=None if v.get("target") is None else r.string(v["target"], path + ("target",)),
                       train_command=train_cmd, predict_command=pred_cmd,
                       decoder=None if v.get("decoder") is None else r.string(v["decoder"], path + ("decoder",)),
                       label=None if v.get("label") is None else r.string(v["label"], path + ("label",)),
                       pretrain_checkpoint=checkpoint)


def _models(r: _Reader, top: dict, pretrain_checkpoint: bool) -> tuple[ModelConfig, ...]:
    """`model:` (one) or `models:` (a list, the first is the ranking model); labels unique, no model twice."""
    if ("model" in top) == ("models" in top):
        r.fail((), "give exactly one of model: (one model) or models: (a list of models)")
    if "model" in top:
        return (_model(r, top["model"], ("model",)),)
    items = r.typed(top["models"], ("models",), list, "a list of models")
    if not items:
        r.fail(("models",), "no models")
    models = tuple(_model(r, m, ("models", i), entry=True) for i, m in enumerate(items))
    seen: dict[str, int] = {}
    for i, m in enumerate(models):
        ident = m.display.lower()
        if ident in seen:
            r.fail(("models", i, "label"), f"model label {m.display!r} used twice (models[{seen[ident]}]); give "
                                           "each entry its own label")
        seen[ident] = i
        for j, other in enumerate(models[:i]):
            if other.to_spec() == m.to_spec() and other.pretrain_checkpoint == m.pretrain_checkpoint:
                r.fail(("models", i), f"models[{i}] is the same model as models[{j}] (same name, arguments and "
                                      "pretrain): its runs would be the same nodes")
        if pretrain_checkpoint and len(models) > 1 and m.pretrain_checkpoint is None:
            r.fail(("models", i), f"model {m.display!r}: pretrain.checkpoint is one model's file; with several "
                                  f"models give each its own models[{i}].pretrain.checkpoint (or train them all "
                                  "from pretrain.dataset)")
    return models


def _executor(r: _Reader, value, path) -> ExecutorConfig:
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
        slurm=_slurm_options(r, v.get("slurm"), path + ("slurm",)))



def _slurm_options(r: _Reader, value, path) -> dict:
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


def _headline_metrics(r: _Reader, protocol: str, benchmarks) -> tuple[DatasetConfig, ...]:
    """Check the protocol and give each benchmark without a `metric` the protocol's headline metric (the `igev`
    protocol's KITTI headline is its own >3 px rule, bad3)."""
    from stereo.protocols import get_protocol
    try:
        rules = get_protocol(protocol)
    except StereoError as exc:
        r.fail(("protocol",), str(exc))
    return tuple(b if b.metric else dataclasses.replace(b, metric=rules.headline(b.benchmark)) for b in benchmarks)


def _unique_names(r: _Reader, pretrain: PretrainConfig, train, benchmarks) -> None:
    """Names and labels are unique across pretrain, train and benchmarks (case-insensitive): a name picks one
    dataset everywhere (`--set train.X...`, mixes built from a ranking), so a training set named like the
    pretraining set would otherwise be silently replaced by it."""
    entries = ([(("pretrain", "dataset"), pretrain.dataset)] if pretrain.dataset else []) + \
        [(("train", i), d) for i, d in enumerate(train)] + [(("benchmarks", i), d) for i, d in enumerate(benchmarks)]
    seen: dict[str, tuple] = {}
    for where, ds in entries:
        for ident in {ds.name.lower(), ds.label.lower()}:
            if ident in seen and seen[ident] != where:
                first = seen[ident]
                r.fail(where + ("name",), f"dataset name or label {ident!r} is already used by {_fmt(first)} "
                                          f"(line {r.line(first)}); names are unique across pretrain, train "
                                          f"and benchmarks")
            seen[ident] = where


STORE_URL_ENV = "STEREO_STORE_URL"


def _store(r: _Reader, store) -> tuple[str | None, float]:
    """`store: URL` or `store: {url | url_file, retry_seconds}` → (URL or None, retry seconds). A password
    is best kept out of the configuration: in the file `url_file` names, or in $STEREO_STORE_URL."""
    from orchestrator.secrets import register_url
    if store is None or isinstance(store, str):
        url = None if store is None else r.string(store, ("store",))
        register_url(url)
        return url, 60.0
    v = r.mapping(store, ("store",), ("url", "url_file", "retry_seconds"))
    if v.get("url") is not None and v.get("url_file") is not None:
        r.fail(("store",), "give store.url or store.url_file, not both")
    url = None if v.get("url") is None else r.string(v["url"], ("store", "url"))
    if v.get("url_file") is not None:
        where = r.path(v["url_file"], ("store", "url_file"))
        try:
            url = where.read_text().strip()
        except OSError as exc:
            r.fail(("store", "url_file"), f"cannot read {where}: {exc.strerror or exc}")
        if not url:
            r.fail(("store", "url_file"), f"{where} is empty (it should hold the store URL)")
    register_url(url)
    retry = r.number(v.get("retry_seconds", 60.0), ("store", "retry_seconds"), positive=True)
    return url, retry


_TOP_KEYS = ("experiment", "description", "model", "models", "pretrain", "train", "benchmarks", "schedule", "protocol", "seed",
             "revision", "executor", "evaluation", "store", "results", "tracking")


def _tracking(r: _Reader, value, path) -> TrackingConfig:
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


def parse_config(data: Any, *, source: str, lines: dict | None = None, base_dir: Path | None = None,
                 path: Path | None = None) -> ExperimentConfig:
    """Validate loaded YAML data into an ExperimentConfig (locations from `lines` when known)."""
    r = _Reader(source, lines or {}, base_dir or Path.cwd())
    top = r.mapping(data, (), _TOP_KEYS, required=("experiment", "pretrain", "train", "benchmarks", "schedule"))
    pre = r.mapping(top["pretrain"], ("pretrain",), ("dataset", "checkpoint", "label"))
    models = _models(r, top, pretrain_checkpoint=pre.get("checkpoint") is not None)
    if (pre.get("dataset") is None) == (pre.get("checkpoint") is None):
        r.fail(("pretrain",), "give exactly one of pretrain.dataset (train it) or pretrain.checkpoint (a file)")
    pretrain = PretrainConfig(
        dataset=None if pre.get("dataset") is None else _dataset(r, pre["dataset"], ("pretrain", "dataset"),
                                                                 benchmark=False),
        checkpoint=None if pre.get("checkpoint") is None else r.path(pre["checkpoint"], ("pretrain", "checkpoint")),
        label=r.string(pre.get("label", "SF"), ("pretrain", "label")))
    train_list = r.typed(top["train"], ("train",), list, "a list of datasets")
    train = tuple(_dataset(r, d, ("train", i), benchmark=False) for i, d in enumerate(train_list))
    bench_list = r.typed(top["benchmarks"], ("benchmarks",), list, "a list of benchmarks")
    benchmarks = tuple(_dataset(r, d, ("benchmarks", i), benchmark=True) for i, d in enumerate(bench_list))
    if not train:
        r.fail(("train",), "no training datasets")
    if not benchmarks:
        r.fail(("benchmarks",), "no benchmarks")
    _unique_names(r, pretrain, train, benchmarks)
    bench_ids = [b.benchmark for b in benchmarks]
    if len(set(bench_ids)) != len(bench_ids):
        r.fail(("benchmarks",), f"a benchmark is listed twice: {bench_ids}")
    sched_in = r.mapping(top["schedule"], ("schedule",), ("pretrain", "finetune", "mix"),
                         required=("finetune", "mix") + (("pretrain",) if pretrain.dataset else ()))
    schedules = {k: _schedule(r, v, ("schedule", k), k) for k, v in sched_in.items() if v is not None}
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
    store_url, store_retry = _store(r, top.get("store"))
    revision = top.get("revision", 0)
    r.typed(revision, ("revision",), (int, str), "an integer or a string")
    protocol = r.string(top.get("protocol", "stereo-anything"), ("protocol",))
    benchmarks = _headline_metrics(r, protocol, benchmarks)
    results = top.get("results")
    tracking = _tracking(r, top.get("tracking"), ("tracking",))
    return ExperimentConfig(
        name=r.string(top["experiment"], ("experiment",)),
        description=r.string(top.get("description") or "", ("description",)),
        model=models[0], models=models, pretrain=pretrain, train=train, benchmarks=benchmarks, schedules=schedules,
        protocol=protocol, seed=r.integer(top.get("seed", 0), ("seed",), minimum=0), revision=revision,
        executor=_executor(r, top.get("executor"), ("executor",)),
        evaluation=EvaluationConfig(tuple(save), tuple(sorted({float(f) for f in at}))), tracking=tracking,
        store_url=store_url, store_retry_seconds=store_retry,
        results_dir=r.path(results, ("results",)) if results else Path("results"),
        path=path, raw=data)


# ---------------------------------------------------------------------------------------------- overrides

def apply_override(data: dict, assignment: str) -> None:
    """Apply one `key.path=value` (value parsed as YAML) to the loaded data, in place.

    List items are addressed by index or by their `name`/`label` (`train.FSD.root=/data/fsd`)."""
    if "=" not in assignment:
        raise ConfigError(f"--set {assignment!r}: expected KEY.PATH=VALUE")
    key, text = assignment.split("=", 1)
    parts = [p for p in key.strip().split(".") if p]
    if not parts:
        raise ConfigError(f"--set {assignment!r}: empty key")
    from orchestrator.secrets import register_text
    register_text(text)   # a password in a value that does not parse still reaches the error message in pieces
    try:
        value = yaml.safe_load(text) if text.strip() else None
    except yaml.YAMLError as exc:
        raise ConfigError(f"--set {key}: cannot parse value {text!r}: {exc}") from None
    node: Any = data
    for i, part in enumerate(parts):
        last = i == len(parts) - 1
        if isinstance(node, list):
            idx = None
            if part.lstrip("-").isdigit():
                idx = int(part)
            else:
                for j, item in enumerate(node):
                    if isinstance(item, dict) and part in (item.get("name"), item.get("label")):
                        idx = j
            if idx is None or not -len(node) <= idx < len(node):
                raise ConfigError(f"--set {key}: no list item {part!r} under {'.'.join(parts[:i]) or 'top level'}")
            if last:
                node[idx] = value
            else:
                node = node[idx]
        elif isinstance(node, dict):
            if last:
                node[part] = value
            else:
                if node.get(part) is None:
                    node[part] = {}
                node = node[part]
        else:
            raise ConfigError(f"--set {key}: {'.'.join(parts[:i])} is not a mapping or list")


# ---------------------------------------------------------------------------------------------- loading

def load_config(path, overrides: Iterable[str] = (), *, results_dir=None, store_url=None,
                executor: str | None = None) -> ExperimentConfig:
    """Read, override and validate a configuration file; relative roots are relative to the file's folder."""
    path = Path(path)
    try:
        raw_bytes = path.read_bytes()
    except FileNotFoundError:
        raise ConfigError(f"configuration file {path} not found (give --config FILE)") from None
    except OSError as exc:
        raise ConfigError(f"cannot read {path}: {exc}") from None
    try:
        text = raw_bytes.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw_bytes[:exc.start].count(b"\n") + 1
        raise ConfigError(f"not UTF-8 text (byte {raw_bytes[exc.start]:#04x} at offset {exc.start}); save the file "
                          f"as UTF-8", source=str(path), line=line) from None
    try:
        node = yaml.compose(text, Loader=yaml.SafeLoader)
        data = yaml.safe_load(text)
    except yaml.MarkedYAMLError as exc:
        line = exc.problem_mark.line + 1 if exc.problem_mark else None
        raise ConfigError(f"not valid YAML: {exc.problem}", source=str(path), line=line) from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"not valid YAML: {exc}", source=str(path)) from None
    if node is not None:
        _reject_duplicate_keys(node, (), str(path))
    lines = _line_map(node) if node is not None else {}
    overrides = list(overrides)
    if overrides and isinstance(data, dict):
        for assignment in overrides:
            apply_override(data, assignment)
    if executor and isinstance(data, dict):
        data.setdefault("executor", {})
        if data["executor"] is None:
            data["executor"] = {}
        data["executor"]["kind"] = executor
    config = parse_config(data, source=str(path), lines=lines, base_dir=path.resolve().parent, path=path)
    changes: dict[str, Any] = {"lines": lines}
    if results_dir is not None:
        changes["results_dir"] = Path(results_dir)
    store_url = store_url if store_url is not None else (os.environ.get(STORE_URL_ENV) or None)
    if store_url is not None:  # --store, then $STEREO_STORE_URL, then the configuration's store block
        from orchestrator.secrets import register_url
        register_url(store_url)
        changes["store_url"] = store_url
    return dataclasses.replace(config, **changes)


def _reject_duplicate_keys(node, path: tuple, source: str) -> None:
    """YAML lets a later key silently replace an earlier one (`iters:` twice): refuse, naming both lines."""
    if isinstance(node, yaml.MappingNode):
        seen: dict = {}
        for key_node, value_node in node.value:
            key = key_node.value
            if key in seen:
                raise ConfigError(f"key {key!r} is given twice, on lines {seen[key]} and "
                                  f"{key_node.start_mark.line + 1} (YAML would silently keep the last)",
                                  source=source, line=key_node.start_mark.line + 1, key=_fmt(path + (key,)))
            seen[key] = key_node.start_mark.line + 1
            _reject_duplicate_keys(value_node, path + (key,), source)
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            _reject_duplicate_keys(item, path + (i,), source)


def config_path_from_args(args) -> Path:
    """--config, else RESULTS/demo.yaml when it exists, else experiments.yaml in the working folder."""
    if getattr(args, "config", None):
        return Path(args.config)
    results = getattr(args, "results", None)
    if results and (Path(results) / DEMO_CONFIG).exists():
        return Path(results) / DEMO_CONFIG
    return Path(DEFAULT_CONFIG)


def load_config_from_args(args) -> ExperimentConfig:
    """The configuration the global options name (--config, --results, --store, --executor, --set)."""
    path = config_path_from_args(args)
    results = getattr(args, "results", None)
    config = load_config(path, getattr(args, "overrides", None) or (), results_dir=results,
                         store_url=getattr(args, "store", None), executor=getattr(args, "executor", None))
    if results is None and config.results_dir == Path("results") and path.name == DEMO_CONFIG:
        config = dataclasses.replace(config, results_dir=path.parent)
    return config
