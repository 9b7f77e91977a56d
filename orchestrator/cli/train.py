"""`orchestrate train`: one training run by hand (the same `stereo.train.train` the jobs call).

Rerunning with the same --out resumes from the last checkpoint in it; the final checkpoint is OUT/final.pt.
Several GPUs: `torchrun --nproc_per_node N $(which orchestrate) train ...` (each rank takes its share of the
global batch; rank 0 writes and reports).
"""
from __future__ import annotations

import argparse
import os
import sys

from orchestrator.cli.common import add_dataset_arguments, emit_json, parse_model_args, progress, resolve_dataset
from stereo.errors import StereoError


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "train", help="train (or resume) one model on one or more datasets",
        description="Train one stereo model with the paper's recipe (AdamW, OneCycle, clipping, augmentation) on "
                    "configured datasets (--datasets) or one dataset given by --format/--root. Rerunning with "
                    "the same --out resumes exactly from the last checkpoint; the result is OUT/final.pt.",
        )
    p.add_argument("--model", required=True, help="registered model (see `orchestrate models list`) or "
                                                  "'package.module:callable'")
    p.add_argument("--model-args", default="{}", metavar="JSON", help="model arguments as a JSON object")
    p.add_argument("--datasets", default=None, metavar="D1,D2",
                   help="configured dataset names, concatenated (or give --format/--root for one dataset)")
    add_dataset_arguments(p, allow_name=False)
    p.add_argument("--init", default=None, metavar="CKPT", help="checkpoint to start from (e.g. the SceneFlow model)")
    p.add_argument("--partial", action="store_true",
                   help="with --init: load only the tensors that fit by name and shape (fine-tuning from a "
                        "checkpoint with another head) and print the missing and unexpected keys; default strict")
    p.add_argument("--iters", type=int, required=True, help="training iterations")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (checkpoints, log.jsonl)")
    p.add_argument("--batch-size", type=int, default=16, help="global batch size (split over DDP ranks)")
    p.add_argument("--crop", default="352x640", metavar="HxW", help="training crop, height x width")
    p.add_argument("--lr", type=float, default=5e-4, help="peak learning rate of the OneCycle schedule")
    p.add_argument("--seed", type=int, default=0, help="run seed (data order, augmentation, initialisation)")
    p.add_argument("--clip", choices=["value", "norm", "none"], default="value",
                   help="gradient clipping: by value (the recipe for SceneFlow and mixes), by the total norm (the "
                        "recipe for single-dataset fine-tunes) or none")
    p.add_argument("--clip-max", type=float, default=None, metavar="X",
                   help="clipping threshold (default 0.1 by value, 1.0 by norm)")
    p.add_argument("--checkpoint-every", type=int, default=1000, metavar="N",
                   help="write OUT/last.pt every N iterations (0: only the final checkpoint)")
    p.add_argument("--workers", type=int, default=2, help="data loader worker processes")
    p.add_argument("--amp", choices=["bf16", "fp16"], default=None, help="mixed precision (CUDA only)")
    p.add_argument("--log-every", type=int, default=50, metavar="N", help="write a log.jsonl line every N iterations")
    p.add_argument("--tensorboard", action=argparse.BooleanOptionalAction, default=None,
                   help="TensorBoard scalars (loss, lr, it/s) in OUT/tb (default: on when tensorboard is installed)")
    p.add_argument("--mlflow", default=None, metavar="URI",
                   help="also log the run to MLflow at this tracking URI, e.g. sqlite:///mlflow.db")
    p.add_argument("--compile", action="store_true", help="torch.compile the model")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout: the result")
    p.set_defaults(func=run)


def parse_crop(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise StereoError(f"--crop {text!r}: expected HEIGHTxWIDTH, e.g. 352x640") from None
    if h < 1 or w < 1:
        raise StereoError(f"--crop {text!r}: sizes must be positive")
    return h, w


def training_dataset(args):
    """The dataset the arguments name: --format/--root, or configured names concatenated."""
    if args.format and args.datasets:
        raise StereoError("give either --datasets or --format/--root, not both")
    if args.format:
        return resolve_dataset(args)
    if not args.datasets:
        raise StereoError("name the training data: --datasets D1,D2 (configured names) or --format F --root R")
    from orchestrator.cli._locate import load_config
    config = load_config(args)
    names = [n.strip() for n in args.datasets.split(",") if n.strip()]
    datasets = [config.dataset(name).build() for name in names]
    if len(datasets) == 1:
        return datasets[0]
    from stereo.datasets.mixing import concat
    return concat(datasets)


def _check_model(config) -> None:
    """Fail on an unknown or untrainable model before the (slow) dataset discovery."""
    from stereo.errors import TrainingError
    from stereo.models import create_model
    model = create_model(config.model, **config.model_args)
    if not getattr(model, "trainable", True) or not any(p.requires_grad for p in model.parameters()):
        raise TrainingError(f"model {config.model!r} has no trainable parameters (a classical method); "
                            "evaluate it with `orchestrate evaluate --model` instead")


def _clip_threshold(args) -> dict:
    """--clip-max as the TrainConfig field of the chosen mode."""
    if args.clip_max is None:
        return {}
    if args.clip == "none":
        raise StereoError("--clip-max needs --clip value or --clip norm")
    return {"clip_value" if args.clip == "value" else "max_norm": args.clip_max}


def run(args) -> int:
    from stereo.train import TrainConfig, train

    config = TrainConfig(model=args.model, model_args=parse_model_args(args.model_args), iters=args.iters,
                         batch_size=args.batch_size, crop=parse_crop(args.crop), lr=args.lr, seed=args.seed,
                         init=args.init, init_strict=not args.partial, amp=args.amp, checkpoint_every=args.checkpoint_every,
                         clip_mode=args.clip, **_clip_threshold(args),
                         workers=args.workers, log_every=args.log_every, tensorboard=args.tensorboard,
                         mlflow={"uri": args.mlflow} if args.mlflow else None,
                         compile=args.compile)
    if args.partial and not args.init:
        raise StereoError("--partial needs --init CKPT (it loads part of that checkpoint)")
    config.validate()
    _check_model(config)
    dataset = training_dataset(args)
    main_rank = os.environ.get("RANK", "0") == "0"       # under torchrun only rank 0 reports
    bar = progress(total=config.iters, desc=f"train {config.model}", unit="it", disable=None if main_rank else True)

    def report(done: int, total: int, loss: float) -> None:
        if bar.n == 0 and done > 1:                    # resumed: the rate (and ETA) counts only new iterations
            bar.initial = bar.n = bar.last_print_n = done - 1
        bar.set_postfix(loss=f"{loss:.4f}", refresh=False)
        bar.update(done - bar.n)

    try:
        result = train(config, dataset, args.out, progress=report)
    finally:
        bar.close()
    summary = {"checkpoint": str(result.checkpoint), "iters": result.iters, "final_loss": result.final_loss,
               "seconds": result.seconds}
    if not main_rank:
        return 0
    if args.json:
        emit_json(summary)
    else:
        print(f"trained {config.model} for {result.iters} iterations (final loss {result.final_loss:.4f}, "
              f"{result.seconds:.0f} s): {result.checkpoint}", file=sys.stderr)
    return 0
