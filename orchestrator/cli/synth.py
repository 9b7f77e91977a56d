"""`orchestrate synth`: turn a folder of monocular images and their depth maps into a pseudo-stereo dataset."""
from __future__ import annotations

import argparse
import sys

from orchestrator.cli.common import emit_json, progress

EPILOG = """\
Output (the `pseudo` dataset format, e.g. `orchestrate datasets check --format pseudo --root OUT`):
  OUT/left/<name>.png  OUT/right/<name>.png  OUT/disparity/<name>.pfm  OUT/holes/<name>.png  OUT/manifest.json
<name> is the image's path under --images without its suffix. Depth maps are matched by the same name under
--depth (.npy, 16-bit .png divided by --depth-scale, or .pfm) and must have the image's size.

Sizes: without --width/--height, images smaller than 640x352 are scaled up (aspect kept) to width >= 768 and
height >= 384, as the paper did; others keep their size. With --width W --height H every output is exactly WxH:
scaled (aspect kept) to cover WxH, then centre-cropped.

A second run with the same parameters skips finished images (a killed run is resumed); a run with other
parameters into the same folder is refused. Results do not depend on --workers.

Examples:
  orchestrate synth --images coco/ --depth coco_da2/ --out data/pseudo_coco --workers 8
  orchestrate synth --images imgs/ --depth-model models/depth-anything-v2-small --out out/ --fill telea
  orchestrate synth --images imgs/ --depth d/ --out out/ --fill command --fill-command python inpaint.py
"""


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "synth", help="pseudo-stereo pairs from monocular images and depth (forward warp + hole filling)",
        description="Monocular depth -> disparity (s ~ U[50,192], 1% wide) -> sharpening -> z-buffered "
                    "forward warp -> hole filling, written in the `pseudo` dataset layout.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--images", required=True, metavar="DIR", help="folder of images (searched recursively)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--depth", metavar="DIR", help="folder of precomputed depth maps, matched by name")
    src.add_argument("--depth-model", metavar="DIR",
                     help="local Hugging Face transformers depth-estimation model (needs `transformers`; "
                          "inverse depth; no download)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (pseudo layout)")
    p.add_argument("--depth-kind", default="inverse", choices=["inverse", "metric"],
                   help="inverse depth (Depth Anything, MiDaS; default) or metric depth")
    p.add_argument("--depth-scale", type=float, default=100.0, metavar="X",
                   help="16-bit PNG depth holds value*X (default: 100, as Stereo Anything stored DA-V2 output)")
    p.add_argument("--fill", default="random", choices=["random", "telea", "ns", "none", "command"],
                   help="hole filling: another image colour-matched (default), OpenCV Telea / Navier-Stokes "
                        "inpainting, none (holes stay black), or an external command")
    p.add_argument("--fill-command", nargs=argparse.REMAINDER, metavar="PROGRAM ARGS",
                   help="with --fill command (last option): the program and its arguments; it gets IMAGE MASK "
                        "OUTPUT paths appended, or substituted for {image} {mask} {output}")
    p.add_argument("--seed", type=int, default=0, help="run seed; per-image seeds derive from (seed, name)")
    p.add_argument("--width", type=int, default=None, help="exact output width (with --height)")
    p.add_argument("--height", type=int, default=None, help="exact output height (with --width)")
    p.add_argument("--workers", type=int, default=1, help="parallel processes (default: 1)")
    p.add_argument("--png-compression", type=int, default=1, metavar="0-9",
                   help="PNG compression level of written images (default: 1: fast, lossless)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout: the summary")
    p.set_defaults(func=run)


def run(args) -> int:
    from stereo.pseudo.synth import synthesize

    manifest = synthesize(args.images, args.depth, args.out, depth_kind=args.depth_kind, fill=args.fill,
                          seed=args.seed, width=args.width, height=args.height, workers=args.workers,
                          progress=progress, depth_scale=args.depth_scale, fill_command=args.fill_command,
                          depth_model=args.depth_model, png_compression=args.png_compression)
    summary = {"out": args.out, "images": manifest["count"], "total": manifest["total"],
               "complete": manifest["complete"], "params": manifest["params"]}
    if args.json:
        emit_json(summary)
    else:
        print(f"synth: {manifest['count']} of {manifest['total']} images in {args.out}", file=sys.stderr)
    return 0
