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


@pytest.fixture(scope="session")
def postgres_url() -> str:
    """SQLAlchemy URL of a PostgreSQL test database (`.ci/postgres.sh start` prints one); its database is
    emptied by the tests that use it."""
    url = os.environ.get("STEREO_TEST_POSTGRES_URL", "")
    require(bool(url), "a PostgreSQL server (set STEREO_TEST_POSTGRES_URL; `bash .ci/postgres.sh start` prints it)")
    return url


@pytest.fixture(scope="session")
def slurm_cluster() -> None:
    """A reachable Slurm cluster with accounting (`sacct`), as `.ci/slurm-single-node.sh start` sets up."""
    import shutil
    import subprocess
    ok = bool(shutil.which("sbatch")) and subprocess.run(["scontrol", "ping"], capture_output=True, text=True).stdout.count("UP") > 0
    require(ok, "a Slurm cluster (`bash .ci/slurm-single-node.sh start`)")
