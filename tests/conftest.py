"""Shared fixtures. Tests that need ../shared/data, Slurm, PostgreSQL or pdflatex skip where those are absent,
except under CI (CI=true), where a missing requirement is a failure: CI always has them."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("STEREO_SHARED_DATA", REPO.parent / "shared" / "data"))


def require(condition: bool, what: str) -> None:
    """Skip (on a user's machine) or fail (in CI) when a test's external requirement is missing."""
    if condition:
        return
    if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
        pytest.fail(f"{what} is required in CI but missing")
    pytest.skip(f"{what} not available")


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Root of the real samples (../shared/data)."""
    require(SHARED_DATA.is_dir(), f"real sample data at {SHARED_DATA}")
    return SHARED_DATA
