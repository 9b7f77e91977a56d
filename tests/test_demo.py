"""`orchestrate demo --quick` end to end: corpus → rank → mix --up-to 11 → report, then again (nothing retrains),
and the same graph through the real single-node Slurm cluster giving the same numbers."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def orchestrate(*args: str, timeout: float = 900) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "orchestrator", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO)


def export(results: Path) -> dict:
    done = orchestrate("--results", str(results), "export", "--format", "json")
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


def attempts(results: Path) -> dict[str, int]:
    done = orchestrate("--results", str(results), "status", "--json")
    assert done.returncode == 0, done.stderr
    return {n["key"]: n["attempts"] for n in json.loads(done.stdout)["nodes"]}


@pytest.fixture(scope="module")
def local_demo(tmp_path_factory) -> Path:
    results = tmp_path_factory.mktemp("demo-local")
    done = orchestrate("--results", str(results), "demo", "--quick", "--json")
    assert done.returncode == 0, done.stderr[-3000:]
    outcome = json.loads(done.stdout)
    assert len(outcome["ranking"]) == 11 and [m["k"] for m in outcome["mixes"]] == list(range(1, 12))
    assert "STAND-INS" in done.stderr
    lines = done.stderr.splitlines()   # issue 17: the configuration first; no bare or repeated progress lines
    assert lines[0] == f"configuration: {results / 'demo.yaml'} (written by the demo; experiment 'stereo-anything-demo-quick')"
    assert not any(line.startswith("stats ") for line in lines)
    summaries = [line for line in lines if "nodes done" in line]
    assert len(summaries) == len(set(summaries)) == 2 and summaries[0].startswith("rank: ")
    assert outcome["report"] == str(results / "reports" / "report.md")
    return results


def test_quick_demo_runs_the_whole_graph_and_reports(local_demo):
    table = export(local_demo)
    kinds = [r["kind"] for r in table["rows"]]
    assert kinds.count("baseline") == 1 and kinds.count("single") == 11 and kinds.count("mix") == 11
    singles = [r for r in table["rows"] if r["kind"] == "single"]
    assert sorted(r["rank"] for r in singles) == list(range(1, 12))
    for row in table["rows"]:
        assert set(row["metrics"]) == {"kitti12", "kitti15", "middlebury", "eth3d"}
        values = list(row["metrics"].values())
        assert all(0.0 <= v <= 100.0 for v in values)
        assert row["mean"] == pytest.approx(sum(values) / 4)
    # MIX_k holds the top-k datasets of the ranking
    ranked = [r["datasets"][0] for r in sorted(singles, key=lambda r: r["rank"])]
    for row in (r for r in table["rows"] if r["kind"] == "mix"):
        assert sorted(row["datasets"]) == sorted(ranked[: row["k"]])
    reports = local_demo / "reports"
    assert (reports / "report.md").is_file()
    assert sorted(p.suffix for p in (reports / "figures").iterdir() if p.suffix == ".png")
    text = (reports / "report.md").read_text()
    for label in ("MIX 1", "MIX 11", "SF→"):
        assert label in text


def test_a_second_demo_trains_nothing(local_demo):
    before = attempts(local_demo)
    first = export(local_demo)
    done = orchestrate("--results", str(local_demo), "demo", "--quick", "--quiet", "--json")
    assert done.returncode == 0, done.stderr[-3000:]
    assert attempts(local_demo) == before
    assert export(local_demo)["rows"] == first["rows"]


@pytest.mark.slurm
def test_quick_demo_through_slurm_equals_the_local_one(local_demo, slurm_cluster, tmp_path):
    results = tmp_path / "demo-slurm"
    # the rank graph and the first two mixes (every Slurm job pays its own interpreter start: the whole graph
    # through Slurm adds minutes on a 2-core machine without testing anything more)
    done = orchestrate("--results", str(results), "--executor", "slurm", "demo", "--quick", "--up-to", "2",
                       "--quiet", "--json", timeout=1500)
    assert done.returncode == 0, done.stderr[-3000:]
    status = orchestrate("--results", str(results), "status", "--json")
    nodes = json.loads(status.stdout)["nodes"]
    job_ids = {n["job_id"] for n in nodes}
    assert len(job_ids) == len(nodes) and all(j and j.split("_")[0].isdigit() for j in job_ids)
    listed = subprocess.run(["sacct", "-n", "-X", "-P", "-o", "JobID,State", "-j", ",".join(sorted(job_ids))],
                            capture_output=True, text=True).stdout.split()
    states = dict(line.split("|") for line in listed)
    assert set(job_ids) <= set(states) and {states[j] for j in job_ids} == {"COMPLETED"}

    def numbers(table):
        return {(r["kind"], tuple(r["datasets"])): r["metrics"] for r in table["rows"]}
    through_slurm, local = numbers(export(results)), numbers(export(local_demo))
    assert sum(kind == "mix" for kind, _ in through_slurm) == 2 and len(through_slurm) == 1 + 11 + 2
    assert through_slurm == {row: local[row] for row in through_slurm}   # same seeds, same numbers


def test_the_qualitative_figure_finds_the_left_image_of_every_prediction(local_demo):
    from orchestrator.report import load_report_data
    from orchestrator.store import Store

    store = Store(f"sqlite:///{local_demo / 'experiments.db'}", create=False)
    try:
        data = load_report_data(store)
    finally:
        store.close()
    assert data.predictions
    assert all((p.benchmark, p.image) in data.left_images for p in data.predictions)
    assert all(path.is_file() for path in data.left_images.values())


def test_the_demo_records_the_overrides_it_ran_with(tmp_path):
    """`--set seed=1 demo` trains with seed 1 and writes seed 1 into demo.yaml: its own report and every later
    command read the plan that ran (before, demo.yaml said seed 0 and the report found no result)."""
    import yaml
    results = tmp_path / "demo"
    bad = orchestrate("--results", str(results), "--set", "seed=one", "demo", "--quick", "--quiet")
    assert bad.returncode == 2 and "demo.yaml" in bad.stderr and "seed" in bad.stderr, bad.stderr[-2000:]
    assert not (results / "demo.yaml").exists()
    done = orchestrate("--results", str(results), "--set", "seed=1", "demo", "--quick", "--up-to", "1", "--quiet",
                       "--json")
    assert done.returncode == 0, done.stderr[-3000:]
    assert json.loads(done.stdout)["report_exit"] == 0
    written = (results / "demo.yaml").read_text()
    assert yaml.safe_load(written)["seed"] == 1 and "--set seed=1" in written
    status = orchestrate("--results", str(results), "status", "--json")
    nodes = json.loads(status.stdout)["nodes"]
    assert status.returncode == 0 and nodes and all(n["state"] == "done" for n in nodes)
    assert orchestrate("--results", str(results), "report").returncode == 0


@pytest.mark.parametrize("results", ["/proc/x", "/sys/kernel/x"])
def test_a_results_folder_that_cannot_hold_files_is_refused_plainly(results, tmp_path):
    from orchestrator_data import tiny_experiment
    cfg = tiny_experiment(tmp_path, train=("alpha",), benchmarks=(("bench1", "eth3d"),))
    for args in (["demo", "--quick"], ["--config", str(cfg), "rank"]):
        done = orchestrate("--results", results, *args)
        assert done.returncode == 2, done.stderr[-2000:]
        assert "Traceback" not in done.stderr and f"cannot write" in done.stderr and results in done.stderr
