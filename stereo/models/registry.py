"""The model registry itself: `register_model`, `create_model`, `list_models`, `canonical_name` (see the package
docstring for the model contract). Below `checkpoint`, which builds the model a checkpoint names through it."""
from __future__ import annotations

import importlib
import inspect
import pkgutil
from dataclasses import dataclass
from typing import Any, Callable

from torch import nn

from stereo.errors import ModelError
from stereo.models.plugin import import_callable

DEFAULT_MAX_DISP = 192


@dataclass(frozen=True)
class ModelEntry:
    name: str
    factory: Callable[..., nn.Module]
    description: str


_MODELS: dict[str, ModelEntry] = {}
_loaded = False


def register_model(name: str | Callable | None = None, *, description: str | None = None):
    """Register a model factory (class or function) under `name` (default: the factory's name).

    The description defaults to the first line of the factory's docstring. Use as `@register_model("x")`
    or bare `@register_model`.
    """
    def wrap(factory: Callable[..., nn.Module]):
        key = name if isinstance(name, str) else factory.__name__
        doc = description or (inspect.getdoc(factory) or "").strip().splitlines()
        text = doc if isinstance(doc, str) else (doc[0] if doc else "")
        if key in _MODELS and _MODELS[key].factory is not factory:
            raise ValueError(f"model {key!r} registered twice")
        _MODELS[key] = ModelEntry(key, factory, text)
        return factory

    if callable(name) and not isinstance(name, str):
        return wrap(name)
    return wrap


def _load_builtin() -> None:
    global _loaded
    if _loaded:
        return
    _loaded = True
    package = importlib.import_module(__package__)
    for info in sorted(pkgutil.iter_modules(package.__path__), key=lambda m: m.name):
        if not info.name.startswith("_"):
            importlib.import_module(f"{__package__}.{info.name}")


def list_models() -> dict[str, str]:
    """Every registered model name with its one-line description, sorted by name."""
    _load_builtin()
    return {k: _MODELS[k].description for k in sorted(_MODELS)}


def is_import_path(name: str) -> bool:
    return ":" in name


def canonical_name(name: str, args: dict[str, Any] | None = None) -> tuple[str, dict[str, Any]]:
    """Resolve the `target` spelling to the import-path name: ("target", {target: p, ...}) → (p, {...})."""
    args = dict(args or {})
    if name == "target":
        target = args.pop("target", None)
        if not isinstance(target, str) or not is_import_path(target):
            raise ModelError("model 'target' needs target='package.module:callable'")
        return target, args
    return name, args


def _resolve(name: str) -> Callable[..., nn.Module]:
    if is_import_path(name):
        return import_callable(name)
    _load_builtin()
    try:
        return _MODELS[name].factory
    except KeyError:
        raise ModelError(f"unknown model {name!r}; built-in models: {', '.join(sorted(_MODELS))} "
                         f"(or a user model as 'package.module:callable')") from None


def create_model(name: str, **args) -> nn.Module:
    """Build a model by registered name or import path; the result carries `model_name` and `model_args`
    (what `save_checkpoint` stores) and a `max_disp` attribute (default 192)."""
    name, args = canonical_name(name, args)
    factory = _resolve(name)
    try:
        model = factory(**args)
    except TypeError as exc:
        raise ModelError(f"model {name!r}: bad arguments {sorted(args)}: {exc}") from exc
    if not isinstance(model, nn.Module):
        raise ModelError(f"model {name!r}: factory returned {type(model).__name__}, not a torch.nn.Module")
    if not hasattr(model, "max_disp"):
        model.max_disp = DEFAULT_MAX_DISP
    model.model_name = name
    model.model_args = dict(args)
    return model
