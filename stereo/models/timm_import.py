"""Importing `timm` where torchvision is not installed.

Every timm release imports torchvision at module level (`timm.layers`, `timm.data`), but our models only use
timm's network definitions, which never call it; and no CPU torchvision exists for every torch we support, so
timm is installed with `pip install --no-deps timm`. When (and only when) `torchvision` cannot be imported,
`import_timm()` appends a finder to `sys.meta_path` that serves placeholder `torchvision.*` modules while timm
imports: their attributes are placeholders that raise ImportError naming torchvision when called. Afterwards the
finder and the placeholder modules are withdrawn again, so the rest of the process (transformers, which probes
for torchvision, or the user's own code) still sees that torchvision is absent. A real torchvision, when
installed, is used as it is (no finder is added then).
"""
from __future__ import annotations

import contextlib
import importlib.abc
import importlib.machinery
import importlib.util
import sys
import types

from stereo.errors import ModelError

INSTALL_HINT = "pip install --no-deps timm"


class _Missing:
    """A torchvision object that timm names at import time; using it raises ImportError."""

    def __init__(self, name: str):
        self._name = name

    def __getattr__(self, attr: str):
        if attr.startswith("__"):
            raise AttributeError(attr)
        return _Missing(f"{self._name}.{attr}")

    def __call__(self, *args, **kwargs):
        raise ImportError(f"{self._name} needs torchvision, which is not installed")

    def __mro_entries__(self, bases):  # `class X(torchvision.Something)` at import time
        return (object,)

    def __hash__(self):
        return hash(self._name)

    def __eq__(self, other):
        return isinstance(other, _Missing) and other._name == self._name

    def __repr__(self):
        return f"<missing torchvision object {self._name}>"


class _PlaceholderModule(types.ModuleType):
    def __getattr__(self, attr: str):
        if attr.startswith("__"):
            raise AttributeError(attr)
        return _Missing(f"{self.__name__}.{attr}")


class _TorchvisionPlaceholderFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Serves `torchvision` and every `torchvision.*` as a placeholder package."""

    def find_spec(self, name, path, target=None):
        if name == "torchvision" or name.startswith("torchvision."):
            return importlib.machinery.ModuleSpec(name, self, is_package=True)
        return None

    def create_module(self, spec):
        return _PlaceholderModule(spec.name)

    def exec_module(self, module):
        module.__path__ = []


def _torchvision_importable() -> bool:
    try:
        return importlib.util.find_spec("torchvision") is not None
    except (ImportError, ValueError):
        return False


@contextlib.contextmanager
def torchvision_placeholders():
    """Placeholder `torchvision.*` modules for the duration of the block, unless torchvision is importable."""
    if "torchvision" in sys.modules or _torchvision_importable():
        yield False
        return
    finder = _TorchvisionPlaceholderFinder()
    sys.meta_path.append(finder)
    try:
        yield True
    finally:
        sys.meta_path.remove(finder)
        for name in [n for n, m in sys.modules.items() if isinstance(m, _PlaceholderModule)]:
            del sys.modules[name]


def import_timm():
    """The `timm` module; ModelError saying how to install it when it is missing."""
    if sys.modules.get("timm") is not None:
        return sys.modules["timm"]
    try:
        with torchvision_placeholders():
            import timm
    except ImportError as exc:
        raise ModelError(f"this model needs the timm package: {INSTALL_HINT} (no torchvision needed); "
                         f"importing it failed: {exc}") from exc
    return timm
