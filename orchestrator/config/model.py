"""The data model: what an experiment is, as typed, frozen objects (`ExperimentConfig` and its parts), and the
fixed vocabularies (benchmarks, metrics, clipping modes) the validators and the schema share."""
from __future__ import annotations

import functools
import os
import shutil
import subprocess

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping

from orchestrator.config.errors import ConfigError, fmt_path, key_path, line_of
from orchestrator.secrets import mask_url

BENCHMARKS = ("kitti12", "kitti15", "middlebury", "eth3d")
HEADLINE_METRIC = {"kitti12": "d1", "kitti15": "d1", "middlebury": "bad2", "eth3d": "bad1"}
METRICS = ("epe", "d1", "bad1", "bad2", "bad3")
FINGERPRINT_MODES = ("sample", "full", "content", "stat")   # stereo.datasets.filehash; stat = sample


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
    fingerprint: str = "sample"     # content hashes of: sample (3 blocks per file) | full | content (uncached)
    line: int | None = None
    key: str = ""                                              # where it is configured: train[2], pretrain.dataset
    all_pixels: bool = False                                   # benchmark: score every GT pixel where masks lack

    def build(self, **option_fields):
        """The dataset's loader (`StereoDataset`); `option_fields` override the configured options."""
        from stereo.datasets import build_dataset  # numpy: the configuration loads without it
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
    """Where the common initial model comes from: trained on `dataset`, or a given `checkpoint` file. `strict`
    False: a checkpoint file (this one or a model's own) is loaded partially (what fits by name and shape)."""

    dataset: DatasetConfig | None = None
    checkpoint: Path | None = None
    label: str = "SF"
    strict: bool = True


@dataclass(frozen=True)
class ExecutorConfig:
    """Where nodes run. `gpus` per training (0: CPU), as configured in `gpus_asked`; not configured: on a local
    executor the GPUs this machine has (0 without any), on Slurm 1; `slots`: concurrent CPU runs; `threads`:
    torch threads per run; `lease_seconds`: how long a claim lives without a heartbeat (below it:
    `heartbeat_seconds`); `max_attempts`: how often a node whose job vanished (killed, fork server dead, lost by
    Slurm) is started in all, each time from its last checkpoint; `hold_seconds`: how long a training's process
    waits after a segment for the next one (local; 0: a process per segment); `slurm`: the Slurm options."""

    kind: str = "local"
    gpus_asked: int | None = None
    slots: int | None = None
    threads: int | None = None
    lease_seconds: float = 60.0
    heartbeat_seconds: float | None = None
    max_attempts: int = 3
    hold_seconds: float = 600.0
    slurm: Mapping[str, Any] = field(default_factory=dict)

    @property
    def heartbeat(self) -> float:
        return self.heartbeat_seconds if self.heartbeat_seconds else max(0.05, self.lease_seconds / 4)

    @property
    def gpus(self) -> int:
        """GPUs per training: as configured, else those of this machine (local) or 1 (Slurm)."""
        if self.gpus_asked is not None:
            return self.gpus_asked
        return 1 if self.kind == "slurm" else gpus_present()


@functools.lru_cache(maxsize=1)
def gpus_present() -> int:
    """How many NVIDIA GPUs this machine shows, without importing torch: CUDA_VISIBLE_DEVICES when set, else the
    driver's /proc/driver/nvidia/gpus entries, else `nvidia-smi -L`; 0 when none of them says any."""
    visible = os.environ.get("CUDA_VISIBLE_DEVICES")
    if visible is not None:
        return len([g for g in visible.split(",") if g.strip() and g.strip() != "-1"])
    proc = Path("/proc/driver/nvidia/gpus")
    if proc.is_dir():
        return len([p for p in proc.iterdir() if p.is_dir()])
    if shutil.which("nvidia-smi"):
        try:
            out = subprocess.run(["nvidia-smi", "-L"], capture_output=True, text=True, timeout=20).stdout
        except (OSError, subprocess.SubprocessError):
            return 0
        return sum(1 for line in out.splitlines() if line.startswith("GPU "))
    return 0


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
    replicates: int = 1               # seed replicates of each fine-tune (`replicate_seed`)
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
        raise ConfigError(message, source=str(self.path or "configuration"), line=line_of(self.lines, path),
                          key=fmt_path(path))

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
        where = [f"{ds.key or ds.name}.root" + (f" (line {line_of(self.lines, key_path(ds.key, 'root'))})"
                                                if ds.key else "") + f": {ds.root}" for ds in missing]
        if len(missing) == 1:
            ds = missing[0]
            raise ConfigError(f"dataset {ds.name!r}: root {ds.root} does not exist", source=str(self.path),
                              line=line_of(self.lines, key_path(ds.key, "root")) if ds.key else ds.line,
                              key=f"{ds.key or ds.name}.root")
        raise ConfigError(f"{len(missing)} dataset roots do not exist: " + "; ".join(where), source=str(self.path))

    @property
    def store(self) -> str:
        """The store URL to connect to (with its password: never print it, use `store_display`)."""
        return self.store_url or f"sqlite:///{(self.results_dir / 'experiments.db').resolve()}"

    @property
    def store_display(self) -> str:
        """The store URL as messages and outputs show it (password masked)."""
        return mask_url(self.store)

    @property
    def runs_dir(self) -> Path:
        return self.results_dir / "runs"


