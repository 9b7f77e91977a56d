"""`models list` from the catalog cache: the rows equal what building the models gives, a second listing builds
nothing and imports no torch, and an edited model source makes a new key."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

from stereo import model_catalog

REPO = Path(__file__).resolve().parents[1]


def test_cached_rows_are_the_built_ones_and_a_second_listing_builds_nothing(tmp_path, monkeypatch):
    monkeypatch.setenv(model_catalog.CACHE_ENV, str(tmp_path))
    rows = model_catalog.model_catalog()
    from stereo.models import create_model, list_models
    assert [r["name"] for r in rows] == list(list_models())
    counts = {r["name"]: r["parameters"] for r in rows}
    assert counts["corr2d-s"] == sum(p.numel() for p in create_model("corr2d-s").parameters())
    assert counts["sgbm"] == 0
    (cached,) = tmp_path.glob("models-*.json")
    assert json.loads(cached.read_text()) == rows

    def no_build():
        raise AssertionError("built the models although the cache matches")
    monkeypatch.setattr(model_catalog, "build_rows", no_build)
    assert model_catalog.model_catalog() == rows

    # an edited model source is another key: the rows are built again
    copy = tmp_path / "models"
    shutil.copytree(model_catalog.MODELS_DIR, copy, ignore=shutil.ignore_patterns("__pycache__"))
    monkeypatch.setattr(model_catalog, "MODELS_DIR", copy)
    same = model_catalog.sources_digest()
    (copy / "corr2d.py").write_text((copy / "corr2d.py").read_text() + "\n# edited\n")
    assert model_catalog.sources_digest() != same


def test_models_list_with_a_warm_cache_imports_no_torch(tmp_path):
    env = {**os.environ, model_catalog.CACHE_ENV: str(tmp_path), "PYTHONPATH": str(REPO)}
    code = ("import sys; from orchestrator.cli import main; rc = main(['models', 'list']); "
            "print('torch' in sys.modules, 'sqlalchemy' in sys.modules, file=sys.stderr); sys.exit(rc)")
    first = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=tmp_path)
    second = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=tmp_path)
    assert first.returncode == second.returncode == 0, first.stderr + second.stderr
    assert first.stdout == second.stdout and "nmrf-swint" in second.stdout
    assert second.stderr.strip().splitlines()[-1] == "False False"
