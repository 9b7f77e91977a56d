"""Loading a user's model factory from an import path `package.module:callable` (no registration needed)."""
from __future__ import annotations

import importlib
from typing import Callable

from stereo.errors import ModelError


def import_callable(path: str) -> Callable:
    """`"pkg.mod:attr.sub"` → the object; a missing module or attribute is a ModelError naming the path."""
    module_name, _, attr = path.partition(":")
    if not module_name or not attr:
        raise ModelError(f"model import path {path!r} must look like 'package.module:callable'")
    try:
        obj = importlib.import_module(module_name)
    except ImportError as exc:
        raise ModelError(f"model {path!r}: cannot import module {module_name!r}: {exc}") from exc
    for part in attr.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError:
            raise ModelError(f"model {path!r}: module {module_name!r} has no attribute {attr!r}") from None
    if not callable(obj):
        raise ModelError(f"model {path!r} is not callable")
    return obj
