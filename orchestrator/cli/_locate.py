"""Which configuration a command uses, and which experiment a folder holds: ONE rule for every command (rank,
mix, status, logs, export, report, import, config show/check, train, evaluate, datasets, cancel, models bench).

The configuration file is the first of:
  1. `--config FILE`;
  2. `RESULTS/demo.yaml` when `--results RESULTS` is given and a demo wrote it there;
  3. `demo.yaml` in the working folder when that folder is a results folder (it holds experiments.db) without an
     experiments.yaml;
  4. `experiments.yaml` in the working folder (the paper's experiment, the file the README says to edit);
  5. `results/demo.yaml` (a demo in the default results folder, when there is no experiments.yaml here).
So after `orchestrate demo` in the repository every command still uses experiments.yaml; the demo is
`--config results/demo.yaml` (or `--results results`). Each command's first stderr line names the file chosen
and why (`announce`; not under --quiet). Without any file, commands that read results read the store alone
(--store URL, else $STEREO_STORE_URL, else RESULTS/experiments.db) and show its most recent experiment; so does
--store URL alone when the configuration's experiment is not in that store.
"""
from __future__ import annotations

import argparse
import os
import sys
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

    def current_plan(self, store, experiment, command: str):
        """{key: node} of the configuration's current plan (`CurrentResults.planned`), or None with the store
        alone, or with a warning when the configuration cannot be planned here (its data unreadable)."""
        if self.config is None or experiment is None or experiment.name != self.config.name:
            return None
        import sys
        from orchestrator.results.current import current_results
        try:
            return {n.key: n for n in current_results(store, self.config, experiment.id).planned()}
        except StereoError as exc:
            print(f"orchestrate {command}: warning: cannot plan the configuration here ({exc}); showing every "
                  f"node stored for {experiment.name!r}", file=sys.stderr)
            return None

    def stored_experiment(self, store):
        """The experiment row, or a StereoError that says what was looked for and how to make it."""
        experiment = store.experiment(self.experiment)
        if experiment is not None:
            return experiment
        held = [e.name for e in store.experiments()]
        what = f"experiment {self.experiment!r}" if self.experiment else "experiment"
        holds = f"it holds {', '.join(map(repr, held))}" if held else "it holds none"
        demo = self.results / DEMO_CONFIG
        other = (f", or choose the demo with --config {demo}" if held and demo.is_file() and self.config is not None
                 and demo.resolve() != Path(self.config.path or "").resolve() else "")
        raise StereoError(f"store {self.store_display} has no {what} ({self.searched}; {holds}); {MAKE_ONE}"
                          + (other or ("" if not held else ", or choose one with --config FILE")))


_SILENT = []     # announce() says nothing while a command runs another one inside it (demo → report)


def config_file(args) -> tuple[Path | None, str]:
    """(the configuration file the rule of the module docstring chooses, why); (None, what was looked for) when
    there is none. `--config FILE` that does not exist is a ConfigError."""
    given = getattr(args, "config", None)
    if given:
        if not Path(given).is_file():
            raise ConfigError(f"configuration file {given} not found")
        return Path(given), "--config"
    results = getattr(args, "results", None)
    if results and (Path(results) / DEMO_CONFIG).is_file():
        return Path(results) / DEMO_CONFIG, f"the demo's, in --results {results}"
    here = Path(DEFAULT_CONFIG)
    if results is None and Path("experiments.db").is_file() and Path(DEMO_CONFIG).is_file() and not here.is_file():
        return Path(DEMO_CONFIG), "the demo's, in this results folder"
    if here.is_file():
        return here, "in the working folder"
    demo = Path("results") / DEMO_CONFIG
    if results is None and demo.is_file():
        return demo, f"the demo's, no {DEFAULT_CONFIG} here"
    where = Path(results or "results") / DEMO_CONFIG
    return None, f"no --config, no {DEFAULT_CONFIG} here and no {where}"


def announce(args, config: ExperimentConfig, why: str) -> None:
    """The command's first stderr line: which configuration it uses and why (nothing under --quiet)."""
    if getattr(args, "quiet", False) or _SILENT:
        return
    print(f"configuration: {config.path} ({why}; experiment {config.name!r})", file=sys.stderr, flush=True)


def load_config(args, *, announced: bool = True) -> ExperimentConfig:
    """The configuration a command that needs one uses (the module's rule), announced on stderr."""
    path, why = config_file(args)
    if path is None:
        raise ConfigError(f"configuration file {DEFAULT_CONFIG} not found ({why}); run from the repository, give "
                          f"--config FILE, or try the demo: `orchestrate demo`")
    config = _load(args, path)
    if announced:
        announce(args, config, why)
    return config


def _load(args, path: Path) -> ExperimentConfig:
    ns = argparse.Namespace(**{**vars(args), "config": str(path)})
    if path.name == DEMO_CONFIG and getattr(args, "results", None) is None:
        ns.results = str(path.parent)      # the demo's store and runs are beside its configuration
    return load_config_from_args(ns)


def locate(args) -> Located:
    """The experiment the options and the working folder name (see the module docstring)."""
    path, why = config_file(args)
    if path is None:
        return _store_alone(args, f"{why}: read the store alone")
    chosen = _load(args, path)
    if getattr(args, "store", None) and not getattr(args, "config", None) and _stored(chosen) is None:
        return _store_alone(args, f"{chosen.name!r} of {path} is not in the --store given: read the store alone")
    announce(args, chosen, why)
    return Located(chosen, chosen.store, chosen.name, chosen.results_dir, f"looked for {chosen.name!r} of {path}")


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
