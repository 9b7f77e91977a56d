"""The planner: an experiment's configuration turned into the run graph (nodes of work with content keys).

A node's key is a hash of everything that decides its result (model and arguments, the key of the model it
starts from, each dataset's format, options and file-list fingerprint, the schedule, the seed, the protocol and
the configuration's `revision`). Same key → the stored result is reused; changing one dataset recomputes only
what depends on it. The code version (git commit, dirty flag) is recorded on every node but is not in its key:
editing a docstring must not retrain 23 models. Kinds: pretrain, finetune, mix, evaluate, and synth (a
pseudo-stereo source written by `stereo.pseudo`, whose output folder is the training set of its dependents).
"""
from __future__ import annotations

import dataclasses
import hashlib
import functools
import json
import os
import subprocess
from pathlib import Path
from typing import Sequence

from orchestrator.config import ConfigError, DatasetConfig, ExperimentConfig, ModelConfig, key_path
from orchestrator.planning.graph import (KINDS, MODEL_ROLES, TRAINING_KINDS, Plan, PlanNode,  # noqa: F401
                                         content_key, critical_path)  # also named here (tests, older callers)
from orchestrator.planning.segments import add_segments
from stereo.errors import StereoError
from stereo.model_files import INIT_ONLY_ARGS


@functools.lru_cache(maxsize=1)
def code_version() -> tuple[str | None, bool | None]:
    """(git commit, dirty) of the checkout this program runs from; (None, None) outside git."""
    here = Path(__file__).resolve().parent
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True,
                                timeout=10).stdout.strip() or None
        if commit is None:
            return None, None
        dirty = bool(subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                                    capture_output=True, text=True, timeout=10).stdout.strip())
        return commit, dirty
    except (OSError, subprocess.SubprocessError):
        return None, None


def file_digest(path: Path) -> str:
    from stereo.datasets.base import file_sha256  # numpy: planning loads without it until a file is hashed
    return file_sha256(path)[:20]


def dataset_identity(ds: DatasetConfig) -> str:
    """What locates a dataset's files (format, root, options, synth block, fingerprint mode) as one string: the
    planner's cache key. Two configured names for the same files share it; one name for other files does not."""
    return json.dumps({"format": ds.format, "root": str(Path(ds.root).resolve()), "options": dict(ds.options),
                       "synth": dict(ds.synth) if ds.synth else None, "fingerprint": ds.fingerprint},
                      sort_keys=True, default=str)


def dataset_fingerprint(config: ExperimentConfig, ds: DatasetConfig) -> str:
    """The dataset's file-list fingerprint, taken once per loaded configuration: a command loads its
    configuration once and fingerprints each dataset once, however many plans it builds (`mix` plans rank and
    mix); loading the configuration again (a new command) looks at the files afresh."""
    return _scanned(config, ds)[0]


def missing_nocc_masks(config: ExperimentConfig, ds: DatasetConfig) -> list[str]:
    """Samples of a benchmark without their non-occlusion mask (from the same one scan as the fingerprint)."""
    return _scanned(config, ds)[1]


def _scanned(config: ExperimentConfig, ds: DatasetConfig) -> tuple[str, list[str]]:
    cache = config.fingerprints
    ident = dataset_identity(ds)
    if ident not in cache:
        dataset = ds.build()
        cache[ident] = (dataset.fingerprint(ds.fingerprint), dataset.missing_nocc_masks())
    return cache[ident]


@functools.lru_cache(maxsize=1)
def runtime_fields() -> tuple[str, ...]:
    """Training options that do not change the trained weights (loader workers, log and checkpoint cadence,
    TensorBoard, device, compile): left out of every key, so turning them on or off retrains nothing."""
    from stereo.train import TrainConfig
    return tuple(TrainConfig.RUNTIME_FIELDS)


def schedule_identity(schedule: dict) -> dict:
    """A schedule's result-deciding part (its spec without `runtime_fields`)."""
    skip = set(runtime_fields())
    return {k: v for k, v in schedule.items() if k not in skip}


class Planner:
    """Builds the nodes of one model of an experiment (default: its first, the ranking model). Dataset
    identities are cached by `dataset_identity`, never by name (`for_model` shares the caches between the
    models' planners).

    Several models: node names and row labels carry the model's label (`finetune:FSD[NMRF]`, `MIX 3 [NMRF]`)
    so each row is its own; keys differ through the model's name and arguments, and a single-model
    configuration plans exactly the keys, names and labels it did before models could be listed."""

    def __init__(self, config: ExperimentConfig, model: ModelConfig | None = None):
        self.config = config
        self.model = model or config.model
        self._identity: dict[str, dict] = {}
        self._synth: dict[str, PlanNode] = {}
        # fractions of a schedule at which fine-tunes and mixes are also evaluated (orchestrator.planning.segments)
        self.fractions: tuple[float, ...] = tuple(config.evaluation.at)
        self.extra_fractions: dict[str, tuple[float, ...]] = {}   # per model node key: its paused segments
        # a dry run plans around data and checkpoints that are not there (orchestrator.results.dryrun): their identity is
        # a placeholder naming the missing path, so the nodes depending on them match nothing stored
        self.dry_run = False

    def for_model(self, model: ModelConfig) -> "Planner":
        """A planner of another configured model sharing this one's dataset fingerprints and synth nodes."""
        other = Planner(self.config, model)
        other._identity, other._synth, other.dry_run = self._identity, self._synth, self.dry_run
        return other

    def _tag(self, text: str, sep: str = "") -> str:
        """`text` marked with the model's label when the experiment has several models."""
        return f"{text}{sep}[{self.model.display}]" if self.config.multi_model else text

    # ---------------------------------------------------------------------------------------- datasets
    def synth_node(self, ds: DatasetConfig) -> PlanNode | None:
        """The node that writes a pseudo-stereo source (a dataset with a `synth:` block), or None."""
        if not ds.synth:
            return None
        ident = dataset_identity(ds)
        if ident not in self._synth:
            from stereo.pseudo.synth import NON_RESULT_KEYS, collection_fingerprint
            options = {k: v for k, v in ds.synth.items() if k not in NON_RESULT_KEYS}
            inputs = {"kind": "synth", "synth": options, "format": ds.format, "revision": self.config.revision,
                      "collection": collection_fingerprint(ds.synth["images_dir"], ds.synth.get("depth_dir"))}
            key = content_key(inputs)
            self._synth[ident] = PlanNode(
                key=key, inputs=inputs, kind="synth", name=f"synth:{ds.label}", deps=[], role="synth", label=ds.label,
                datasets=[ds.name], spec={"kind": "synth", "dataset": ds.to_spec(), "synth": dict(ds.synth)},
                cost=0.05 * self.config.schedule("finetune").iters, gpus=0)
        return self._synth[ident]

    def identity(self, ds: DatasetConfig) -> dict:
        """What of a dataset decides a result: format, options and the fingerprint of its file list (not the
        root: moving identical files elsewhere keeps every key; not the name or label)."""
        ident_key = dataset_identity(ds)
        if ident_key not in self._identity:
            options = {k: v for k, v in ds.options.items() if k != "split"}
            synth = self.synth_node(ds)
            if synth is not None:
                ident = {"format": ds.format, "options": options, "synth": synth.key}
            elif self.dry_run and not ds.root.exists():
                ident = {"format": ds.format, "options": options, "missing": str(ds.root)}
                self.config.fingerprints.setdefault(ident_key, (f"missing:{ds.root}", []))
            else:
                self.config.check_roots([ds])
                ident = {"format": ds.format, "options": options, "fingerprint": dataset_fingerprint(self.config, ds)}
            self._identity[ident_key] = ident
        return self._identity[ident_key]

    def unmasked(self, b: DatasetConfig) -> list[str]:
        """Samples of benchmark `b` scored on every GT pixel because their non-occlusion mask is missing (only
        with `all_pixels: true`; otherwise a protocol that scores non-occluded pixels refuses the benchmark)."""
        if b.synth:
            return []
        from stereo.protocols import get_protocol
        if get_protocol(self.config.protocol).rule(b.benchmark).mask != "nocc":
            return []
        self.identity(b)
        missing = missing_nocc_masks(self.config, b)
        if missing and not b.all_pixels:
            shown = ", ".join(missing[:5]) + (f" and {len(missing) - 5} more" if len(missing) > 5 else "")
            self.config.fail(key_path(b.key), f"benchmark {b.name!r}: protocol {self.config.protocol!r} scores "
                                              f"non-occluded pixels, but mask0nocc.png is missing for {len(missing)} "
                                              f"of its samples ({shown}); restore the masks, or set all_pixels: true "
                                              f"on this benchmark to score every GT pixel (its results then say so)")
        return missing

    # ---------------------------------------------------------------------------------------- model nodes
    def _training(self, kind: str, name: str, datasets: Sequence[DatasetConfig], init: PlanNode | None,
                  role: str, label: str, k: int | None = None, ranking_id: int | None = None,
                  schedule: str | None = None, replicate: int = 0) -> PlanNode:
        cfg = self.config
        seed = replicate_seed(cfg.seed, replicate)
        sched = cfg.schedule(schedule or kind)
        synths = [s for s in (self.synth_node(d) for d in datasets) if s is not None]
        inputs = {"kind": kind, "model": self.model_identity(), "init": init.key if init else None,
                  "datasets": [self.identity(d) for d in datasets], "schedule": schedule_identity(sched.to_spec()),
                  "seed": seed, "revision": cfg.revision}
        deps = ([init.key] if init else []) + [s.key for s in synths]
        spec = {"kind": kind, "model": self.model.to_spec(), "model_label": self.model.display,
                "init": init.key if init else None,
                "datasets": [d.to_spec() for d in datasets],
                "synth": {d.name: self.synth_node(d).key for d in datasets if d.synth},
                "schedule": sched.to_spec(), "seed": seed, "tracking": self.tracking(self._tag(name)),
                **({"replicate": replicate} if replicate else {})}
        return PlanNode(key=content_key(inputs), inputs=inputs, kind=kind, name=self._tag(name), spec=spec, deps=deps,
                        role=role,
                        label=self._tag(label, " "),
                        datasets=[d.name for d in datasets], k=k, ranking_id=ranking_id,
                        cost=float(sched.iters) * sched.batch_size, gpus=cfg.executor.gpus)

    def model_identity(self, need_files: bool = True) -> dict:
        """The model's part of a node key: its spec, with each initial-weights file (`backbone_weights`,
        `pretrained_backbone`) named by its content (every byte hashed, cached per machine like dataset files),
        not its path: a moved or copied file keeps every key, an edited one changes them. A file that is not
        there is refused (`need_files`, not in a dry run), else named as missing."""
        spec = self.model.to_spec()
        files = {k: v for k, v in spec["args"].items() if k in INIT_ONLY_ARGS and v}
        if not files:
            return spec
        from stereo.datasets.filehash import hash_cache   # the package loads numpy: only when a file is named
        args = dict(spec["args"])
        for key, value in files.items():
            path = Path(value)
            if path.is_file():
                args[key] = {"content": hash_cache().hashes([(path, path.stat())], "full")[0]}
            elif need_files and not self.dry_run:
                where = (f"models[{self.config.models.index(self.model)}].args.{key}" if self.config.multi_model
                         else f"model.args.{key}")
                raise ConfigError(f"{where} {value} is not a file", source=str(self.config.path), key=where)
            else:
                args[key] = f"missing:{value}"
        return {**spec, "args": args}

    def tracking(self, name: str) -> dict:
        """The node's tracking settings (spec only, never its key): the MLflow run is named after the node."""
        spec = self.config.tracking.to_spec()
        if spec["mlflow"]:
            spec["mlflow"] = {**spec["mlflow"], "run_name": name,
                              "experiment": spec["mlflow"].get("experiment") or self.config.name}
        return spec

    def pretrain(self) -> PlanNode:
        cfg = self.config
        label = cfg.pretrain.label
        ckpt = self.model.pretrain_checkpoint or cfg.pretrain.checkpoint
        if ckpt is not None:
            if not ckpt.is_file() and not self.dry_run:
                where = (f"models[{cfg.models.index(self.model)}].pretrain.checkpoint"
                         if self.model.pretrain_checkpoint else "pretrain.checkpoint")
                raise ConfigError(f"{where} {ckpt} does not exist", source=str(cfg.path), key=where)
            if ckpt.is_file():
                self._check_pretrain_checkpoint(ckpt)
            digest = file_digest(ckpt) if ckpt.is_file() else f"missing:{ckpt}"
            inputs = {"kind": "pretrain", "model": self.model_identity(need_files=False), "checkpoint": digest}
            # a partial load: what the file lacks is initialised under the seed (a strict load adds nothing)
            partial = {} if cfg.pretrain.strict else {"strict": False, "seed": cfg.seed}
            inputs.update(partial)
            return PlanNode(key=content_key(inputs), inputs=inputs, kind="pretrain",
                            name=self._tag(f"pretrain:{label}"),
                            spec={"kind": "pretrain", "model": self.model.to_spec(),
                                  "model_label": self.model.display, "checkpoint": str(ckpt), **partial},
                            deps=[], role="baseline", label=self._tag(label, " "), datasets=[], cost=1.0, gpus=0)
        ds = cfg.pretrain.dataset
        return self._training("pretrain", f"pretrain:{label}", [ds], None, role="baseline", label=label)

    def _check_pretrain_checkpoint(self, ckpt: Path) -> None:
        """A given pretrain checkpoint must hold the configured model: its recorded name when it has one, and
        in any layout (also a plain state dict) its keys and shapes, checked before anything runs. The file is
        read as data only, its tensors mapped rather than loaded."""
        if self.model.external:
            return
        from stereo.models import canonical_name
        from stereo.models.checkpoint import detect_layout, model_mismatch, partial_mismatch, read_file
        where = (f"models[{self.config.models.index(self.model)}].pretrain.checkpoint"
                 if self.model.pretrain_checkpoint else "pretrain.checkpoint")
        configured = self.model.target or self.model.name
        try:
            layout, state, recorded = detect_layout(read_file(ckpt, mmap=True), ckpt)
            fit = model_mismatch if self.config.pretrain.strict else partial_mismatch   # pretrain.strict
            problem = None if recorded is not None and recorded != canonical_name(configured)[0] else \
                fit(state, configured, dict(self.model.args))
        except StereoError as exc:
            raise ConfigError(f"{where}: {exc}", source=str(self.config.path), key=where) from None
        if recorded is not None and recorded != canonical_name(configured)[0]:
            raise ConfigError(f"{where} {ckpt} holds model {recorded!r}, not the configured {configured!r}",
                              source=str(self.config.path), key=where)
        if problem:
            raise ConfigError(f"{where} {ckpt} ({layout} layout) does not fit the configured model {configured!r}: "
                              f"{problem}", source=str(self.config.path), key=where)

    def finetune(self, ds: DatasetConfig, init: PlanNode, replicate: int = 0) -> PlanNode:
        """Replicate 0 is the ranked fine-tune (role single); replicate r > 0 differs only by its seed
        (`replicate_seed`), named `finetune:LABEL#r` with role `replicate`."""
        if replicate:
            return self._training("finetune", f"finetune:{ds.label}#{replicate}", [ds], init, role="replicate",
                                  label=f"{ds.name}#{replicate}", replicate=replicate)
        return self._training("finetune", f"finetune:{ds.label}", [ds], init, role="single", label=ds.name)

    def mix(self, datasets: Sequence[DatasetConfig], k: int, init: PlanNode, ranking_id: int | None,
            replicate: int = 0) -> PlanNode:
        """MIX_k; replicate r > 0 (`replicates: N`) differs only by its seed, named `mix:k#r` with role
        `replicate`."""
        if replicate:
            return self._training("mix", f"mix:{k}#{replicate}", datasets, init, role="replicate",
                                  label=f"MIX {k}#{replicate}", k=k, ranking_id=ranking_id, replicate=replicate)
        return self._training("mix", f"mix:{k}", datasets, init, role="mix", label=f"MIX {k}", k=k,
                              ranking_id=ranking_id)

    def mix_replicates(self, mix: PlanNode, base: PlanNode) -> list[PlanNode]:
        """The seed replicates 1..N-1 of a planned MIX_k (`replicates: N`; [] with one)."""
        datasets = [self.config.dataset(name) for name in mix.datasets]
        return [self.mix(datasets, mix.k, base, mix.ranking_id, replicate=r) for r in range(1, self.config.replicates)]

    def evaluations(self, model: PlanNode, at: PlanNode | None = None) -> list[PlanNode]:
        """One evaluation of `model` per benchmark; it can run as soon as the model's checkpoint exists.
        `at`: a segment of `model` (orchestrator.planning.segments), evaluated on its checkpoint at that iteration."""
        cfg = self.config
        out = []
        short = model.name.split(":", 1)[-1] if model.role != "mix" else self._tag(f"MIX{model.k}")
        trained = at or model
        step = {} if at is None else {"iteration": int(at.spec["stop_at"])}
        where = "" if at is None else f"@{at.spec['stop_at']}"
        for b in cfg.benchmarks:
            inputs = {"kind": "evaluate", "model": model.key, "benchmark": b.benchmark, "dataset": self.identity(b),
                      "protocol": cfg.protocol, "revision": cfg.revision, **step}
            spec = {"kind": "evaluate", "model": self.model.to_spec(), "model_label": self.model.display,
                    "model_node": trained.key, "dataset": b.to_spec(),
                    "benchmark": b.benchmark, "metric": b.metric, "protocol": cfg.protocol,
                    "save_predictions": at is None and b.benchmark in cfg.evaluation.save_predictions, **step,
                    "tracking": self.tracking(model.name)}
            unmasked = self.unmasked(b)
            if unmasked:
                inputs["all_pixels"] = spec["all_pixels"] = unmasked
            out.append(PlanNode(key=content_key(inputs), inputs=inputs, kind="evaluate",
                                name=f"eval:{short}{where}@{b.benchmark}",
                                spec=spec, deps=[trained.key], role="eval", label=f"{short}{where}@{b.benchmark}",
                                datasets=list(model.datasets),
                                cost=0.02 * cfg.schedule("finetune").iters * cfg.schedule("finetune").batch_size,
                                gpus=1 if cfg.executor.gpus else 0))
        return out

    # ---------------------------------------------------------------------------------------- plans
    def _with_evals(self, plan: Plan, model: PlanNode) -> PlanNode:
        for s in self._synth.values():
            if s.key in model.deps:
                plan.add(s)
        model = plan.add(model)
        for ev in self.evaluations(model):
            plan.add(ev)
        add_segments(self, plan, model, sorted(set(self.fractions) | set(self.extra_fractions.get(model.key, ()))))
        return model

    def baseline_plan(self) -> tuple[Plan, PlanNode]:
        """The model's pretrained (SF-only) model evaluated on every benchmark: its baseline row."""
        plan = Plan()
        return plan, self._with_evals(plan, self.pretrain())

    def rank_plan(self) -> tuple[Plan, PlanNode, dict[str, PlanNode]]:
        """Baseline + one fine-tune per training dataset, each evaluated on every benchmark.
        Returns (plan, pretrain node, {dataset name: finetune node})."""
        plan = Plan()
        base = self._with_evals(plan, self.pretrain())
        singles = {ds.name: self._with_evals(plan, self.finetune(ds, base)) for ds in self.config.train}
        for _, nodes in self.replicates(base):
            for node in nodes.values():
                self._with_evals(plan, node)
        return plan, base, singles

    def replicates(self, base: PlanNode) -> list[tuple[int, dict[str, PlanNode]]]:
        """[(r, {dataset name: fine-tune replicate r})] for r = 1 .. replicates - 1 (`replicates:`)."""
        return [(r, {ds.name: self.finetune(ds, base, replicate=r) for ds in self.config.train})
                for r in range(1, self.config.replicates)]

    def mix_plan(self, order: Sequence[str], up_to: int, ranking_id: int | None) -> tuple[Plan, list[PlanNode]]:
        """MIX_k = the top-k datasets of `order` (best first), for k = 1..up_to, each evaluated everywhere; with
        `replicates: N` the plan also holds each mix's replicates 1..N-1 (`mix_replicates`)."""
        if up_to < 1:
            raise ConfigError(f"--up-to must be at least 1, got {up_to}")
        if up_to > len(order):
            raise ConfigError(f"--up-to {up_to} is larger than the number of ranked datasets ({len(order)}: "
                              f"{', '.join(order) or 'none'})")
        plan = Plan()
        base = self._with_evals(plan, self.pretrain())
        datasets = [self.config.dataset(name) for name in order]
        mixes = [self._with_evals(plan, self.mix(datasets[:k], k, base, ranking_id)) for k in range(1, up_to + 1)]
        for mix in mixes:      # seed replicates (`replicates: N`), each mix trained N times
            for node in self.mix_replicates(mix, base):
                self._with_evals(plan, node)
        return plan, mixes


def replicate_seed(seed: int, replicate: int) -> int:
    """The seed of seed replicate `replicate`: `seed` itself for replicate 0 (today's keys stay), else a hash of
    (seed, replicate) below 2**31."""
    if not replicate:
        return int(seed)
    digest = hashlib.sha256(f"replicate:{int(seed)}:{int(replicate)}".encode()).digest()
    return int.from_bytes(digest[:4], "big") & 0x7FFFFFFF


def model_planners(config: ExperimentConfig) -> list[Planner]:
    """One planner per configured model, the ranking model first, sharing dataset fingerprints."""
    first = Planner(config)
    return [first] + [first.for_model(m) for m in config.models[1:]]


def check_runnable(config: ExperimentConfig) -> None:
    """Checks that need the `stereo` library (model name, training options), done before anything is
    fingerprinted, stored or started, so that a typo fails in a second with the key and line at fault."""
    for i, model in enumerate(config.models):
        if not model.external:
            from stereo.models import list_models
            if model.target is None and model.name not in list_models():
                where = ("models", i, "name") if "models" in (config.raw or {}) else ("model", "name")
                config.fail(where, f"unknown model {model.name!r}; known: {', '.join(sorted(list_models()))} "
                                   f"(or give target: package.module:callable)")
    from stereo.train import TrainConfig  # torch: only `rank`/`mix` before they start need it
    allowed = {f.name for f in dataclasses.fields(TrainConfig)}
    for kind, sched in config.schedules.items():
        unknown = sorted(set(sched.args) - allowed)
        if unknown:
            config.fail(("schedule", kind, "args", unknown[0]),
                        f"unknown training option(s) {', '.join(unknown)}; known: {', '.join(sorted(allowed))}")


def check_results_writable(config: ExperimentConfig) -> None:
    """The results folder (store, run folders) must be creatable and writable before anything starts."""
    folder = Path(config.results_dir).resolve()
    existing = folder
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if existing.exists() and not existing.is_dir():
        raise ConfigError(f"results folder {folder}: {existing} is a file, not a folder", source=str(config.path),
                          key="results")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise ConfigError(f"results folder {folder} is not writable (no write permission on {existing}); give "
                          f"--results DIR", source=str(config.path), key="results")


def preflight(config: ExperimentConfig) -> None:
    """Everything a command that runs nodes checks before it fingerprints, stores or starts anything: model and
    training options, every missing dataset root at once, and a writable results folder."""
    check_runnable(config)
    config.check_roots()
    check_results_writable(config)


def plan_rank(config, fractions=(), paused=None, dry_run=False):
    """Plan (datasets checked, fingerprints taken) before anything is stored or started:
    (planner, plan, baseline node, singles) of the ranking model; with several models the plan also holds
    every other model's baseline (its pretrained model, evaluated), the SF-only rows of the strategy table.
    `fractions`: more points at which fine-tunes pause and are evaluated, beside `evaluation.at` (halving's
    rungs); `paused`: {fine-tune key: fractions of its stored segments} (`results.budget.stored_fractions`);
    `dry_run`: missing dataset roots and checkpoints are planned around (`Planner.dry_run`), not refused."""
    if dry_run:
        check_runnable(config)
    else:
        preflight(config)
    planner, *others = model_planners(config)
    for p in (planner, *others):
        p.dry_run = dry_run
    planner.fractions = tuple(sorted(set(planner.fractions) | set(fractions)))
    planner.extra_fractions = dict(paused or {})
    plan, base, singles = planner.rank_plan()
    for other in others:
        plan.extend(other.baseline_plan()[0])
    return planner, plan, base, singles
