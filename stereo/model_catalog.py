"""The built-in models as plain data (name, parameter count, description, checkpoint layouts), cached so that
listing them builds no model and imports no torch.

Counting parameters means building every network with its default arguments (seconds: NMRF-SwinT and the
LightStereo backbones are large), and importing the registry means importing torch. The rows are therefore
kept in a cache file keyed by a digest of what decides them: the bytes of every module of `stereo/models/` and
the versions of torch and timm (which build the backbones). Any edit to a model, or another timm, makes a new
key and the rows are built once again. The cache lives in `$STEREO_CACHE_DIR`, else `$XDG_CACHE_HOME/
stereo-anything`, else `~/.cache/stereo-anything`; where it cannot be written the rows are built every time.
This module imports neither torch nor the registry unless it has to build.
"""
from __future__ import annotations

import hashlib
import json
import os
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

MODELS_DIR = Path(__file__).resolve().parent / "models"
CACHE_ENV = "STEREO_CACHE_DIR"


def cache_dir() -> Path:
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "stereo-anything"


def _version(package: str) -> str:
    try:
        return version(package)
    except PackageNotFoundError:
        return "absent"


def sources_digest() -> str:
    """A digest of the model sources (relative path and bytes of each .py under stereo/models) and the torch and
    timm versions."""
    h = hashlib.sha256()
    for path in sorted(MODELS_DIR.rglob("*.py")):
        h.update(str(path.relative_to(MODELS_DIR)).encode() + b"\0" + path.read_bytes() + b"\0")
    h.update(f"torch {_version('torch')} timm {_version('timm')}".encode())
    return h.hexdigest()[:24]


def build_rows() -> list[dict]:
    """One row per registered model, each built with its default arguments to count its parameters."""
    from stereo.models import create_model, list_models
    from stereo.models.checkpoint import LAYOUTS
    rows = []
    for name, description in list_models().items():
        count = sum(p.numel() for p in create_model(name).parameters())
        rows.append({"name": name, "parameters": count, "description": description,
                     "layouts": list(LAYOUTS) if count else []})
    return rows


def model_catalog(*, refresh: bool = False) -> list[dict]:
    """The rows of `build_rows`, from the cache when its key matches the sources (built and stored otherwise)."""
    path = cache_dir() / f"models-{sources_digest()}.json"
    if not refresh:
        try:
            rows = json.loads(path.read_text())
            if isinstance(rows, list) and all(isinstance(r, dict) and "name" in r for r in rows):
                return rows
        except (OSError, ValueError):
            pass
    rows = build_rows()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(rows))
        os.replace(tmp, path)
    except OSError:   # a read-only home: correct, only slower
        pass
    return rows
