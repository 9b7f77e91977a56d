"""Learning curves as data (issue 20.2): `export --curves` writes every evaluation of every fine-tune at every
evaluated iteration, `read_curves` reads the same format back and refuses bad files naming the column or line.

The recorded store is a real tiny experiment: `rank --budget halving` (one rung at half the schedule), then
`rank --budget full` continuing the stopped fine-tunes, so every dataset has a point at 2 and at 4 iterations.
"""
from __future__ import annotations

import io
import json
import sys
from contextlib import redirect_stdout
from pathlib import Path

import pandas as pd
import pytest
import yaml

from orchestrator.cli import main
from orchestrator.results.curves import COLUMNS, read_curves
from orchestrator.store import Store
from stereo.errors import FormatError

sys.path.insert(0, str(Path(__file__).parent))
from orchestrator_data import tiny_experiment  # noqa: E402


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """(config path, results folder, the live halving outcome, the full outcome)."""
    base = tmp_path_factory.mktemp("curves")
    path = tiny_experiment(base, iters=4, train=("alpha", "beta", "gamma"), name="paused",
                           extra={"evaluation": {"at": [0.5, 1.0]}})
    data = yaml.safe_load(path.read_text())
    for b in data["benchmarks"]:    # the end-point error: it moves with every iteration
        b["metric"] = "epe"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    results = base / "r"
    outcomes = []
    for budget in (["--budget", "halving", "--keep", "1", "--eta", "100"], []):
        buf = io.StringIO()
        with redirect_stdout(buf):
            code = main(["--config", str(path), "--results", str(results), "rank", *budget, "--quiet", "--json"])
        assert code == 0, buf.getvalue()
        outcomes.append(json.loads(buf.getvalue()))
    return path, results, outcomes[0], outcomes[1]


def _stored_values(results: Path) -> dict:
    """{(node key, benchmark): (epe, {image: epe})} straight from the store."""
    store = Store(f"sqlite:///{results / 'experiments.db'}", create=False)
    try:
        return {(e.model_key, e.benchmark): (e.metrics["epe"], {im.image: im.metrics["epe"]
                                                                for im in store.image_metrics(e.id)})
                for e in store.evaluations()}
    finally:
        store.close()


@pytest.mark.slow
def test_curves_export_every_point_and_read_back_equal_the_store(recorded, tmp_path, capsys):
    path, results, halved, full = recorded
    out = tmp_path / "curves.csv"
    assert main(["--config", str(path), "--results", str(results), "export", "--curves", "--per-image",
                 "--out", str(out)]) == 0
    frame = pd.read_csv(out)
    assert list(frame.columns[:len(COLUMNS)]) == COLUMNS
    stored = _stored_values(results)
    heads = frame[frame["image"].isna()]
    # 3 datasets x 2 iterations x 2 benchmarks, each value the stored one at full precision
    assert len(heads) == 12 and set(heads["iteration"]) == {2, 4} and set(heads["fraction"]) == {0.5, 1.0}
    for _, row in heads.iterrows():
        assert row["value"] == stored[(row["node"], row["benchmark"])][0]
    finals = {e["dataset"]: e for e in full["entries"]}
    for _, row in heads[heads["iteration"] == 4].iterrows():   # the final point is the ranked fine-tune
        assert row["node"] == finals[row["dataset"]]["node"]
        assert row["value"] == finals[row["dataset"]]["metrics"][row["benchmark"]]
    images = frame[frame["image"].notna()]
    for _, row in images.iterrows():
        assert row["value"] == stored[(row["node"], row["benchmark"])][1][row["image"]]
    assert len(images) == 12 * 3          # 3 images per benchmark
    (curves,) = read_curves(out)
    assert (curves.experiment, curves.model, curves.replicate, curves.iters, curves.batch) == \
        ("paused", "corr2d-s", 0, 4, 1)
    assert curves.datasets == ["alpha", "beta", "gamma"] and curves.fractions() == [0.5]
    s = curves.at("beta", 2)
    assert s.metrics["eth3d"] == heads[(heads.dataset == "beta") & (heads.iteration == 2) &
                                       (heads.benchmark == "eth3d")]["value"].item()
    assert s.images["eth3d"] == sorted(s.images["eth3d"]) and len(s.per_image["eth3d"]) == 3
    # parquet holds the same points
    pq = tmp_path / "curves.parquet"
    assert main(["--config", str(path), "--results", str(results), "export", "--curves", "--out", str(pq)]) == 0
    (again,) = read_curves(pq)
    assert {(d, n): p.metrics for d, ps in again.points.items() for n, p in ps.items()} == \
        {(d, n): p.metrics for d, ps in curves.points.items() for n, p in ps.items()}


def _write(tmp_path, rows, columns=COLUMNS) -> Path:
    path = tmp_path / "c.csv"
    pd.DataFrame(rows, columns=columns).to_csv(path, index=False)
    return path


def _good_rows():
    rows = []
    for d, early, late in (("a", 3.0, 1.0), ("b", 2.0, 2.0)):
        for n, v in ((5, early), (10, late)):
            for b in ("kitti", "eth3d"):
                rows.append(["x", "m", d, 0, n, n / 10, b, "epe", v])
    return rows


def test_a_good_hand_made_file_reads_as_its_points(tmp_path):
    (c,) = read_curves(_write(tmp_path, _good_rows()))
    assert c.iters == 10 and c.batch == 1 and c.benchmarks == ["kitti", "eth3d"] and c.datasets == ["a", "b"]
    assert c.at("a", 5).mean(c.benchmarks) == 3.0 and [s.dataset for s in c.final()] == ["a", "b"]
    with pytest.raises(FormatError, match="no point at iteration 7"):
        c.at("a", 7)


@pytest.mark.parametrize("mutate, match", [
    (lambda rows, cols: ([r[:8] for r in rows], cols[:8]), "missing column.*value"),
    (lambda rows, cols: ([r for r in rows if not (r[2] == "b" and r[4] == 10)], cols),
     "dataset 'b'.*first at line 6.*no final point"),
    (lambda rows, cols: ([r if i != 2 else r[:8] + [float("inf")] for i, r in enumerate(rows)], cols),
     "line 4: column 'value' is not a finite number"),
    (lambda rows, cols: ([r if i != 0 else r[:8] + ["nan"] for i, r in enumerate(rows)], cols),
     "line 2: column 'value' is not a finite number"),
    (lambda rows, cols: ([r if i != 1 else r[:5] + [0.7] + r[6:] for i, r in enumerate(rows)], cols),
     "line 3: fraction 0.7 is not iteration 5 / 10"),
    (lambda rows, cols: (rows[:-1], cols), "dataset 'b' at iteration 10.*no value on eth3d"),
])
def test_bad_curve_files_name_the_column_or_line(tmp_path, mutate, match):
    rows, cols = mutate(_good_rows(), list(COLUMNS))
    with pytest.raises(FormatError, match=match):
        read_curves(_write(tmp_path, rows, cols))


def _digest(path: Path) -> str:
    import hashlib
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.mark.slow
def test_a_live_halving_and_its_replay_agree_and_the_replay_writes_nothing(recorded, tmp_path, capsys):
    path, results, halved, full = recorded
    (step,) = halved["rungs"]
    assert step["iteration"] == 2 and len(step["stopped"]) == 2        # the live run stopped two at half time
    out = tmp_path / "curves.csv"
    assert main(["--config", str(path), "--results", str(results), "export", "--curves", "--per-image",
                 "--out", str(out)]) == 0
    db = results / "experiments.db"
    before = _digest(db)
    spec = "halving:keep=1,eta=100"
    from_store = ["--config", str(path), "--results", str(results), "budget", "simulate"]
    from_file = ["budget", "simulate", "--curves", str(out)]
    for argv in (from_store, from_file):
        capsys.readouterr()
        assert main([*argv, "--strategy", spec, "--json"]) == 0
        (s,) = json.loads(capsys.readouterr().out)["strategies"]
        rep = s["replicates"][0]
        assert rep["ranking"] == [e["dataset"] for e in halved["entries"]]
        assert [(r["iteration"], r["k"], r["stopped"]) for r in rep["rungs"]] == \
            [(r["iteration"], r["k"], r["stopped"]) for r in halved["rungs"]]
        assert dict(rep["budget"], strategy="halving") == halved["budget"]
        # scored against the full ranking that the second (full) rank stored
        assert rep["kendall_tau"] == halved_tau(halved, full)
    assert _digest(db) == before                                           # nothing written to the store


@pytest.mark.slow
def test_a_live_asha_and_its_replay_agree(recorded, tmp_path, capsys):
    """`rank --budget asha` in a fresh results folder trains as ASHA's schedule on 2 slots says; after the full
    ranking there, `budget simulate --strategy asha --slots 2` replays the same decisions and compute."""
    path, _, _, _ = recorded
    results = tmp_path / "r-asha"
    capsys.readouterr()
    assert main(["--config", str(path), "--results", str(results), "rank", "--budget", "asha", "--keep", "1",
                 "--eta", "100", "--slots", "2", "--quiet", "--json"]) == 0
    live = json.loads(capsys.readouterr().out)
    # alpha, beta reach 2 first (top floor(2/100) = 0: none on), gamma then; rung 2 closes: the best goes on
    (step,) = live["rungs"]
    assert step["iteration"] == 2 and step["k"] == 1 and len(step["stopped"]) == 2
    assert live["budget"] == {"strategy": "asha", "iterations_spent": 4 + 2 + 2, "iterations_full": 12,
                              "fraction": 8 / 12}
    assert live["makespan"] == {"iterations": 6, "slots": 2}   # 2, then gamma 2 -> 4, the best 2 more -> 6
    assert main(["--config", str(path), "--results", str(results), "rank", "--quiet", "--json"]) == 0
    capsys.readouterr()
    assert main(["--config", str(path), "--results", str(results), "budget", "simulate", "--strategy",
                 "asha:keep=1,eta=100", "--slots", "2", "--json"]) == 0
    (s,) = json.loads(capsys.readouterr().out)["strategies"]
    rep = s["replicates"][0]
    assert rep["ranking"] == [e["dataset"] for e in live["entries"]]
    assert [(r["iteration"], r["k"], r["stopped"]) for r in rep["rungs"]] == \
        [(r["iteration"], r["k"], r["stopped"]) for r in live["rungs"]]
    assert dict(rep["budget"], strategy="asha") == live["budget"] and rep["makespan"] == 6


@pytest.mark.slow
@pytest.mark.parametrize("spec", ["topk:k=1", "hyperband:eta=100,keep=1"])
def test_any_strategy_runs_live_as_its_replay(recorded, tmp_path, capsys, spec):
    """`rank --budget SPEC` takes any strategy of `budget simulate` (on a copy of the recorded store, whose
    segments exist: the live run only looks them up) and decides as the replay does."""
    import shutil
    path, results, _, _ = recorded
    copy = tmp_path / "r"
    shutil.copytree(results, copy)
    capsys.readouterr()
    assert main(["--config", str(path), "--results", str(copy), "rank", "--budget", spec, "--quiet", "--json"]) == 0
    live = json.loads(capsys.readouterr().out)
    assert main(["--config", str(path), "--results", str(copy), "budget", "simulate", "--strategy", spec,
                 "--json"]) == 0
    (s,) = json.loads(capsys.readouterr().out)["strategies"]
    rep = s["replicates"][0]
    assert rep["ranking"] == [e["dataset"] for e in live["entries"]]
    assert dict(rep["budget"], strategy=live["budget"]["strategy"]) == live["budget"]
    assert live["budget"]["iterations_spent"] == 4 + 2 + 2      # one to the end, two stopped at half time
    assert main(["--config", str(path), "--results", str(copy), "rank", "--budget", "topk:q=1"]) == 2
    assert "unknown parameter(s) q" in capsys.readouterr().err


@pytest.mark.slow
def test_the_report_shows_the_frontier_that_budget_simulate_prints(recorded, tmp_path, capsys):
    path, results, _, _ = recorded
    db = results / "experiments.db"
    before = _digest(db)
    capsys.readouterr()
    assert main(["--config", str(path), "--results", str(results), "budget", "simulate", "--json"]) == 0
    simulated = json.loads(capsys.readouterr().out)
    assert simulated["noise_ceiling"] is None                    # one replicate
    out = tmp_path / "report"
    assert main(["--config", str(path), "--results", str(results), "report", "--format", "json",
                 "--out", str(out)]) == 0
    table = json.loads((out / "frontier.json").read_text())
    assert table["columns"][:4] == ["Strategy", "Compute %", "Make-span %", "Kendall's τ"]
    rows = {r["cells"][0]["text"]: [c.get("value") for c in r["cells"][1:]] for r in table["rows"]}
    assert list(rows) == [s["strategy"] for s in simulated["strategies"]]       # no ceiling row: unknown
    for s in simulated["strategies"]:
        compute, span, tau, top, regret = rows[s["strategy"]]
        assert compute == pytest.approx(100 * s["compute_fraction"]["mean"])
        assert span == pytest.approx(100 * s["makespan_fraction"]["mean"])
        assert tau == pytest.approx(s["kendall_tau"]["mean"]) and top == pytest.approx(s["top_k_recall"]["mean"])
    assert any("Noise ceiling unknown" in n for n in table["notes"])
    index = json.loads((out / "report.json").read_text())
    assert "figures/frontier.png" in index["figures"] and (out / "figures" / "frontier.png").stat().st_size > 1000
    assert main(["--config", str(path), "--results", str(results), "report", "--format", "html",
                 "--out", str(tmp_path / "html")]) == 0
    page = (tmp_path / "html" / "report.html").read_text()
    assert "no noise ceiling: one seed replicate" in page and "(the frontier)" in page
    assert _digest(db) == before                                 # the report's replay writes nothing


def halved_tau(halved: dict, full: dict) -> float:
    from scipy.stats import kendalltau
    ref = [e["dataset"] for e in full["entries"]]
    order = [e["dataset"] for e in halved["entries"]]
    return kendalltau([ref.index(x) for x in order], range(len(order))).statistic


@pytest.mark.slow
def test_seed_replicates_are_trained_exported_and_scored_against_each_other(tmp_path, capsys):
    path = tiny_experiment(tmp_path, iters=4, train=("alpha", "beta", "gamma"), name="replicated",
                           extra={"evaluation": {"at": [0.5, 1.0]}})
    data = yaml.safe_load(path.read_text())
    data["replicates"] = 2
    for b in data["benchmarks"]:
        b["metric"] = "epe"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    results = tmp_path / "r"
    capsys.readouterr()
    assert main(["--config", str(path), "--results", str(results), "rank", "--quiet", "--json"]) == 0
    ranked = json.loads(capsys.readouterr().out)
    out = tmp_path / "curves.csv"
    assert main(["--config", str(path), "--results", str(results), "export", "--curves", "--out", str(out)]) == 0
    sets = {c.replicate: c for c in read_curves(out)}
    assert sorted(sets) == [0, 1]
    # replicate 0 is the ranked fine-tune; replicate 1 trained with another seed, so its errors differ
    assert {s.dataset: s.node for s in sets[0].final()} == {e["dataset"]: e["node"] for e in ranked["entries"]}
    finals = {r: {s.dataset: s.mean(c.benchmarks) for s in c.final()} for r, c in sets.items()}
    assert finals[0] != finals[1]
    capsys.readouterr()
    assert main(["--config", str(path), "--results", str(results), "budget", "simulate", "--strategy", "full",
                 "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["reference"] == "other replicates" and result["replicates"] == [0, 1]
    (s,) = result["strategies"]
    order = {r: sorted(f, key=lambda d: (f[d], d)) for r, f in finals.items()}
    from scipy.stats import kendalltau
    expected = kendalltau([order[1].index(x) for x in order[0]], range(3)).statistic
    assert [p["kendall_tau"] for p in s["replicates"]] == pytest.approx([expected, expected])
    # two replicates: the noise ceiling is each one's full ranking against the other's (here: the same tau)
    assert result["noise_ceiling"]["kendall_tau"]["mean"] == pytest.approx(expected)
    out = tmp_path / "report"
    assert main(["--config", str(path), "--results", str(results), "report", "--format", "json",
                 "--out", str(out)]) == 0
    table = json.loads((out / "frontier.json").read_text())
    first = table["rows"][0]["cells"]
    assert first[0]["text"].startswith("noise ceiling") and first[3]["value"] == pytest.approx(expected)
