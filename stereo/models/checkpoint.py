"""Checkpoint files: a plain dict `{model_name, model_args, model_state, ...}` written atomically.

Training checkpoints add optimizer, scheduler, scaler, RNG states and the data position (see `stereo.train`).
Everything stored is plain data or tensors, so files load with `torch.load(weights_only=True)`: opening a
checkpoint never runs code from it.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import torch
from torch import nn

from stereo.errors import ModelError

REQUIRED = ("model_name", "model_args", "model_state")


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


def model_state(model: nn.Module) -> dict[str, torch.Tensor]:
    """The state dict of the bare model (unwrapping DDP / torch.compile wrappers), on CPU."""
    bare = getattr(model, "module", model)
    bare = getattr(bare, "_orig_mod", bare)
    return {k: v.detach().cpu() for k, v in bare.state_dict().items()}


def save_checkpoint(path, model: nn.Module, model_name: str | None = None, model_args: dict | None = None,
                    **extra) -> Path:
    """Write `{model_name, model_args, model_state, **extra}` atomically; name/args default to the ones
    `create_model` attached to the model."""
    bare = getattr(getattr(model, "module", model), "_orig_mod", getattr(model, "module", model))
    name = model_name or getattr(bare, "model_name", None)
    if not name:
        raise ModelError("save_checkpoint needs model_name (the model was not made by create_model)")
    args = dict(model_args if model_args is not None else getattr(bare, "model_args", {}))
    return atomic_torch_save({"model_name": name, "model_args": args, "model_state": model_state(model), **extra},
                             path)


def load_checkpoint(path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a checkpoint dict; a missing, unreadable or foreign file is a ModelError naming it."""
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"checkpoint {path} does not exist")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises many types for truncated / foreign files
        raise ModelError(f"checkpoint {path} cannot be read ({type(exc).__name__}: {exc})") from exc
    if not isinstance(ckpt, dict) or any(k not in ckpt for k in REQUIRED):
        keys = sorted(ckpt) if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ModelError(f"checkpoint {path} is not a stereo checkpoint: needs {', '.join(REQUIRED)}, has {keys}")
    return ckpt


def load_weights(model: nn.Module, state: dict[str, torch.Tensor], source: str = "checkpoint") -> nn.Module:
    """Load a state dict strictly; missing/unexpected keys or shape mismatches become one clear ModelError."""
    own = model.state_dict()
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    shapes = [f"{k} {tuple(state[k].shape)} vs model {tuple(v.shape)}" for k, v in own.items()
              if k in state and tuple(state[k].shape) != tuple(v.shape)]
    if missing or unexpected or shapes:
        def few(items):
            return ", ".join(items[:5]) + (f" and {len(items) - 5} more" if len(items) > 5 else "")
        parts = [f"{len(missing)} missing keys ({few(missing)})" if missing else "",
                 f"{len(unexpected)} unexpected keys ({few(unexpected)})" if unexpected else "",
                 f"{len(shapes)} shape mismatches ({few(shapes)})" if shapes else ""]
        raise ModelError(f"{source} does not match model {getattr(model, 'model_name', type(model).__name__)!r}: "
                         + "; ".join(p for p in parts if p))
    model.load_state_dict(state, strict=True)
    return model


def load_model(path, model_name: str | None = None, map_location: str | torch.device = "cpu") -> nn.Module:
    """The model a checkpoint describes, with its weights, in eval mode.

    `model_name`, when given (e.g. the CLI's `--model`), must match the checkpoint's; otherwise ModelError.
    """
    from stereo.models import canonical_name, create_model

    ckpt = load_checkpoint(path, map_location)
    if model_name is not None and canonical_name(model_name)[0] != ckpt["model_name"]:
        raise ModelError(f"checkpoint {path} holds model {ckpt['model_name']!r}, not {model_name!r}")
    model = create_model(ckpt["model_name"], **ckpt["model_args"])
    load_weights(model, ckpt["model_state"], source=f"checkpoint {path}")
    return model.eval()
