"""Shared fixtures. Tests that need ../shared/data, Slurm, PostgreSQL or pdflatex skip where those are absent,
except under CI (CI=true), where a missing requirement is a failure: CI always has them."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("STEREO_SHARED_DATA", REPO.parent / "shared" / "data"))


@pytest.fixture(scope="session", autouse=True)
def _hash_cache(tmp_path_factory):
    """The tests' own per-machine file-hash cache (stereo.datasets.filehash), not the user's ~/.cache one;
    subprocesses inherit it."""
    if "STEREO_HASH_CACHE" in os.environ:
        yield
        return
    os.environ["STEREO_HASH_CACHE"] = str(tmp_path_factory.mktemp("hash-cache") / "file-hashes.sqlite")
    yield
    os.environ.pop("STEREO_HASH_CACHE", None)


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


def slurm_problem(timeout: float = 15.0) -> str | None:
    """Why no Slurm cluster can run the tests here (None: a controller answers `scontrol ping` and accounting
    answers `sacct`). Installed client tools without a controller are the common case on a workstation."""
    import re
    import shutil
    import subprocess
    if not shutil.which("sbatch"):
        return "sbatch is not installed"

    def ask(cmd: list[str]) -> tuple[int | None, str]:
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
        except FileNotFoundError:
            return None, f"{cmd[0]} is not installed"
        except subprocess.TimeoutExpired:
            return None, f"`{' '.join(cmd)}` did not answer within {timeout:g} s"
        return proc.returncode, (proc.stdout + proc.stderr).strip()

    code, text = ask(["scontrol", "ping"])
    if code is None or not re.search(r"\bis UP\b", text):
        first = text.splitlines()[0] if text else f"exit status {code}"
        return f"sbatch is installed but no Slurm controller answers (scontrol ping: {first})"
    code, text = ask(["sacct", "--noheader", "-X", "-n", "--starttime", "now"])
    if code != 0:
        first = text.splitlines()[0] if text else f"exit status {code}"
        return f"a Slurm controller answers but accounting does not (sacct: {first})"
    return None


@pytest.fixture(scope="session")
def slurm_cluster() -> None:
    """A reachable Slurm cluster with accounting (`sacct`), as `.ci/slurm-single-node.sh start` sets up; skipped
    with the reason (no sbatch, no controller answering, no accounting) elsewhere."""
    problem = slurm_problem()
    if problem is None:
        return
    if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
        pytest.fail(f"a Slurm cluster is required in CI: {problem}")
    pytest.skip(f"{problem}; `bash .ci/slurm-single-node.sh start` starts a single-node cluster")
