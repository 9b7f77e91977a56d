"""Which experiment a folder holds: one rule for every command that reads results (status, logs, export,
report, import, config show).

The configuration is --config when given. Otherwise the candidates are RESULTS/demo.yaml (written by `demo`;
RESULTS is --results, else results/), experiments.yaml in the working folder, and demo.yaml in the working folder
when that folder is itself a results folder (it holds experiments.db). With several candidates the one whose
experiment the store holds (the most recently updated) wins; with none stored, the first of that list. Without any configuration file the store alone is read (--store URL, else
$STEREO_STORE_URL, else RESULTS/experiments.db) and its most recent experiment is the one shown; so is --store URL
alone when no configuration's experiment is in that store.
"""
from __future__ import annotations

import argparse
import os
from dataclasses import dataclass
from pathlib import Path

from orchestrator.config import (DEFAULT_CONFIG, DEMO_CONFIG, STORE_URL_ENV, ConfigError, ExperimentConfig,
                                 load_config_from_args)
from stereo.errors import StereoError

MAKE_ONE = "run `orchestrate rank` (the configured experiment) or `orchestrate demo` (the demo) to make one"


@dataclass
class Located:
    """What the global options and the working folder name: the configuration (None with a store alone), the
    store URL, the experiment name (None: the store's most recent) and the results folder."""

    config: ExperimentConfig | None
    store_url: str
    experiment: str | None
    results: Path
    searched: str            # what was looked for, for "nothing here" messages

    @property
    def store_display(self) -> str:
        """The store URL as messages show it (password masked)."""
        from orchestrator.secrets import mask_url
        return mask_url(self.store_url)

    def open_store(self, *, create: bool = False):
        from orchestrator.store import Store
        if not create and self.store_url.startswith("sqlite:///"):
            path = Path(self.store_url[len("sqlite:///"):])
            if not path.exists():
                raise StereoError(f"no store at {path} ({self.searched}); {MAKE_ONE}, or point at one with "
                                  f"--results DIR or --store URL")
        return Store(self.store_url, create=create)

    def stored_experiment(self, store):
        """The experiment row, or a StereoError that says what was looked for and how to make it."""
        experiment = store.experiment(self.experiment)
        if experiment is not None:
            return experiment
        held = [e.name for e in store.experiments()]
        what = f"experiment {self.experiment!r}" if self.experiment else "experiment"
        holds = f"it holds {', '.join(map(repr, held))}" if held else "it holds none"
        raise StereoError(f"store {self.store_display} has no {what} ({self.searched}; {holds}); {MAKE_ONE}"
                          + ("" if not held else ", or choose one with --config FILE"))


def candidates(args) -> list[Path]:
    """Configuration files the options and the working folder offer, in order of preference."""
    if getattr(args, "config", None):
        return [Path(args.config)]
    results = getattr(args, "results", None)
    out = [Path(results or "results") / DEMO_CONFIG, Path(DEFAULT_CONFIG)]
    if results is None and Path("experiments.db").is_file():   # the working folder is a results folder
        out.append(Path(DEMO_CONFIG))
    return [p for p in dict.fromkeys(out) if p.is_file()]


def _load(args, path: Path) -> ExperimentConfig:
    ns = argparse.Namespace(**{**vars(args), "config": str(path)})
    if path.name == DEMO_CONFIG and path.parent == Path(".") and getattr(args, "results", None) is None:
        ns.results = "."
    return load_config_from_args(ns)


def locate(args) -> Located:
    """The experiment the options and the working folder name (see the module docstring)."""
    paths = candidates(args)
    if getattr(args, "config", None) and not paths:
        raise ConfigError(f"configuration file {args.config} not found")
    configs = [_load(args, p) for p in paths]
    if not configs:
        results = Path(getattr(args, "results", None) or "results")
        return _store_alone(args, f"no --config, no {results / DEMO_CONFIG} and no {DEFAULT_CONFIG} here: read "
                                  "the store alone")
    stored = [(exp.updated_at, i) for i, c in enumerate(configs) if (exp := _stored(c)) is not None]
    if not stored and getattr(args, "store", None) and not getattr(args, "config", None):
        return _store_alone(args, "no configuration's experiment is in the --store given: read the store alone")
    chosen = configs[max(stored)[1]] if stored else configs[0]
    searched = f"looked for {chosen.name!r} of {chosen.path}" + (
        f" among {', '.join(str(p) for p in paths)}" if len(paths) > 1 else "")
    return Located(chosen, chosen.store, chosen.name, chosen.results_dir, searched)


def _store_alone(args, searched: str) -> Located:
    results = Path(getattr(args, "results", None) or "results")
    url = (getattr(args, "store", None) or os.environ.get(STORE_URL_ENV)
           or f"sqlite:///{(results / 'experiments.db').resolve()}")
    return Located(None, url, None, results, searched)


def _stored(config: ExperimentConfig):
    """The configuration's experiment row in its store, or None (no store, or not in it)."""
    from orchestrator.store import Store
    url = config.store
    if url.startswith("sqlite:///") and not Path(url[len("sqlite:///"):]).exists():
        return None
    try:
        store = Store(url, create=False)
    except StereoError:
        return None
    try:
        return store.experiment(config.name)
    finally:
        store.close()
