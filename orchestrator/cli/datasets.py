"""`orchestrate datasets list | check | stats`: what formats exist, whether a dataset reads, what it contains."""
from __future__ import annotations

import argparse
from concurrent.futures import ThreadPoolExecutor
from functools import partial

import yaml

from orchestrator.cli.common import add_dataset_arguments, emit_json, progress, resolve_dataset
from stereo.errors import StereoError


def _param(text: str) -> tuple[str, object]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    return key, yaml.safe_load(value) if value else ""


def _common(parser: argparse.ArgumentParser) -> None:
    add_dataset_arguments(parser)
    parser.add_argument("--param", dest="params", action="append", type=_param, default=[], metavar="KEY=VALUE",
                        help="a family-specific option, e.g. --param variant=png100 (dynamicreplica), "
                             "--param list=train.txt (list); repeatable")
    parser.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    parser.add_argument("--workers", type=int, default=1, help="files decoded in parallel (default: 1)")


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "datasets", help="list supported dataset formats, check a dataset, compute its statistics",
        description="Inspect stereo datasets in their native layouts. Name a dataset of the configuration, or "
                    "give --format F --root R. Benchmarks (kitti12, kitti15, middlebury, eth3d) must be complete "
                    "unless --subset.")
    actions = parser.add_subparsers(dest="datasets_action", metavar="ACTION", required=True)
    ls = actions.add_parser("list", help="the supported formats, one line each",
                            description="The dataset format ids accepted by --format and the configuration.")
    ls.add_argument("--json", action="store_true", help="print one JSON object on stdout: {format: description}")
    check = actions.add_parser(
        "check", help="discover a dataset, read every sample once, report what is missing or unreadable",
        description="Discovers the samples, checks that every file exists, decodes every sample once and lists "
                    "each missing or unreadable file. Exit status 2 if anything is wrong.")
    _common(check)
    stats = actions.add_parser(
        "stats", help="sample count, resolutions, GT coverage and disparity distribution",
        description="Statistics of a dataset (the paper's dataset table and disparity histogram): sample count, "
                    "resolutions, pixels with GT, disparity min/max/mean/median over valid GT, histogram.")
    _common(stats)
    stats.add_argument("--limit", type=int, default=None, help="read N samples spread evenly over the dataset (default: all)")
    parser.set_defaults(func=run)


def run(args) -> int:
    return {"list": run_list, "check": run_check, "stats": run_stats}[args.datasets_action](args)


def run_list(args) -> int:
    from stereo.datasets import list_formats

    formats = list_formats()
    if args.json:
        emit_json({"formats": formats})
    else:
        width = max(map(len, formats))
        for fid, description in formats.items():
            print(f"{fid:<{width}}  {description}")
    return 0


def _dataset(args):
    if args.workers < 1:
        raise StereoError(f"--workers must be >= 1, got {args.workers}")
    params = dict(args.params)
    if not params:
        return resolve_dataset(args)
    if not args.format and args.name:  # --param adds to (not replaces) the configured dataset's params
        from orchestrator.cli._locate import load_config
        configured = load_config(args, announced=False).dataset(args.name).option_fields().get("params") or {}
        params = {**configured, **params}
    return resolve_dataset(args, params=params)


def _read(ds, index: int) -> str | None:
    """None if sample `index` decodes, else the error message."""
    try:
        ds[index]
    except StereoError as exc:
        return str(exc)
    return None


def run_check(args) -> int:
    ds = _dataset(args)
    missing = [{"sample": f.name, "path": str(p)} for f in ds.files for p in f.paths() if not p.is_file()]
    absent = {m["sample"] for m in missing}
    to_read = [i for i, f in enumerate(ds.files) if f.name not in absent]
    bar = partial(progress, total=len(to_read), desc=f"check {ds.name}", unit="sample")
    with ThreadPoolExecutor(args.workers) as pool:
        errors = list(bar(pool.map(partial(_read, ds), to_read)))
    unreadable = [{"sample": ds.files[i].name, "error": e} for i, e in zip(to_read, errors) if e is not None]
    ok = not missing and not unreadable
    if args.json:
        emit_json({"dataset": ds.name, "format": ds.family.id, "root": str(ds.root), "samples": len(ds),
                   "read": len(to_read) - len(unreadable), "missing": missing, "unreadable": unreadable, "ok": ok})
    else:
        for m in missing:
            print(f"missing: {m['path']} (sample {m['sample']})")
        for u in unreadable:
            print(f"unreadable: {u['error']}")
        verdict = "ok" if ok else f"{len(missing)} missing files, {len(unreadable)} unreadable samples"
        print(f"{ds.name} ({ds.family.id}, {ds.root}): {len(ds)} samples, "
              f"{len(to_read) - len(unreadable)} read: {verdict}")
    return 0 if ok else 2


def run_stats(args) -> int:
    from stereo.datasets.stats import compute_stats  # written alongside; imported here so `list`/`check` never need it

    if args.limit is not None and args.limit < 1:
        raise StereoError(f"--limit must be >= 1, got {args.limit}")
    ds = _dataset(args)
    stats = compute_stats(ds, limit=args.limit, workers=args.workers,
                          progress=partial(progress, desc=f"stats {ds.name}", unit="sample"))
    if args.json:
        emit_json(stats)
        return 0
    d = stats.get("disparity", {})
    print(f"{ds.name} ({stats.get('format', ds.family.id)}): {stats.get('samples')} samples")
    print("resolutions: " + ", ".join(f"{k} ({v})" for k, v in stats.get("resolutions", {}).items()))
    print(f"pixels with GT: {stats.get('valid_pixels')}, non-occluded: {stats.get('nocc_pixels')}")
    fmt = lambda v: "n/a" if v is None else f"{v:.3f}"  # noqa: E731
    print("disparity (px): " + ", ".join(f"{k} {fmt(d.get(k))}" for k in ("min", "max", "mean", "median")))
    return 0
