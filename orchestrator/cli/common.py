"""Helpers shared by sub-commands: JSON output, progress bars, resolving a dataset from arguments."""
from __future__ import annotations

import json
import sys
from typing import Any

from orchestrator.running.display import progress  # noqa: F401  (the commands' progress bars)


def json_text(obj: Any, indent: int | None = None) -> str:
    """`obj` as JSON text with NaN/inf as null (JSON has neither)."""
    def clean(v):
        if isinstance(v, float) and (v != v or v in (float("inf"), float("-inf"))):
            return None
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        return v
    from orchestrator.secrets import redact
    return redact(json.dumps(clean(obj), indent=indent))   # no store password, whatever field carries it


def emit_json(obj: Any) -> None:
    """Write exactly one JSON object on stdout."""
    sys.stdout.write(json_text(obj) + "\n")
    sys.stdout.flush()


def add_dataset_arguments(parser, *, allow_name: bool = True) -> None:
    """The ways to name one dataset on the command line: a configured NAME, or --format F --root R."""
    if allow_name:
        parser.add_argument("name", nargs="?", metavar="NAME", help="a dataset named in the configuration")
    parser.add_argument("--format", help="dataset format id (see `orchestrate datasets list`)")
    parser.add_argument("--root", help="dataset root folder (with --format)")
    parser.add_argument("--subset", action="store_true", help="accept an incomplete benchmark")
    parser.add_argument("--pass", dest="pass_", default=None, choices=["clean", "final"],
                        help="render pass (sceneflow, sintel; default clean)")
    parser.add_argument("--resolution", default=None, choices=["Q", "H", "F"],
                        help="MiddEval3 resolution (default: H, as the paper)")
    parser.add_argument("--split", default=None, help="text file restricting the samples (names or relative paths)")
    parser.add_argument("--decoder", default=None, help="disparity decoder for the `list` format")
    parser.add_argument("--scale", type=float, default=None, help="disparity scale for the `list` format")


def resolve_dataset(args, **build_kw):
    """The dataset the arguments name: `--format/--root`, or NAME from the configuration."""
    from stereo.datasets import build_dataset
    from stereo.errors import StereoError

    options = {k: v for k, v in (("pass_", getattr(args, "pass_", None)),
                                 ("resolution", getattr(args, "resolution", None)),
                                 ("split", getattr(args, "split", None)),
                                 ("decoder", getattr(args, "decoder", None)),
                                 ("scale", getattr(args, "scale", None))) if v is not None}
    if getattr(args, "subset", False):
        options["subset"] = True
    if getattr(args, "format", None):
        if not getattr(args, "root", None):
            raise StereoError("--format needs --root")
        if options.get("split"):
            from pathlib import Path
            options["split"] = Path(options["split"])
        return build_dataset(args.format, args.root, **options, **build_kw)
    if not getattr(args, "name", None):
        raise StereoError("name a configured dataset, or give --format and --root")
    from orchestrator.cli._locate import load_config
    config = load_config(args)
    return config.dataset(args.name).build(**options, **build_kw)


def parse_model_args(text: str) -> dict:
    """`--model-args` JSON → dict; anything but a JSON object is a ModelError quoting the text."""
    from stereo.errors import ModelError
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ModelError(f"--model-args is not valid JSON ({exc.msg}): {text!r}") from None
    if not isinstance(value, dict):
        raise ModelError(f"--model-args must be a JSON object, got {text!r}")
    return value
