"""`orchestrate models list | import-checkpoint`: the built-in models, and bringing foreign weights (OpenStereo's
model zoo, plain state dicts) into the project's checkpoint format with their provenance."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from orchestrator.cli.common import emit_json, parse_model_args
from stereo.errors import ModelError

LAYOUT_HELP = """\
Checkpoint layouts every network loads (strictly: every key, with its shape):
  stereo      our own files (orchestrate train, import-checkpoint): {model_name, model_args, model_state, ...}
  openstereo  OpenStereo's trainer files {epoch, model_state, optimizer_state, ...} (or {model: ...}), with or
              without DDP's 'module.' prefix
  state_dict  a plain state dict (names -> tensors), with or without the prefix
The model is always the one you name; a model or import path recorded in a file is never imported.
"""

EXAMPLES = """\
Examples:
  orchestrate models list
  orchestrate models import-checkpoint checkpoint_epoch_89.pth --model lightstereo-s --out sceneflow_s.pt
  orchestrate evaluate --format middlebury --root data/MiddEval3 --checkpoint sceneflow_s.pt
"""


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "models", help="list the built-in models; import a foreign checkpoint into our format",
        description="The stereo models this installation builds, and conversion of OpenStereo / state-dict "
                    "checkpoints into the project's format.",
        epilog=LAYOUT_HELP + "\n" + EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    actions = parser.add_subparsers(dest="models_action", metavar="ACTION", required=True)
    ls = actions.add_parser("list", help="name, parameter count, description and loadable layouts of each model",
                            description="Every registered model with its parameter count (default arguments), "
                                        "description and the checkpoint layouts it loads.",
                            epilog=LAYOUT_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    ls.add_argument("--json", action="store_true", help="print one JSON object on stdout: {models: [...]}")
    imp = actions.add_parser(
        "import-checkpoint", help="convert a checkpoint (any layout) into our format, with provenance",
        description="Loads SRC strictly into the model you name (--model), then writes DST in the project's "
                    "format with the source path, its SHA-256 and the layout found. On any error nothing is "
                    "written and the exit status is 2.",
        epilog=LAYOUT_HELP + "\n" + EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    imp.add_argument("src", metavar="SRC", help="checkpoint to import (OpenStereo .pth, state dict, or ours)")
    imp.add_argument("--model", required=True, metavar="M", help="the model the weights are for (models list)")
    imp.add_argument("--model-args", default=None, metavar="JSON",
                     help="model arguments as a JSON object (default: the model's defaults, or the ones our own "
                          "checkpoints record)")
    imp.add_argument("--out", required=True, metavar="DST", help="where to write the checkpoint in our format")
    imp.add_argument("--force", action="store_true", help="replace DST if it exists")
    imp.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    parser.set_defaults(func=run)


def run(args) -> int:
    return {"list": run_list, "import-checkpoint": run_import}[args.models_action](args)


def parameter_count(model) -> int:
    return sum(p.numel() for p in model.parameters())


def model_rows() -> list[dict]:
    """One row per registered model, each built with its default arguments to count its parameters."""
    from stereo.models import create_model, list_models
    from stereo.models.checkpoint import LAYOUTS

    rows = []
    for name, description in list_models().items():
        model = create_model(name)
        count = parameter_count(model)
        rows.append({"name": name, "parameters": count, "description": description,
                     "layouts": list(LAYOUTS) if count else []})
    return rows


def run_list(args) -> int:
    rows = model_rows()
    if args.json:
        emit_json({"models": rows})
        return 0
    width = max(len(r["name"]) for r in rows)
    print(f"{'model':<{width}}  {'parameters':>11}  {'loads':<31}  description")
    for r in rows:
        layouts = ", ".join(r["layouts"]) or "- (no weights)"
        print(f"{r['name']:<{width}}  {r['parameters']:>11,}  {layouts:<31}  {r['description']}")
    return 0


def run_import(args) -> int:
    from stereo.datasets.base import file_sha256
    from stereo.models import load_model, save_checkpoint

    src, dst = Path(args.src), Path(args.out)
    if dst.exists() and not args.force:
        raise ModelError(f"{dst} exists: choose another --out or give --force")
    if dst.resolve() == src.resolve():
        raise ModelError(f"--out {dst} is the source file itself")
    model = load_model(src, model_name=args.model, model_args=None if args.model_args is None else parse_model_args(args.model_args))
    provenance = {"source": str(src.resolve()), "sha256": file_sha256(src), "layout": model.checkpoint_layout}
    save_checkpoint(dst, model, provenance=provenance)
    summary = {"out": str(dst), "model": model.model_name, "model_args": model.model_args,
               "parameters": parameter_count(model), "provenance": provenance}
    if args.json:
        emit_json(summary)
    else:
        print(f"wrote {dst}: {model.model_name} ({summary['parameters']:,} parameters) from {src} "
              f"({provenance['layout']} layout, sha256 {provenance['sha256'][:16]}...)", file=sys.stderr)
    return 0
