"""`orchestrate` entry point: global options, then one sub-command per module of this package.

Each module `orchestrator/cli/<name>.py` (except those starting with `_` and `common`) defines
`register(subparsers)`, which adds its parser(s) and sets `func=<callable(args) -> int>`. Exit status:
0 all asked work done, 1 some node failed, 2 bad input or configuration (StereoError), 130 interrupted.
"""
from __future__ import annotations

import argparse
import importlib
import pkgutil
import os
import sys

from stereo.errors import StereoError

_SKIP = {"common"}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="orchestrate",
        description="Rank stereo training datasets by zero-shot generalisation (Stereo Anything, Guo et al.), "
                    "train their cumulative mixes, store every result and render the paper's tables.",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default=None,
                        help="experiment configuration (default: experiments.yaml, or RESULTS/demo.yaml after `demo`)")
    parser.add_argument("--store", default=None,
                        help="SQLAlchemy URL of the result store (default: sqlite:///RESULTS/experiments.db)")
    parser.add_argument("--results", default=None, help="output folder for runs, store and reports (default: results/)")
    parser.add_argument("--executor", default=None, choices=["local", "slurm"],
                        help="where nodes run (default: the configuration's executor block)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a configuration value, e.g. --set schedule.finetune.iters=100 (repeatable)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    from orchestrator import cli as package
    for info in sorted(pkgutil.iter_modules(package.__path__), key=lambda m: m.name):
        if info.name.startswith("_") or info.name in _SKIP:
            continue
        importlib.import_module(f"{package.__name__}.{info.name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from orchestrator.secrets import redact, register_url
    from orchestrator.store import StoreUnavailable
    register_url(getattr(args, "store", None))   # its password is masked in every message from here on
    register_url(os.environ.get("STEREO_STORE_URL"))
    try:
        code = args.func(args)
    except StoreUnavailable as exc:  # not the user's input: the work done so far is stored; run again later
        print(f"orchestrate: error: {redact(str(exc))}", file=sys.stderr)
        return 1
    except StereoError as exc:
        print(f"orchestrate: error: {redact(str(exc))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("orchestrate: interrupted", file=sys.stderr)
        return 130
    return int(code or 0)


if __name__ == "__main__":
    sys.exit(main())
