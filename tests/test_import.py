"""`orchestrate import`: a CSV of published results becomes imported rows; twice changes nothing; the numbers
survive CSV -> store -> export and -> report; a malformed line rejects the file with its line number and
nothing is imported; imported rows are ranked with the measured ones."""
from __future__ import annotations

import json

import pytest

from orchestrator.cli import main
from orchestrator.cli.export import export_table
from orchestrator.report.imported import read_results_csv
from orchestrator.store import Store
from test_report_cli import build_store

PUBLISHED = """\
# Stereo Anything, Table 2 and Table 4 (published)
name,kind,datasets,K12,K15,Midd,E3D
SF→StereoCarla,single,SC,4.41,4.60,8.02,4.25
SF→Spring,single,Spring,9.9,9.1,-,7.2
PSMNet,method,,30.51,32.15,33.53,18.02

StereoAnything,method,,3.01,3.26,2.69,0.77
MIX 2*,mix,FSD+SC,3.9,4.0,5.1,2.9
"""


@pytest.fixture
def store_url(tmp_path):
    url = f"sqlite:///{tmp_path / 'experiments.db'}"
    build_store(url).close()
    return url


def _write(tmp_path, text, name="published.csv"):
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def _dump(url):
    store = Store(url, create=False)
    try:
        return sorted((r.name, r.kind, tuple(r.datasets), json.dumps(r.metrics, sort_keys=True), r.source)
                      for r in store.imported())
    finally:
        store.close()


def test_parse_maps_labels_and_marks_missing(tmp_path):
    rows = read_results_csv(_write(tmp_path, PUBLISHED), dataset_names={"sc": "StereoCarla",
                                                                        "fsd": "FoundationStereo"})
    assert [(r["name"], r["kind"], r["datasets"]) for r in rows] == [
        ("SF→StereoCarla", "single", ["StereoCarla"]), ("SF→Spring", "single", ["Spring"]),
        ("PSMNet", "method", []), ("StereoAnything", "method", []),
        ("MIX 2*", "mix", ["FoundationStereo", "StereoCarla"])]
    assert rows[0]["metrics"] == {"kitti12": 4.41, "kitti15": 4.60, "middlebury": 8.02, "eth3d": 4.25}
    assert rows[1]["metrics"] == {"kitti12": 9.9, "kitti15": 9.1, "eth3d": 7.2}  # '-': not reported
    assert {r["source"] for r in rows} == {"published"}


def test_import_twice_changes_nothing_and_round_trips(store_url, tmp_path, capsys):
    path = _write(tmp_path, PUBLISHED)
    assert main(["--store", store_url, "import", str(path), "--source", "Stereo Anything paper", "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == {"file": str(path), "rows": 5, "new": 5, "present": 0}
    first = _dump(store_url)
    assert main(["--store", store_url, "import", str(path), "--source", "Stereo Anything paper", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["new"] == 0
    assert _dump(store_url) == first
    store = Store(store_url, create=False)
    exported = export_table(store, store.experiment("demo"))
    store.close()
    imported = {r["name"]: r for r in exported["rows"] if r["kind"] == "imported"}
    assert imported["SF→StereoCarla"]["metrics"] == {"kitti12": 4.41, "kitti15": 4.60, "middlebury": 8.02,
                                                      "eth3d": 4.25}
    assert imported["SF→Spring"]["metrics"]["middlebury"] is None
    assert imported["PSMNet"]["metrics"]["eth3d"] == 18.02
    assert imported["MIX 2*"]["datasets"] == ["FoundationStereo", "StereoCarla"]


def test_imported_rows_are_ranked_beside_measured_ones(store_url, tmp_path, capsys):
    assert main(["--store", store_url, "import", str(_write(tmp_path, PUBLISHED))]) == 0
    out = tmp_path / "r"
    assert main(["--store", store_url, "report", "--out", str(out), "--no-figures"]) == 0
    lines = [ln for ln in (out / "single.md").read_text().splitlines() if ln.startswith("| SF")]
    # measured means: FSD 4.00, Tar 5.00, SC 6.00; imported SC (4.41+4.60+8.02+4.25)/4 = 5.32; Spring: no mean
    assert [(ln.split(" | ")[0][2:], ln.split(" | ")[-1].rstrip(" |")) for ln in lines] == [
        ("SF", "–"), ("SF→FoundationStereo", "1"), ("SF→TartanAir", "2"), ("SF→StereoCarla\\*", "3"),
        ("SF→StereoCarla", "4"), ("SF→Spring\\*", "–")]
    assert "\\* imported results (published)" in (out / "single.md").read_text()
    methods = (out / "methods.md").read_text()
    # the measured MIX 2 (2.80, 3.10) beats the published K12 and K15 values
    assert "| StereoAnything\\* | 3.01 | 3.26 | **2.69** | **0.77** | **2.43** |" in methods
    assert "| tiny + MIX 2 (ours) | **2.80** | **3.10** | 5.00 | 3.10 | 3.50 |" in methods
    mix = (out / "mix.md").read_text()
    assert "| MIX 2\\* | ✓ |  | ✓ |" in mix  # columns FSD, Tar (measured mixes), then SC


@pytest.mark.parametrize("line, message", [
    ("SF→X,single,FSD+SC,1,2,3,4", "line 4: a single row names exactly one dataset, got 2"),
    ("SF→X,single,X,1,2,3", "line 4: 6 fields, the header has 7"),
    ("SF→X,triple,X,1,2,3,4", "line 4: kind 'triple' is not one of baseline, single, mix, method"),
    ("SF→X,single,X,1,abc,3,4", "line 4: K15 is 'abc', not a number"),
    ("SF→X,single,X,1,2,300,4", "line 4: Midd = 300 is not a percentage between 0 and 100"),
    ("SF→X,single,X,-,-,-,-", "line 4: no benchmark value"),
    (",method,,1,2,3,4", "line 4: empty name"),
    ("Net,method,FSD,1,2,3,4", "line 4: a method row has no datasets"),
    ("SF→StereoCarla,single,SC,1,2,3,4", "line 4: repeats line 2"),
    ("M,mix,FSD++SC,1,2,3,4", "line 4: empty dataset name"),
])
def test_malformed_line_rejects_the_whole_file(store_url, tmp_path, capsys, line, message):
    text = "name,kind,datasets,K12,K15,Midd,E3D\nSF→StereoCarla,single,SC,4.41,4.60,8.02,4.25\n" \
           f"PSMNet,method,,30.51,32.15,33.53,18.02\n{line}\n"
    path = _write(tmp_path, text, "bad.csv")
    assert main(["--store", store_url, "import", str(path)]) == 2
    err = capsys.readouterr().err
    assert f"{path}: {message}" in err
    assert _dump(store_url) == []


def test_bad_header_and_missing_file(store_url, tmp_path, capsys):
    path = _write(tmp_path, "name,kind,datasets,K12,KITTI2099\nA,method,,1,2\n", "h.csv")
    assert main(["--store", store_url, "import", str(path)]) == 2
    assert "line 1: unknown benchmark column 'KITTI2099'" in capsys.readouterr().err
    path = _write(tmp_path, "name,datasets,kind,K12\n", "h2.csv")
    assert main(["--store", store_url, "import", str(path)]) == 2
    assert "header must be name,kind,datasets" in capsys.readouterr().err
    assert main(["--store", store_url, "import", str(tmp_path / "nope.csv")]) == 2
    assert "nope.csv: file not found" in capsys.readouterr().err
    assert _dump(store_url) == []
