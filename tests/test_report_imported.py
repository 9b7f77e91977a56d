"""`report` from imported numbers alone: the paper's published tables (docs/paper/*.csv) imported into an empty
results folder render with the configuration's labels, exactly as the README shows it."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _orchestrate(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "orchestrator", *args], capture_output=True, text=True, cwd=REPO,
                          timeout=300)


def test_the_papers_tables_render_from_imported_csvs_alone(tmp_path):
    results = str(tmp_path / "paper-numbers")
    for table in ("single", "mix", "methods"):
        done = _orchestrate("--results", results, "import", f"docs/paper/{table}.csv", "--source", "Stereo Anything paper")
        assert done.returncode == 0, done.stderr
    done = _orchestrate("--results", results, "report", "--no-figures")
    assert done.returncode == 0, done.stderr
    reports = tmp_path / "paper-numbers" / "reports"
    single = (reports / "single.md").read_text()
    # the paper's own means: SF (8.67+7.46+16.36+23.46)/4 = 13.99, SF→FoundationStereo 4.27 (rank 1)
    assert "| SF\\* | 8.67 | 7.46 | 16.36 | 23.46 | 13.99 | – |" in single
    assert "| SF→FoundationStereo\\* | **4.13**▾ | **3.64**▾ | **6.56**▾ | **2.76**▾ | **4.27**▾ | 1 |" in single
    assert "imported results (Stereo Anything paper)" in single
    assert "| MIX 1\\* | ✓ | **4.45** | **3.67** | **6.59** | **3.20** | **4.48** |" in (reports / "mix.md").read_text()
    methods = (reports / "methods.md").read_text()
    # the report computes every mean: (3.01+3.26+2.69+0.77)/4 = 2.43 (the paper prints 2.68 for this row)
    assert "| StereoAnything\\* | **3.01** | **3.26** | **2.69** | **0.77** | **2.43** |" in methods
