"""Checkpoint files: reading any supported layout, strict loading, and writing our own format.

Our format is a plain dict `{model_name, model_args, model_state, ...}` written atomically (training checkpoints
add optimizer, scheduler, scaler, RNG states and the data position, see `stereo.train`). Foreign files are
recognised by their layout (`detect_layout`):

- `stereo`: our own checkpoints (a dict with `model_name`, `model_args`, `model_state`);
- `openstereo`: OpenStereo's trainer files (`{epoch, model_state, optimizer_state, ...}`; `model` when there is
  no `model_state`), with or without DDP's `module.` key prefix;
- `state_dict`: a plain state dict (names → tensors), with or without the prefix.

A checkpoint is data. Every file is read with `torch.load(weights_only=True)`; the model is always built from
the caller's (the configuration's or `--model`'s) name, never from a name stored in the file, so loading never
imports code: a recorded name that disagrees with the configured one is refused naming both, and a recorded
import-path model is never resolved.
"""
from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path
from typing import Any

import torch
from torch import nn

from stereo.errors import ModelError
from stereo.model_files import INIT_ONLY_ARGS
from stereo.models.registry import canonical_name, create_model, is_import_path

REQUIRED = ("model_name", "model_args", "model_state")
LAYOUTS = ("stereo", "openstereo", "state_dict")
DDP_PREFIX = "module."
SHOWN_KEYS = 5


def atomic_torch_save(obj: Any, path: str | os.PathLike) -> Path:
    """`torch.save` to a temporary file beside `path`, then `os.replace`: a crash never leaves half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            torch.save(obj, fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def _bare(model: nn.Module) -> nn.Module:
    bare = getattr(model, "module", model)
    return getattr(bare, "_orig_mod", bare)


def model_state(model: nn.Module) -> dict[str, torch.Tensor]:
    """The state dict of the bare model (unwrapping DDP / torch.compile wrappers), on CPU."""
    return {k: v.detach().cpu() for k, v in _bare(model).state_dict().items()}


def save_checkpoint(path, model: nn.Module, model_name: str | None = None, model_args: dict | None = None,
                    **extra) -> Path:
    """Write `{model_name, model_args, model_state, **extra}` atomically; name/args default to the ones
    `create_model` attached to the model."""
    bare = _bare(model)
    name = model_name or getattr(bare, "model_name", None)
    if not name:
        raise ModelError("save_checkpoint needs model_name (the model was not made by create_model)")
    args = dict(model_args if model_args is not None else getattr(bare, "model_args", {}))
    return atomic_torch_save({"model_name": name, "model_args": args, "model_state": model_state(model), **extra},
                             path)


EXPECTED = "expected a PyTorch checkpoint written by torch.save (a zip archive, or the older pickle format)"
TEXT_PREVIEW = 40


def sniff_file(path: Path) -> tuple[str, str]:
    """(kind, what was found) from a file's first bytes, without unpickling anything: kind is "empty", "zip",
    "pickle", "text" or "binary"."""
    with open(path, "rb") as fh:
        head = fh.read(512)
    if not head:
        return "empty", "an empty file (0 bytes)"
    if head.startswith((b"PK\x03\x04", b"PK\x05\x06")):
        return "zip", "a zip archive"
    if head[0] == 0x80 and len(head) > 1 and 2 <= head[1] <= 5:
        return "pickle", "a pickle"
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError as exc:       # a multi-byte character cut at byte 512 is still text
        text = head[:exc.start].decode("utf-8") if exc.start >= len(head) - 3 else None
    if text is not None and all(c.isprintable() or c in "\t\r\n" for c in text):
        first = text.strip().splitlines()[0] if text.strip() else ""
        shown = first[:TEXT_PREVIEW] + ("…" if len(first) > TEXT_PREVIEW else "")
        return "text", f"text ({shown!r})" if shown else "text (blank)"
    return "binary", f"binary data beginning {head[:8].hex(' ')}"


def _load_failure(kind: str, found: str, exc: Exception) -> str:
    """Why torch could not load a zip or pickle, in our words: never torch's advice on unsafe loading."""
    text = str(exc)
    if "Unsupported global" in text or "Unsupported operand" in text:
        name = text.split("GLOBAL ", 1)[1].split()[0] if "GLOBAL " in text else "a Python object"
        return (f"not weights only): found {found} that names the Python object {name}, which is never loaded "
                f"(a checkpoint is data: tensors, numbers, strings, containers)")
    if isinstance(exc, EOFError) or "central directory" in text or "failed reading" in text:
        return f"truncated, corrupt): found {found} that ends early or is damaged"
    return f"truncated, corrupt): found {found} that torch cannot read ({type(exc).__name__})"


def read_file(path, map_location: str | torch.device = "cpu", mmap: bool = False) -> Any:
    """`torch.load(weights_only=True)` of any checkpoint. A missing file, or one that is not a checkpoint
    (empty, text, neither zip nor pickle, truncated, holding code objects) → one-line ModelError: the file, what
    was found, what is expected. `mmap`: a zip-format file's tensors stay on disk until touched."""
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"checkpoint {path} does not exist")
    kind, found = sniff_file(path)
    if kind in ("empty", "text", "binary"):
        problem = "empty" if kind == "empty" else "not a zip/pickle"
        raise ModelError(f"checkpoint {path} cannot be read as weights ({problem}): found {found}; {EXPECTED}")
    try:
        return torch.load(path, map_location=map_location, weights_only=True, mmap=mmap and kind == "zip")
    except Exception as exc:  # torch raises many types for truncated / foreign / code-carrying files
        raise ModelError(f"checkpoint {path} cannot be read as weights ({_load_failure(kind, found, exc)}; "
                         f"{EXPECTED}") from None


def _is_state_dict(obj: Any) -> bool:
    return isinstance(obj, dict) and bool(obj) and all(isinstance(k, str) and torch.is_tensor(v)
                                                        for k, v in obj.items())


def strip_ddp_prefix(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Drop one leading `module.` from every key that has it, when any key has it (as OpenStereo's loader does)."""
    if not any(k.startswith(DDP_PREFIX) for k in state):
        return state
    return {(k[len(DDP_PREFIX):] if k.startswith(DDP_PREFIX) else k): v for k, v in state.items()}


def detect_layout(obj: Any, path) -> tuple[str, dict[str, torch.Tensor], str | None]:
    """(layout, state dict, recorded model name or None) of a loaded checkpoint object; ModelError otherwise."""
    if isinstance(obj, dict) and all(k in obj for k in REQUIRED) and _is_state_dict(obj["model_state"]):
        name = obj["model_name"]
        return "stereo", strip_ddp_prefix(obj["model_state"]), name if isinstance(name, str) else repr(name)
    if isinstance(obj, dict):
        for key in ("model_state", "model"):
            if key in obj and _is_state_dict(obj[key]):
                return "openstereo", strip_ddp_prefix(obj[key]), None
        if _is_state_dict(obj):
            return "state_dict", strip_ddp_prefix(obj), None
    keys = sorted(map(str, obj))[:10] if isinstance(obj, dict) else type(obj).__name__
    raise ModelError(f"checkpoint {path} holds no model weights in a known layout ({', '.join(LAYOUTS)}): "
                     f"found {keys}")


def read_state_dict(path) -> dict[str, torch.Tensor]:
    """The weights of a file in any supported layout (for backbone weights: no model name is checked)."""
    return detect_layout(read_file(path), path)[1]


def _few(items: list[str]) -> str:
    return ", ".join(items[:SHOWN_KEYS]) + (f" and {len(items) - SHOWN_KEYS} more" if len(items) > SHOWN_KEYS else "")


def strict_mismatch(own: dict[str, torch.Tensor], state: dict[str, torch.Tensor]) -> str | None:
    """What keeps `state` from loading strictly into a model whose state dict is `own` (None when it fits)."""
    _, report = partial_state(own, state)
    parts = [f"{len(report['missing'])} missing keys ({_few(report['missing'])})" if report["missing"] else "",
             f"{len(report['unexpected'])} unexpected keys ({_few(report['unexpected'])})" if report["unexpected"] else "",
             f"{len(report['shape'])} shape mismatches ({_few(report['shape'])})" if report["shape"] else ""]
    return "; ".join(p for p in parts if p) or None


def partial_state(own: dict[str, torch.Tensor], state: dict[str, torch.Tensor]
                  ) -> tuple[dict[str, torch.Tensor], dict[str, list[str]]]:
    """The entries of `state` that fit `own` by name and shape, and what does not fit: {"missing": keys of the
    model the file lacks, "unexpected": keys of the file the model lacks, "shape": "key (file) vs model (shape)"}."""
    fits = {k: v for k, v in state.items() if k in own and tuple(v.shape) == tuple(own[k].shape)}
    report = {"missing": [k for k in own if k not in state],
              "unexpected": [k for k in state if k not in own],
              "shape": [f"{k} {tuple(state[k].shape)} vs model {tuple(v.shape)}" for k, v in own.items()
                        if k in state and k not in fits]}
    return fits, report


def partial_summary(loaded: int, total: int, report: dict[str, list[str]]) -> str:
    """One line: how many tensors a partial load set, and the keys it left (first five of each kind)."""
    parts = [f"{len(report['missing'])} missing ({_few(report['missing'])})" if report["missing"] else "",
             f"{len(report['unexpected'])} unexpected ({_few(report['unexpected'])})" if report["unexpected"] else "",
             f"{len(report['shape'])} of another shape ({_few(report['shape'])})" if report["shape"] else ""]
    return f"{loaded} of {total} tensors loaded; " + ("; ".join(p for p in parts if p) or "nothing left out")


def load_weights(model: nn.Module, state: dict[str, torch.Tensor], source: str = "checkpoint",
                 strict: bool = True) -> nn.Module:
    """Load a state dict strictly; missing/unexpected keys or shape mismatches become one clear ModelError.

    `strict=False` (fine-tuning from a checkpoint with another head) loads every entry that fits by name and
    shape, leaves the rest of the model as it is and prints one line to stderr naming what did not load; a file
    of which nothing fits is still refused.
    """
    own = model.state_dict()
    if strict:
        problem = strict_mismatch(own, state)
        if problem:
            raise ModelError(f"{source} does not match model "
                             f"{getattr(model, 'model_name', type(model).__name__)!r}: " + problem)
        model.load_state_dict(state, strict=True)
        return model
    fits, report = partial_state(own, state)
    if not fits:
        raise ModelError(f"{source}: no tensor fits model {getattr(model, 'model_name', type(model).__name__)!r} "
                         f"by name and shape, not even partially: {strict_mismatch(own, state)}")
    model.load_state_dict(fits, strict=False)
    print(f"{source}: partial load: {partial_summary(len(fits), len(own), report)}", file=sys.stderr)
    return model


def model_mismatch(state: dict[str, torch.Tensor], model_name: str, model_args: dict | None = None) -> str | None:
    """What keeps `state` from loading strictly into `model_name(**model_args)` (None when it fits), the model
    built on the meta device (no memory for its weights) where its code allows; init-only arguments dropped."""
    return strict_mismatch(_model_state(model_name, model_args), state)


def partial_mismatch(state: dict[str, torch.Tensor], model_name: str, model_args: dict | None = None) -> str | None:
    """What keeps `state` from loading even partially (`strict=False`) into `model_name(**model_args)`: None when
    at least one tensor fits by name and shape."""
    own = _model_state(model_name, model_args)
    fits, _ = partial_state(own, state)
    return None if fits else f"no tensor fits by name and shape: {strict_mismatch(own, state)}"


def _model_state(model_name: str, model_args: dict | None) -> dict[str, torch.Tensor]:
    """The state dict of `model_name(**model_args)` (init-only arguments dropped), built on the meta device (no
    memory for its weights) where its code allows."""
    args = {k: v for k, v in (model_args or {}).items() if k not in INIT_ONLY_ARGS}
    try:
        with torch.device("meta"):
            return create_model(model_name, **args).state_dict()
    except ModelError:
        raise
    except Exception:   # a model whose construction computes with tensors: build it for real
        return create_model(model_name, **args).state_dict()


def load_checkpoint(path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read one of our own checkpoints (resuming needs its optimizer and RNG state); other files → ModelError."""
    ckpt = read_file(path, map_location)
    if not isinstance(ckpt, dict) or any(k not in ckpt for k in REQUIRED):
        keys = sorted(map(str, ckpt)) if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ModelError(f"checkpoint {path} is not a stereo checkpoint: needs {', '.join(REQUIRED)}, has {keys}")
    return ckpt


def check_recorded_model(path, recorded: str | None, model_name: str) -> None:
    """Refuse a checkpoint whose recorded model is not `model_name` (canonical: a registered name or an import
    path). Only the names are compared; nothing is imported."""
    if recorded is not None and recorded != model_name:
        raise ModelError(f"checkpoint {path} holds model {recorded!r}, not {model_name!r} (the model asked for)")


def recorded_model(path) -> str | None:
    """The model name our own checkpoint records (None for OpenStereo files and plain state dicts, which record
    none); ModelError for an unreadable file. Reads data only."""
    return detect_layout(read_file(path), path)[2]


def load_into(model: nn.Module, path, model_name: str, map_location: str | torch.device = "cpu",
              role: str = "checkpoint", strict: bool = True) -> str:
    """Load the weights of `path` (any layout) into `model`, built by the caller as `model_name`; returns the
    layout found. `role` names the file in messages (e.g. "init checkpoint"). Strict unless `strict=False`
    (`load_weights`: a partial load, for fine-tuning from a checkpoint with another head)."""
    layout, state, recorded = detect_layout(read_file(path, map_location), path)
    check_recorded_model(path, recorded, getattr(model, "model_name", None) or canonical_name(model_name)[0])
    load_weights(model, state, source=f"{role} {path} ({layout} layout)", strict=strict)
    return layout


def load_model(path, model_name: str | None = None, model_args: dict | None = None,
               map_location: str | torch.device = "cpu", strict: bool = True) -> nn.Module:
    """The configured model with the weights of `path`, in eval mode.

    `model_name` is the configuration's (or `--model`'s) model. Without it only our own checkpoints of a built-in
    (registered) model are loaded by their recorded name; a recorded import path is refused, never imported.
    `model_args` default to the ones recorded in our own checkpoints ({} for foreign files), less
    `INIT_ONLY_ARGS`. The layout found is left in `model.checkpoint_layout`. `strict=False`: a partial load
    (`load_weights`), the parts the file lacks keep the new model's initialisation.
    """
    obj = read_file(path, map_location)
    layout, state, recorded = detect_layout(obj, path)
    if model_name is None:
        if recorded is None:
            raise ModelError(f"checkpoint {path} ({layout} layout) does not say which model it holds: name it "
                             f"(--model M, or the configuration's model)")
        if is_import_path(recorded):
            raise ModelError(f"checkpoint {path} names the import-path model {recorded!r}; a checkpoint never "
                             f"decides what code runs: name the model (--model M, or the configuration's model)")
        model_name = recorded
    if model_args is None:   # the file's arguments are data; `target` (an import path) is never taken from them
        recorded_args = obj["model_args"] if layout == "stereo" and isinstance(obj["model_args"], dict) else {}
        model_args = {k: v for k, v in recorded_args.items() if k != "target"}
    model_args = {k: v for k, v in model_args.items() if k not in INIT_ONLY_ARGS}
    model_name, model_args = canonical_name(model_name, model_args)   # the `target` spelling → its import path
    check_recorded_model(path, recorded, model_name)
    model = create_model(model_name, **model_args)
    load_weights(model, state, source=f"checkpoint {path} ({layout} layout)", strict=strict)
    model.checkpoint_layout = layout
    return model.eval()
