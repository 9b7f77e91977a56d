"""`orchestrate models list | import-checkpoint | bench | export`: the built-in models, bringing foreign weights
(OpenStereo's model zoo, plain state dicts) into the project's checkpoint format with their provenance, step
timings for dry-run estimates, and a trained model as ONNX / TorchScript (the work is in `stereo.models.export`)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from orchestrator.cli.common import emit_json, parse_model_args
from stereo.errors import ModelError
from stereo.export_formats import DEFAULT_SIZE, FORMATS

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
    imp.add_argument("--partial", action="store_true",
                     help="load only the tensors that fit by name and shape (a checkpoint with another head), "
                          "print what did not load; the rest keeps the model's initialisation (seed 0). DST then "
                          "loads strictly, e.g. as pretrain.checkpoint")
    imp.add_argument("--force", action="store_true", help="replace DST if it exists")
    imp.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    bench = actions.add_parser(
        "bench", help="measure a model's training-step and evaluation seconds; store them for dry runs",
        description="Times the trainer's own step (forward, the model's loss, backward, clipping, AdamW) on a fixed "
                    "synthetic batch of --batch x --crop, and one evaluation forward of a pair at the crop size, "
                    "on --device; the medians are stored (by model, device name, batch, crop and precision, a "
                    "later measurement replacing an earlier one) in the store of the located configuration (else "
                    "--store / RESULTS/experiments.db). `rank|mix|demo --dry-run` turn them into hours. The data "
                    "loader is not timed.",
        epilog="Examples:\n  orchestrate models bench corr2d-s --device cpu --batch 2 --crop 96x192\n"
               "  orchestrate models bench nmrf-swint --device cuda --batch 2 --crop 352x640 --precision bf16\n",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    bench.add_argument("name", metavar="NAME", help="a registered model (models list)")
    bench.add_argument("--device", default=None, help="cpu, cuda or cuda:N (default: cuda when present, else cpu)")
    bench.add_argument("--batch", type=int, default=2, help="training batch size on this device (default 2)")
    bench.add_argument("--crop", default="256x512", metavar="HxW", help="training crop and evaluation size "
                                                                        "(default 256x512)")
    bench.add_argument("--steps", type=int, default=5, help="timed training steps, after 2 warm-up steps (default 5)")
    bench.add_argument("--precision", default="fp32", choices=("fp32", "bf16", "fp16"),
                       help="fp32, or the trainer's CUDA autocast (amp) bf16 / fp16 (default fp32)")
    bench.add_argument("--model-args", default=None, metavar="JSON", help="model arguments as a JSON object")
    bench.add_argument("--json", action="store_true", help="print one JSON object on stdout: the measurement")
    register_export(actions)
    parser.set_defaults(func=run)


def register_export(actions) -> None:
    exp = actions.add_parser(
        "export", help="write a trained model as ONNX or TorchScript for deployment",
        description="Loads CKPT strictly into NAME and writes a network taking (left, right) - float32 1x3xHxW (batch 1), "
                    "ImageNet-normalised RGB - and returning 1x1xHxW disparity in px. Height and width are dynamic "
                    "in multiples of the model's divisor (32): pad other images bottom/right by edge replication "
                    "and crop back, as `orchestrate evaluate` does. The written file is then run (onnxruntime on "
                    "CPU, or the TorchScript archive) at the export size and one other size against PyTorch and "
                    "the largest differences printed. ONNX needs the onnx extra: pip install "
                    "'stereo-anything-orchestrator[onnx]'. On any error nothing is written and the exit status is 2.",
        epilog="Example:\n  orchestrate models export lightstereo-s --checkpoint sceneflow_s.pt --format onnx "
               "--out lightstereo_s.onnx\n", formatter_class=argparse.RawDescriptionHelpFormatter)
    exp.add_argument("name", metavar="NAME", help="the model the checkpoint holds (models list)")
    exp.add_argument("--checkpoint", required=True, metavar="CKPT", help="checkpoint (any layout models loads)")
    exp.add_argument("--format", choices=FORMATS, default="onnx", help="onnx (default) or torchscript")
    exp.add_argument("--height", type=int, default=DEFAULT_SIZE[0], help=f"example height (default {DEFAULT_SIZE[0]})")
    exp.add_argument("--width", type=int, default=DEFAULT_SIZE[1], help=f"example width (default {DEFAULT_SIZE[1]})")
    exp.add_argument("--model-args", default=None, metavar="JSON",
                     help="model arguments (default: the ones our checkpoints record, else the model's defaults)")
    exp.add_argument("--out", default=None, metavar="FILE", help="file to write (default: CKPT with .onnx / .pt)")
    exp.add_argument("--no-check", action="store_true", help="skip running the written file against PyTorch")
    exp.add_argument("--json", action="store_true", help="print one JSON object on stdout: the summary")


def run(args) -> int:
    return {"list": run_list, "import-checkpoint": run_import, "bench": run_bench,
            "export": run_export}[args.models_action](args)


def run_export(args) -> int:
    from stereo.models.export import export_checkpoint

    summary = export_checkpoint(args.name, args.checkpoint, args.format, out=args.out, height=args.height,
                                width=args.width, check=not args.no_check,
                                model_args=None if args.model_args is None else parse_model_args(args.model_args))
    if args.json:
        emit_json(summary)
        return 0
    checks = "; ".join(f"{c['size'][0]}x{c['size'][1]}: max |diff| {c['max_abs_diff_px']:.2e} px"
                       for c in summary.get("checks", []))
    print(f"wrote {summary['out']}: {summary['model']} as {summary['format']} (H, W dynamic, multiples of "
          f"{summary['size_divisor']}){'; against PyTorch: ' + checks if checks else ''}", file=sys.stderr)
    return 0


def run_bench(args) -> int:
    from orchestrator.cli.train import parse_crop
    from stereo.errors import StereoError
    crop = parse_crop(args.crop)
    if args.batch < 1 or args.steps < 1:
        raise StereoError(f"--batch and --steps must be at least 1, got --batch {args.batch}, --steps {args.steps}")
    model_args = parse_model_args(args.model_args) if args.model_args else {}
    from stereo.timing import measure_step, resolve_device
    device = resolve_device(args.device)        # an absent device is refused before anything is built
    from stereo.models import list_models
    if args.name not in list_models() and ":" not in args.name:
        raise ModelError(f"unknown model {args.name!r}; known: {', '.join(list_models())}")
    from orchestrator.cli._locate import locate
    from orchestrator.store import Store
    from orchestrator.running import timings
    url = locate(args).store_url
    store = Store(url, create=True)             # opened first: a store that cannot be written fails in a second
    try:
        measured = measure_step(args.name, model_args, device=str(device), batch=args.batch, crop=crop,
                                precision=args.precision, steps=args.steps)
        timings.record(store, measured)
    finally:
        store.close()
    from orchestrator.secrets import mask_url
    measured["store"] = mask_url(url)
    if args.json:
        emit_json(measured)
        return 0
    train = (f"{measured['train_step_s']:.4g} s per training step" if measured["train_step_s"] is not None
             else "no training step (not trainable)")
    print(f"{args.name} on {measured['device_name']}, batch {args.batch}, crop {crop[0]}x{crop[1]}, "
          f"{args.precision}: {train}, {measured['eval_s']:.4g} s per evaluation pair (median of {args.steps}); "
          f"stored in {measured['store']}")
    return 0


def parameter_count(model) -> int:
    return sum(p.numel() for p in model.parameters())


def model_rows() -> list[dict]:
    """One row per registered model (name, parameters with default arguments, description, layouts), from the
    catalog cache (`stereo.model_catalog`): no model is built unless a model's source changed."""
    from stereo.model_catalog import model_catalog
    return model_catalog()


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
    import torch

    from stereo.datasets.base import file_sha256
    from stereo.models import load_model, save_checkpoint

    src, dst = Path(args.src), Path(args.out)
    if dst.exists() and not args.force:
        raise ModelError(f"{dst} exists: choose another --out or give --force")
    if dst.resolve() == src.resolve():
        raise ModelError(f"--out {dst} is the source file itself")
    model_args = None if args.model_args is None else parse_model_args(args.model_args)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)      # what a partial load leaves is the model's initialisation, the same every time
        model = load_model(src, model_name=args.model, model_args=model_args, strict=not args.partial)
    provenance = {"source": str(src.resolve()), "sha256": file_sha256(src), "layout": model.checkpoint_layout,
                  **({"partial": True} if args.partial else {})}
    save_checkpoint(dst, model, provenance=provenance)
    summary = {"out": str(dst), "model": model.model_name, "model_args": model.model_args,
               "parameters": parameter_count(model), "provenance": provenance}
    if args.json:
        emit_json(summary)
    else:
        print(f"wrote {dst}: {model.model_name} ({summary['parameters']:,} parameters) from {src} "
              f"({provenance['layout']} layout, sha256 {provenance['sha256'][:16]}...)", file=sys.stderr)
    return 0
