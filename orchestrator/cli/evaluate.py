"""`orchestrate evaluate`: score one model (a checkpoint, or the untrained `sgbm` baseline) or a folder of
predictions on one benchmark under a named protocol — the same code the evaluation jobs run."""
from __future__ import annotations

import argparse
import math
import sys

from orchestrator.cli.common import add_dataset_arguments, emit_json, parse_model_args, progress, resolve_dataset

EPILOG = """\
Predictor (exactly one):
  --checkpoint C [--model M [--model-args JSON]]
                               a trained model: our checkpoints (train/import-checkpoint), OpenStereo files
                               ({model_state: ...}, with or without DDP's module. prefix) or plain state dicts,
                               loaded strictly into M. M is required for foreign files and must match the model an
                               own checkpoint records; the model is never taken from an import path in a file.
  --model sgbm [--model-args JSON]   an untrained classical baseline
  --predictions DIR            "bring your own predictions": DIR/<name>.pfm, or DIR/<name>.png (16-bit, x256),
                               <name> = the sample's name (KITTI 000046_10, MiddEval3 Motorcycle, ETH3D
                               delivery_area_1l); --save-predictions writes this layout.

Protocols (--protocol, default: the configuration's for a configured NAME; results always name theirs):
  stereo-anything (default, the paper): 0 < gt < 192; KITTI D1 on all GT pixels (disp_occ), Middlebury Bad 2 and
                  ETH3D Bad 1 on non-occluded pixels; percentage per image, then the mean; KITTI padded to
                  384x1248, others to a multiple of 32.
  igev:           KITTI >3 px pooled over all pixels (reported as metric "bad3"), Middlebury nocc Bad 2,
                  ETH3D nocc Bad 1 (no 192 cap), per image; inputs padded (centred) to a multiple of 32.
  raft-stereo:    KITTI gt > 0, >3 px pooled ("bad3"); Middlebury Bad 2 / ETH3D Bad 1 on every GT pixel
                  (occluded included), no 192 cap, per image.
An image without any scored pixel gets null metrics, is left out of the mean and is reported on stderr.

Examples:
  orchestrate evaluate --benchmark kitti15 --format kitti15 --root data/KITTI2015 --checkpoint runs/x/final.pt
  orchestrate evaluate --benchmark middlebury --format middlebury --root data/MiddEval3 --model sgbm --json
  orchestrate evaluate KITTI2015 --predictions preds/ --protocol igev   (a dataset named in experiments.yaml)
"""


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "evaluate", help="zero-shot evaluation of a checkpoint, sgbm or a prediction folder on one benchmark",
        description="Evaluate one predictor on one benchmark dataset (a configured NAME, or --format F --root R) "
                    "under a named protocol; prints a per-image table, or one JSON object with --json.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_dataset_arguments(p)
    p.add_argument("--benchmark", default=None, metavar="B",
                   help="kitti12 | kitti15 | middlebury | eth3d (default: a configured NAME's benchmark, or the "
                        "dataset's format when it is one)")
    p.add_argument("--checkpoint", metavar="C", help="model weights: our checkpoint (.pt, `orchestrate train`), an "
                                                     "OpenStereo checkpoint or a plain state dict")
    p.add_argument("--model", metavar="M", help="model name: with --checkpoint the model to build (required for "
                                                "OpenStereo/state-dict files), alone an untrained baseline (sgbm)")
    p.add_argument("--model-args", metavar="JSON", default=None,
                   help="arguments of --model, as a JSON object (e.g. '{\"block_size\": 7}'); with --checkpoint "
                        "they replace the ones the checkpoint records")
    p.add_argument("--predictions", metavar="DIR", help="score the disparity files in DIR instead of a model")
    p.add_argument("--protocol", default=None, metavar="P",
                   help="stereo-anything | igev | raft-stereo (default: the configuration's protocol for a "
                        "configured NAME, else stereo-anything)")
    p.add_argument("--save-predictions", metavar="DIR", help="write each prediction as DIR/<name>.pfm")
    p.add_argument("--save-colour", metavar="DIR", help="write colour-mapped predictions as DIR/<name>.png")
    p.add_argument("--device", default="auto", help="auto (cuda when available) | cpu | cuda | cuda:N")
    p.add_argument("--precision", default="fp32", choices=["fp32", "bf16", "fp16"],
                   help="autocast precision of the model on CUDA (default: fp32)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.set_defaults(func=run)


def _device(spec: str):
    import torch
    from stereo.errors import EvaluationError

    if spec == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(spec)
    except RuntimeError:
        raise EvaluationError(f"--device {spec!r} is not a device (auto, cpu, cuda, cuda:N)") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise EvaluationError(f"--device {spec}: CUDA is not available on this machine")
    return device


def _predictor(args):
    """The model or prediction folder the arguments name (StereoError for a bad combination)."""
    from stereo.errors import ModelError, StereoError

    if args.predictions:
        if args.checkpoint or args.model:
            raise StereoError("give either --predictions or a model (--checkpoint / --model), not both")
        from stereo.evaluate import PredictionFolder
        return PredictionFolder(args.predictions)
    from stereo.models import create_model, load_model
    if args.checkpoint:
        model_args = parse_model_args(args.model_args) if args.model_args else None   # None: the ones our checkpoints record
        return load_model(args.checkpoint, model_name=args.model, model_args=model_args)
    if not args.model:
        raise StereoError("name what to evaluate: --checkpoint C, --model sgbm or --predictions DIR")
    model = create_model(args.model, **(parse_model_args(args.model_args) if args.model_args else {}))
    if getattr(model, "trainable", True) and any(True for _ in model.parameters()):
        raise ModelError(f"model {args.model!r} has learned weights: give --checkpoint (only untrained baselines "
                         f"such as sgbm are evaluated without one)")
    return model


def _configured(args) -> tuple[str | None, str | None]:
    """(benchmark, protocol) that a configured NAME brings with it; (None, None) with --format/--root."""
    if getattr(args, "format", None) or not getattr(args, "name", None):
        return None, None
    from orchestrator.cli._locate import load_config
    config = load_config(args)
    return config.dataset(args.name).benchmark, config.protocol


def _benchmark(args, dataset, configured: str | None) -> str:
    from stereo.errors import EvaluationError
    from stereo.protocols import BENCHMARKS

    if args.benchmark:
        if args.benchmark not in BENCHMARKS:
            raise EvaluationError(f"unknown benchmark {args.benchmark!r}; known: {', '.join(BENCHMARKS)}")
        return args.benchmark
    if configured in BENCHMARKS:
        return configured
    family = getattr(getattr(dataset, "family", None), "id", None)
    if family in BENCHMARKS:
        return family
    raise EvaluationError(f"dataset {dataset.name!r} (format {family!r}) is not a benchmark format: "
                          f"give --benchmark ({', '.join(BENCHMARKS)})")


def format_table(result) -> str:
    """A readable per-image table with the mean and the headline metric."""
    def fmt(x):
        return "   n/a" if math.isnan(x) else f"{x:6.2f}"
    width = max([len("mean"), *(len(im.name) for im in result.images)])
    head = f"{'image':<{width}}  {'pixels':>8}  {'EPE':>6}  {'D1':>6}  {'Bad1':>6}  {'Bad2':>6}  {'Bad3':>6}"
    lines = [head, "-" * len(head)]
    for im in result.images:
        lines.append(f"{im.name:<{width}}  {im.valid_pixels:>8}  " + "  ".join(fmt(getattr(im, m)) for m in
                                                                              ("epe", "d1", "bad1", "bad2", "bad3")))
    lines.append("-" * len(head))
    lines.append(f"{'mean':<{width}}  {sum(im.valid_pixels for im in result.images):>8}  "
                 + "  ".join(fmt(result.mean[m]) for m in ("epe", "d1", "bad1", "bad2", "bad3")))
    lines.append(f"{result.benchmark} ({result.protocol}): {result.metric} = {result.value:.4f}"
                 f" over {len(result.images) - len(result.empty_images)} images")
    return "\n".join(lines)


def run(args) -> int:
    from stereo.evaluate import evaluate
    from stereo.protocols import DEFAULT_PROTOCOL, get_protocol

    configured_benchmark, configured_protocol = _configured(args)
    protocol = get_protocol(args.protocol or configured_protocol or DEFAULT_PROTOCOL)
    device = _device(args.device) if not args.predictions else None
    predictor = _predictor(args)
    dataset = resolve_dataset(args)
    benchmark = _benchmark(args, dataset, configured_benchmark)
    result = evaluate(predictor, dataset, benchmark, protocol, save_predictions=args.save_predictions,
                      save_colour=args.save_colour, progress=progress, device=device, precision=args.precision)
    if result.empty_images:
        print(f"orchestrate: warning: {len(result.empty_images)} image(s) without any pixel scored by {protocol.name} "
              f"(null metrics, left out of the mean): {', '.join(result.empty_images)}", file=sys.stderr)
    if args.json:
        emit_json(result.to_dict())
    else:
        print(format_table(result))
    return 0
