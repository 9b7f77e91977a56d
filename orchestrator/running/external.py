"""External trainers: rank data for a model that lives in another code base, through two command templates.

The model block gives `train_command` and `predict_command` as argument lists with placeholders; they run as
argument lists (never through a shell), their output is captured to a log beside the run, and a failure raises
a `TrainingError` / `EvaluationError` with the log's last lines. The predictions are then scored by the
project's own evaluator (`stereo.evaluate.PredictionFolder`), so every row is measured under one protocol.

Placeholders: {train_list} {train_meta} {init} {iters} {out} {seed} (training); {images_list} {pred_dir}
{checkpoint} (prediction). {init} and {checkpoint} are empty strings when there is none. Write `{{` for a brace.

Files handed to the commands (plain text, whitespace-separated absolute paths; a path containing whitespace is
refused, since foreign code splits lines on it):
- `train_list.txt`: one `left right disp` line per training sample.
- `train_list.json` (sidecar, {train_meta}): {"format": "stereo-train-list", "version": 1, "list", "samples",
  "groups": [{"source", "first_line" (1-based), "count", "decoder", "scale", "invalid"}], "shares" (per-source
  sampling shares or null = plain concatenation), "supervise": "0 < gt < max_disp", "max_disp", "iters", "seed",
  "init"}. Disparity in px of the left view = decode(disp file) / scale, with the decoders of
  `stereo.datasets.families.decoders` (pfm, kitti = 16-bit PNG, png16, sintel, fsd, npy, dsp5, ...). Ground truth
  that no single decoder can express (depth maps, masks) is written once as PFM (0 = no GT) under `train_gt/`.
- `images_list.txt`: one `name left right` line per benchmark sample. The predictor writes
  `{pred_dir}/<name>.pfm` (or a 16-bit PNG of disparity × 256) at the left image's size.

The trainer writes into the directory {out}; its checkpoint is the path named in `{out}/CHECKPOINT` (one line),
else the newest `*.pt|*.pth|*.ckpt|*.tar|checkpoint*` file directly in {out}.
"""
from __future__ import annotations

import ctypes
import json
import signal
import string
import subprocess
import sys
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from stereo.datasets.families.decoders import DECODERS
from stereo.errors import EvaluationError, StereoError, TrainingError
from stereo.io import write_pfm

CHECKPOINT_SUFFIXES = (".pt", ".pth", ".ckpt", ".tar")
SUPERVISE_MAX_DISP = 192.0   # the paper's loss: supervised where 0 < gt < 192
LOG_TAIL_LINES = 20


# ------------------------------------------------------------------------------------------ command lines

def expand_command(template: Sequence[str], values: Mapping[str, object], key: str) -> list[str]:
    """The argument list with placeholders filled; an unknown placeholder names the template key."""
    if isinstance(template, (str, bytes)) or not template:
        raise StereoError(f"model.{key} must be a non-empty list of arguments, got {template!r}")
    formatter = string.Formatter()
    args = []
    for arg in template:
        arg = str(arg)
        try:
            fields = [f for _, f, _, _ in formatter.parse(arg) if f is not None]
        except ValueError as exc:
            raise StereoError(f"model.{key}: bad placeholder in argument {arg!r} ({exc})") from None
        unknown = [f for f in fields if f not in values]
        if unknown:
            raise StereoError(f"model.{key}: unknown placeholder {{{unknown[0]}}} in argument {arg!r}; "
                              f"known: {', '.join('{' + k + '}' for k in values)}")
        args.append(arg.format_map({k: ("" if v is None else str(v)) for k, v in values.items()}))
    return args


def _tail(log: Path, lines: int = LOG_TAIL_LINES) -> str:
    try:
        text = log.read_text(errors="replace").splitlines()
    except OSError:
        return "(no log)"
    return "\n".join(text[-lines:]) if text else "(the command printed nothing)"


def _set_parent_death_signal() -> None:
    """Linux: the command dies with the job process that started it (no orphaned trainer after a kill)."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def run_command(args: list[str], log: Path, error: type[StereoError], what: str) -> None:
    """Run `args` with stdout and stderr captured to `log`; a non-zero exit raises `error` with the log tail.

    An interrupt (Ctrl-C, the scheduler terminating the job) stops the command before propagating.
    """
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "ab") as fh:
        fh.write(f"$ {' '.join(args)}\n".encode())
        fh.flush()
        try:
            proc = subprocess.Popen(args, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                    preexec_fn=_set_parent_death_signal if sys.platform.startswith("linux") else None)
        except OSError as exc:
            raise error(f"{what}: cannot start {args[0]!r} ({exc.strerror or exc})") from None
        try:
            code = proc.wait()
        except BaseException:
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            raise
    if code != 0:
        how = f"was killed by signal {-code}" if code < 0 else f"failed with exit status {code}"
        raise error(f"{what} {how}: {' '.join(args)}\nlast lines of {log}:\n{_tail(log)}")


# -------------------------------------------------------------------------------------------- file lists

def _parts(dataset) -> list:
    """The plain datasets behind a dataset or a mix (a `MixedDataset` has `.datasets`)."""
    return list(getattr(dataset, "datasets", None) or [dataset])


def _plain(path: Path, what: str) -> str:
    text = str(Path(path).resolve())
    if any(c.isspace() for c in text):
        raise StereoError(f"{what} path {text!r} contains whitespace, which the external file lists cannot carry")
    return text


def _named_encoding(ds) -> tuple[str, float] | None:
    """(decoder, scale) that reads this dataset's GT files as its loader does, or None (GT must be converted)."""
    fid = ds.family.id
    if fid in ("kitti12", "kitti15"):
        return "kitti", 256.0
    if fid in ("sceneflow", "middlebury", "middlebury2014", "eth3d"):
        return "pfm", 1.0
    if fid == "sintel":
        return "sintel", 1.0
    if fid == "dynamicreplica" and all(f.extra.get("variant") == "png100" for f in ds.files):
        return "png16", 100.0
    if fid == "list":
        name = ds.options.decoder
        return (name, float(ds.options.scale or DECODERS[name].scale or 1.0)) if name in DECODERS else None
    name = getattr(ds.family, "decoder", None)  # families reading GT with one named decoder (png16 / 100, ...)
    cap = getattr(ds.family, "max_disp", None)
    if name in DECODERS and (cap is None or cap >= SUPERVISE_MAX_DISP):  # a cap above 192 changes no supervised pixel
        return name, float(getattr(ds.family, "scale", None) or 1.0)
    return None


def _encoding_reproduces(ds, decoder: str, scale: float) -> bool:
    """Check on the first sample that `decoder(disp file) / scale` gives the loader's GT where it has GT."""
    sample, files = ds[0], ds.files[0]
    if files.disp is None:
        return False
    try:
        disp, valid = DECODERS[decoder](files.disp, scale)
    except StereoError:
        return False
    if disp.shape != sample["disp"].shape:
        return False
    keep = sample["valid"] & (sample["disp"] < SUPERVISE_MAX_DISP)
    mine = valid & (disp < SUPERVISE_MAX_DISP)
    return bool(np.array_equal(keep, mine) and np.allclose(disp[keep], sample["disp"][keep], atol=1e-4))


def write_train_list(dataset, out_dir: Path, *, iters: int, seed: int, init: Path | None,
                     progress=None) -> tuple[Path, Path]:
    """Write `train_list.txt` and its sidecar `train_list.json` for `dataset` (plain or mixed) into out_dir."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    lines, groups = [], []
    for ds in _parts(dataset):
        if any(f.disp is None for f in ds.files):
            raise StereoError(f"dataset {ds.name!r} has samples without ground truth; it cannot be trained on")
        encoding = _named_encoding(ds)
        if encoding is not None and not _encoding_reproduces(ds, *encoding):
            encoding = None
        first = len(lines) + 1
        if encoding is not None:
            decoder, scale = encoding
            for f in ds.files:
                lines.append(" ".join((_plain(f.left, "left image"), _plain(f.right, "right image"),
                                       _plain(f.disp, "ground-truth"))))
        else:  # convert once to PFM, 0 = no GT
            decoder, scale = "pfm", 1.0
            gt_dir = out_dir / "train_gt" / _safe(ds.name)
            indices = range(len(ds))
            for i in (progress(indices, total=len(ds), desc=f"convert GT {ds.name}") if progress else indices):
                f, sample = ds.files[i], ds[i]
                target = gt_dir / f"{i:07d}.pfm"
                write_pfm(target, np.where(sample["valid"], sample["disp"], 0))
                lines.append(" ".join((_plain(f.left, "left image"), _plain(f.right, "right image"),
                                       _plain(target, "ground-truth"))))
        groups.append({"source": ds.name, "format": ds.family.id, "first_line": first, "count": len(ds.files),
                       "decoder": decoder, "scale": scale, "invalid": DECODERS[decoder].invalid,
                       "converted": encoding is None})
    shares = getattr(dataset, "shares", None)
    list_path, meta_path = out_dir / "train_list.txt", out_dir / "train_list.json"
    list_path.write_text("\n".join(lines) + "\n")
    meta = {"format": "stereo-train-list", "version": 1, "list": str(list_path.resolve()), "samples": len(lines),
            "columns": ["left", "right", "disp"], "groups": groups,
            "shares": None if shares is None else [float(s) for s in shares],
            "supervise": f"0 < gt < {SUPERVISE_MAX_DISP:g}", "max_disp": SUPERVISE_MAX_DISP,
            "iters": int(iters), "seed": int(seed), "init": str(init) if init else None}
    meta_path.write_text(json.dumps(meta, indent=1) + "\n")
    return list_path, meta_path


def write_images_list(dataset, path: Path) -> Path:
    """`images_list.txt`: one `name left right` line per sample (names may contain '/': sub-folders)."""
    lines = []
    for f in dataset.files:
        if any(c.isspace() for c in f.name):
            raise StereoError(f"dataset {dataset.name!r}: sample name {f.name!r} contains whitespace")
        lines.append(" ".join((f.name, _plain(f.left, "left image"), _plain(f.right, "right image"))))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name) or "dataset"


def find_checkpoint(out: Path) -> Path | None:
    """The checkpoint a trainer left in `out` (see the module docstring), or None."""
    pointer = out / "CHECKPOINT"
    if pointer.is_file():
        named = Path(pointer.read_text().strip())
        named = named if named.is_absolute() else out / named
        return named if named.is_file() else None
    found = [p for p in out.iterdir() if p.is_file() and
             (p.suffix in CHECKPOINT_SUFFIXES or p.name.startswith("checkpoint"))]
    return max(found, key=lambda p: (p.stat().st_mtime_ns, p.name)) if found else None


# --------------------------------------------------------------------------------------------- the nodes

def run_external_training(model_config: Mapping, dataset, init: Path | None, iters: int, out_dir: Path,
                          seed: int = 0, progress=None) -> Path:
    """Run the model's `train_command` on `dataset` (plain or mixed); return the checkpoint it produced.

    Writes into out_dir: train_list.txt/.json, train_gt/ (converted GT, if any), external/ ({out}) and
    external_train.log.
    """
    out_dir = Path(out_dir)
    template = model_config.get("train_command")
    if not template:
        raise StereoError("the model has no train_command")
    list_path, meta_path = write_train_list(dataset, out_dir, iters=iters, seed=seed, init=init, progress=progress)
    out = out_dir / "external"
    out.mkdir(parents=True, exist_ok=True)
    values = {"train_list": list_path.resolve(), "train_meta": meta_path.resolve(), "init": init and Path(init).resolve(),
              "iters": int(iters), "out": out.resolve(), "seed": int(seed)}
    args = expand_command(template, values, "train_command")
    log = out_dir / "external_train.log"
    run_command(args, log, TrainingError, "external training")
    checkpoint = find_checkpoint(out)
    if checkpoint is None:
        raise TrainingError(f"external training exited 0 but left no checkpoint in {out} (write {out}/CHECKPOINT "
                            f"naming it, or a *.pt/*.pth/*.ckpt file)\nlast lines of {log}:\n{_tail(log)}")
    return checkpoint


def run_external_predictions(model_config: Mapping, checkpoint: Path | None, dataset, pred_dir: Path) -> Path:
    """Run the model's `predict_command` on every sample of `dataset`; return `pred_dir`, checked complete.

    Writes `<pred_dir>_images.txt` (the images list) and `<pred_dir>.log` beside pred_dir.
    """
    pred_dir = Path(pred_dir)
    template = model_config.get("predict_command")
    if not template:
        raise StereoError("the model has no predict_command")
    pred_dir.mkdir(parents=True, exist_ok=True)
    images = write_images_list(dataset, pred_dir.with_name(pred_dir.name + "_images.txt"))
    values = {"images_list": images.resolve(), "pred_dir": pred_dir.resolve(),
              "checkpoint": checkpoint and Path(checkpoint).resolve()}
    log = pred_dir.with_name(pred_dir.name + ".log")
    run_command(expand_command(template, values, "predict_command"), log, EvaluationError, "external prediction")
    missing = [f.name for f in dataset.files
               if not any((pred_dir / f"{f.name}{s}").is_file() for s in (".pfm", ".png"))]
    if missing:
        shown = ", ".join(missing[:5]) + (f" and {len(missing) - 5} more" if len(missing) > 5 else "")
        raise EvaluationError(f"external prediction wrote no prediction for {len(missing)} of {len(dataset.files)} "
                              f"samples of {dataset.name!r} in {pred_dir}: {shown}\nlast lines of {log}:\n{_tail(log)}")
    return pred_dir


__all__ = ["run_external_training", "run_external_predictions", "write_train_list", "write_images_list",
           "expand_command", "find_checkpoint"]

