"""Dataset registry: `list_formats()`, `get_family(id)`, `build_dataset(format, root, ...)`.

Every module in `stereo/datasets/families/` is imported on first use and registers its families with
`register_family`; adding a dataset format is adding one module there.
"""
from __future__ import annotations

import importlib
import pkgutil
from pathlib import Path

from stereo.datasets.base import (DatasetOptions, Family, Sample, SampleFiles, StereoDataset,  # noqa: F401
                                  Transform, check_sample)
from stereo.datasets import families  # the modules `_load_all` imports on first use (each registers itself)
from stereo.errors import DatasetError

_FAMILIES: dict[str, Family] = {}
_loaded = False


def register_family(family: Family) -> Family:
    """Register a family instance under `family.id` (used as a decorator on a class, or called on an instance)."""
    instance = family() if isinstance(family, type) else family
    if not instance.id:
        raise ValueError(f"{instance!r} has no id")
    if instance.id in _FAMILIES and type(_FAMILIES[instance.id]) is not type(instance):
        raise ValueError(f"dataset format {instance.id!r} registered twice")
    _FAMILIES[instance.id] = instance
    return family


def _load_all() -> None:
    global _loaded
    if _loaded:
        return
    for info in sorted(pkgutil.iter_modules(families.__path__), key=lambda m: m.name):
        importlib.import_module(f"{families.__name__}.{info.name}")
    _loaded = True


def list_formats() -> dict[str, str]:
    """Every supported format id with its one-line description, sorted by id."""
    _load_all()
    return {k: _FAMILIES[k].description for k in sorted(_FAMILIES)}


def get_family(format: str) -> Family:
    _load_all()
    try:
        return _FAMILIES[format]
    except KeyError:
        raise DatasetError(format, f"unknown dataset format; known formats: {', '.join(sorted(_FAMILIES))}") from None


def build_dataset(format: str, root, *, name: str | None = None, options: DatasetOptions | None = None,
                  transform: Transform | None = None, seed: int = 0, **option_fields) -> StereoDataset:
    """Discover a dataset under `root` and return its loader.

    Raises DatasetError for a missing root, an empty dataset, or an incomplete benchmark (unless
    options.subset). `option_fields` are DatasetOptions fields (pass_, resolution, split, subset, decoder, ...).
    """
    family = get_family(format)
    options = (options or DatasetOptions()).with_(**option_fields) if option_fields else (options or DatasetOptions())
    label = name or format
    root = Path(root).expanduser()
    if not root.exists():
        raise DatasetError(label, f"root {root} does not exist")
    files = family.discover(root, options)
    if not files:
        raise DatasetError(label, f"no samples found under {root} (format {format!r})")
    expected = family.expected_names(options)
    if expected is not None and not options.subset:
        found = {f.name for f in files}
        missing = [n for n in expected if n not in found]
        if missing:
            shown = ", ".join(missing[:10]) + (f" and {len(missing) - 10} more" if len(missing) > 10 else "")
            raise DatasetError(label, f"incomplete benchmark under {root}: {len(found)} of {len(expected)} samples, "
                                      f"missing {shown} (pass subset to accept a subset)")
    return StereoDataset(family, root, files, options, name=label, transform=transform, seed=seed)
