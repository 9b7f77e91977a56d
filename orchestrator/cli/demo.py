"""`orchestrate demo`: the whole experiment on procedural stand-in datasets, on a laptop, in minutes.

It renders the demo corpus (a SceneFlow stand-in, 11 training stand-ins whose disparity statistics follow the
paper's dataset table, 4 benchmark stand-ins), writes RESULTS/demo.yaml (a small built-in network, short
schedules), then runs `rank`, `mix --up-to 11` and `report` on it. Everything stays under RESULTS, so
`orchestrate --results RESULTS status|export|report` read it afterwards without further options.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import tempfile
from pathlib import Path

import yaml

from orchestrator.cli.common import emit_json, progress
from orchestrator.config import DEMO_CONFIG

BANNER = ("NOTE: the demo trains and evaluates on procedural STAND-INS rendered on this machine, not on the real "
          "datasets: its numbers say nothing about SceneFlow, KITTI, Middlebury or ETH3D.")

# (pretrain, finetune, mix) iterations, batch, crop: quick ≈ a minute for tests, full < 10 min on 2 CPU cores
SCALES = {"quick": {"iters": (12, 4, 6), "batch": 2, "crop": [64, 128], "model": "corr2d-s"},
          "full": {"iters": (300, 30, 50), "batch": 2, "crop": [96, 192], "model": "corr2d-s"}}


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "demo", help="the whole experiment on built-in stand-in datasets (no data needed)",
        description="Render the demo corpus (procedural stand-ins for SceneFlow, the 11 training sets and the 4 "
                    "benchmarks), write RESULTS/demo.yaml, then run rank, mix --up-to 11 and report. Under 10 "
                    "minutes on 2 CPU cores; --quick runs the same graph at a scale that takes about a minute. "
                    "The numbers are about the stand-ins, not the real datasets.")
    p.add_argument("--quick", action="store_true", help="tiny scale (about a minute; for tests)")
    p.add_argument("--up-to", dest="up_to", type=int, default=11, metavar="K", help="largest mix (default: 11)")
    p.add_argument("--no-report", action="store_true", help="skip `report` at the end")
    p.add_argument("--retry-failed", action="store_true", help="run failed nodes again")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout: the outcome")
    from orchestrator.cli._dryrun import add_dry_run_argument
    add_dry_run_argument(p)
    p.set_defaults(func=run)


def demo_config(corpus: dict, quick: bool, slots: int) -> dict:
    """The demo's experiment configuration as plain data (written to RESULTS/demo.yaml)."""
    scale = SCALES["quick" if quick else "full"]
    pre, fine, mix = scale["iters"]

    def schedule(iters: int, every: int) -> dict:
        return {"iters": iters, "batch_size": scale["batch"], "crop": list(scale["crop"]), "lr": 1e-3,
                "checkpoint_every": every, "args": {"workers": 0, "log_every": max(1, iters // 20)}}

    def dataset(spec: dict, benchmark: bool = False) -> dict:
        out = {k: spec[k] for k in ("name", "label", "format", "root") if k in spec}
        out["options"] = dict(spec.get("options") or {})
        out["metadata"] = dict(spec.get("metadata") or {})
        if benchmark:
            out["benchmark"] = spec["benchmark"]
            if spec.get("metric"):
                out["metric"] = spec["metric"]
        return out

    return {
        "experiment": "stereo-anything-demo" + ("-quick" if quick else ""),
        "description": "Demo on procedural stand-ins (NOT the real datasets).",
        "seed": 0,
        "protocol": "stereo-anything",
        "model": {"name": scale["model"], "args": {}},
        "pretrain": {"label": "SF", "dataset": dataset(corpus["pretrain"])},
        "train": [dataset(s) for s in corpus["train"]],
        "benchmarks": [dataset(s, benchmark=True) for s in corpus["benchmarks"]],
        "schedule": {"pretrain": schedule(pre, max(1, pre // 4)), "finetune": schedule(fine, max(1, fine // 2)),
                     "mix": schedule(mix, max(1, mix // 2))},
        "evaluation": {"save_predictions": True},
        "executor": {"kind": "local", "gpus": 0, "slots": slots, "threads": 1, "lease_seconds": 30},
        "results": ".",
    }


def recorded_overrides(overrides) -> tuple[list[str], list[str]]:
    """(--set overrides demo.yaml records, those that serve this run only: `store`'s, as a URL may hold a
    password, which is never written to a file)."""
    runtime = [a for a in overrides if a.split("=", 1)[0].strip().split(".")[0] == "store"]
    return [a for a in overrides if a not in runtime], runtime


def write_demo_config(results: Path, data: dict, overrides=()) -> Path:
    """RESULTS/demo.yaml (rewritten only when it changes), and beside it the schema its first line names, so that
    an editor completes and checks the demo's keys too. The --set `overrides` are written in (what ran is what
    later commands read), validated first: a bad value is refused naming the key, nothing written."""
    import copy
    import shlex
    from orchestrator.config import apply_override, parse_config
    from orchestrator.config.schema import SCHEMA_FILE, schema_comment, write_schema
    path = results / DEMO_CONFIG
    kept = list(overrides)
    for assignment in kept:
        apply_override(data, assignment)
    parse_config(copy.deepcopy(data), source=str(path), lines={}, base_dir=path.resolve().parent, path=path)
    write_schema(results / SCHEMA_FILE)
    text = (schema_comment(SCHEMA_FILE) + "# written by `orchestrate demo`: procedural stand-ins, NOT the real "
            "datasets\n")
    if kept:
        text += "# with " + " ".join(f"--set {shlex.quote(a)}" for a in kept) + "\n"
    text += yaml.safe_dump(data, sort_keys=False, allow_unicode=True)
    if not path.is_file() or path.read_text() != text:
        path.write_text(text)
    return path


def _store_stats(config, store, experiment_id: int, quiet: bool) -> None:
    """Dataset statistics for the report's datasets table (measured columns), when the stats module is there."""
    try:
        from stereo.datasets.stats import compute_stats
    except ImportError:
        return
    known = store.dataset_stats(experiment_id)
    datasets = list(config.all_datasets())
    bar = None if quiet else progress(total=len(datasets), desc="dataset statistics", unit="dataset")
    computed = 0
    for ds in datasets:
        data = ds.build()
        fingerprint = data.fingerprint()
        if not (ds.name in known and known[ds.name].get("_fingerprint") == fingerprint):
            stats = dict(compute_stats(data, workers=1), _fingerprint=fingerprint)
            store.set_dataset_stats(experiment_id, ds.name, stats, fingerprint)
            computed += 1
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
        print(f"dataset statistics: {computed} computed, {len(datasets) - computed} reused (the report's datasets "
              f"table)", file=sys.stderr)


def dry_run(args) -> int:
    """The demo's plan without rendering its corpus or writing demo.yaml (stand-ins not rendered yet are listed
    as missing roots: the demo renders them first)."""
    from orchestrator.cli import _dryrun
    from orchestrator.config import load_config
    from orchestrator.demo.corpus import build_demo_corpus
    results = Path(args.results or "results")
    corpus = build_demo_corpus(results / "demo-data", quick=args.quick, render=False)
    slots = max(1, min(4, os.cpu_count() or 1))
    data = demo_config(corpus, args.quick, slots)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "demo.yaml"
        path.write_text(yaml.safe_dump(data, sort_keys=False, allow_unicode=True))
        config = load_config(path, getattr(args, "overrides", None) or (), results_dir=results,
                             store_url=getattr(args, "store", None), executor=getattr(args, "executor", None))
    config = dataclasses.replace(config, path=results / "demo.yaml")
    notes = [f"the demo renders {len(corpus['to_render'])} stand-in set(s) first (their roots are listed as "
             f"missing above)"] if corpus.get("to_render") else []
    notes.append("the demo then writes its report (`orchestrate report`): no training, no evaluation")
    return _dryrun.run(args, config, "demo", up_to=min(args.up_to, len(config.train)), notes=notes)


def run(args) -> int:
    if args.dry_run:
        return dry_run(args)
    from orchestrator.cli.mix import run_mix
    from orchestrator.config import load_config_from_args
    from orchestrator.demo.corpus import build_demo_corpus
    from orchestrator.running.session import open_store, register_experiment
    from orchestrator.store.engine import usable_folder
    results = usable_folder(Path(args.results or "results"), "the demo's results")
    config_path = results / "demo.yaml"
    if not args.quiet:
        name = demo_config({"pretrain": {}, "train": [], "benchmarks": []}, args.quick, 1)["experiment"]
        print(f"configuration: {config_path} (written by the demo; experiment {name!r})", file=sys.stderr)
        print(BANNER, file=sys.stderr)
    bar = None if args.quiet else (lambda it=None, total=None, desc="": progress(it, total=total, desc=desc))
    corpus = build_demo_corpus(results / "demo-data", quick=args.quick, progress=bar)
    slots = max(1, min(4, os.cpu_count() or 1))
    kept, runtime = recorded_overrides(getattr(args, "overrides", None) or ())
    config_path = write_demo_config(results, demo_config(corpus, args.quick, slots), kept)
    ns = argparse.Namespace(**{**vars(args), "config": str(config_path), "results": str(results),
                               "overrides": runtime})
    config = load_config_from_args(ns)
    store = open_store(config)
    try:
        experiment_id = register_experiment(store, config)
        _store_stats(config, store, experiment_id, args.quiet)
        mix_args = argparse.Namespace(up_to=min(args.up_to, len(config.train)), use_imported_ranking=False,
                                      retry_failed=args.retry_failed, rerun=[], quiet=args.quiet)
        code, outcome = run_mix(config, store, experiment_id, mix_args)
    finally:
        store.close()
    report_code = 0
    if not args.no_report:
        from orchestrator.cli import main as cli_main
        global_args = ["--results", str(results), "--config", str(config_path)]
        if getattr(args, "store", None):
            global_args += ["--store", args.store]
        from orchestrator.cli import _locate
        _locate._SILENT.append(True)          # the report's own configuration line would repeat ours
        try:
            report_code = cli_main(global_args + ["report"])
        finally:
            _locate._SILENT.pop()
    report = results / "reports" / "report.md"
    if args.json:
        emit_json({"experiment": config.name, "exit": code, "config": str(config_path), "store": config.store_display,
                   "ranking": outcome["ranking"], "mixes": outcome["mixes"], "report_exit": report_code,
                   "report": str(report) if not args.no_report and report.is_file() else None})
    elif not args.quiet:
        print_outcome(config, outcome, config_path, report if not args.no_report and report.is_file() else None)
        print(BANNER, file=sys.stderr)
    return code or (1 if report_code else 0)


def print_outcome(config, outcome: dict, config_path: Path, report: Path | None, top: int = 3, stream=None) -> None:
    """The demo's last words on stdout: the top of its ranking, its best mix, where the report is, and how to
    look further (every later command needs --config for the demo)."""
    stream = stream or sys.stdout
    labels = {d.name: d.label for d in config.train}
    ranking = outcome.get("ranking") or []
    print(f"demo ranking (stand-ins; mean of the {len(config.benchmarks)} benchmarks' headline metrics, lower is "
          f"better), top {min(top, len(ranking))} of {len(ranking)}:", file=stream)
    for e in ranking[:top]:
        name = f"{e['dataset']} ({labels.get(e['dataset'], e['dataset'])})"
        print(f"  {e['rank']:>2}. {name:<28} mean {e['mean']:.2f}", file=stream)
    mixes = [m for m in outcome.get("mixes") or [] if m.get("mean") is not None]
    if mixes:
        best = min(mixes, key=lambda m: m["mean"])
        print(f"  best mix: MIX {best['k']} (mean {best['mean']:.2f}: {' + '.join(best['datasets'])})", file=stream)
    if report is not None:
        print(f"report: {report}", file=stream)
    print(f"look further: orchestrate --config {config_path} status | export | report --format latex", file=stream)
