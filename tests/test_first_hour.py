"""A first hour without surprises (issue 17 item 4): one rule picks the configuration of every command and the
first stderr line names it; logs say when they cut; stand-in reports say so; the figures show what they claim;
no machine paths in the shipped documents; executor.gpus follows the machine."""
from __future__ import annotations

import re
import subprocess
from pathlib import Path

import numpy as np
import pytest
import yaml
from matplotlib.backends.backend_agg import FigureCanvasAgg

from orchestrator.cli import main
from orchestrator.config import load_config
from orchestrator.config.model import gpus_present
from orchestrator.report.model import DatasetInfo, Prediction, ReportData, ResultRow
from orchestrator_data import tiny_experiment
from stereo.io import write_pfm

REPO = Path(__file__).resolve().parents[1]


def first_err_line(capsys) -> str:
    return capsys.readouterr().err.strip().splitlines()[0]


def test_every_command_takes_the_configuration_by_one_rule(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    paper = tiny_experiment(tmp_path, name="paper")
    paper.rename(tmp_path / "experiments.yaml")
    (tmp_path / "results").mkdir(exist_ok=True)
    demo = tiny_experiment(tmp_path / "demo-src", name="demo-exp")
    data = yaml.safe_load(demo.read_text())
    data["results"] = "."
    (tmp_path / "results" / "demo.yaml").write_text(yaml.safe_dump(data))
    # experiments.yaml here: every command means it, a demo in results/ or not
    for argv in (["config", "check"], ["config", "show"], ["rank", "--dry-run"]):
        capsys.readouterr()
        assert main(argv) == 0, argv
        assert first_err_line(capsys) == "configuration: experiments.yaml (in the working folder; experiment 'paper')"
    assert main(["status"]) == 2         # nothing stored for it: says so, and offers the demo
    err = capsys.readouterr().err
    assert err.splitlines()[0].startswith("configuration: experiments.yaml")
    # --results naming the demo's folder, or --config: the demo, for every command
    for argv in (["--results", "results", "config", "check"], ["--config", "results/demo.yaml", "config", "check"],
                 ["--results", "results", "rank", "--dry-run"]):
        capsys.readouterr()
        assert main(argv) == 0, argv
        assert "experiment 'demo-exp'" in first_err_line(capsys)
    # without experiments.yaml here, results/demo.yaml is next; --quiet says nothing
    (tmp_path / "experiments.yaml").unlink()
    capsys.readouterr()
    assert main(["rank", "--dry-run"]) == 0
    assert first_err_line(capsys) == ("configuration: results/demo.yaml (the demo's, no experiments.yaml here; "
                                      "experiment 'demo-exp')")
    assert main(["rank", "--dry-run", "--quiet"]) == 0 and capsys.readouterr().err == ""


def test_logs_say_when_they_show_a_tail(tmp_path, capsys):
    cfg = tiny_experiment(tmp_path, train=("alpha",), benchmarks=(("bench1", "eth3d"),), iters=6)
    assert main(["--config", str(cfg), "rank", "--quiet"]) == 0
    capsys.readouterr()
    assert main(["--config", str(cfg), "logs", "pretrain:SF", "--tail", "2"]) == 0
    out, err = capsys.readouterr()
    assert "# the last 2 of 6 lines (--tail 0 shows all)" in err and len(out.strip().splitlines()) == 1 + 2
    assert main(["--config", str(cfg), "logs", "pretrain:SF", "--tail", "0"]) == 0
    out, err = capsys.readouterr()
    assert "the last" not in err and len(out.strip().splitlines()) == 1 + 6


def test_a_report_on_stand_ins_says_so_in_its_title_and_datasets_table(tmp_path):
    from orchestrator.report.datasets_table import datasets_table
    real = ReportData("e", "stereo-anything", ["kitti15"], datasets=[DatasetInfo("KITTI2015", "K15", "benchmark")])
    assert "STAND-IN" not in real.title and "stand-in" not in datasets_table(real).caption.lower()
    demo = ReportData("e", "stereo-anything", ["kitti15"], datasets=[
        DatasetInfo("KITTI2015-like", "K15", "benchmark", meta={"standin_for": "KITTI 2015"}),
        DatasetInfo("Sintel-like", "Sin", "train", meta={"standin_for": "Sintel"})])
    assert demo.title.endswith("on procedural STAND-INS, not the real datasets")
    table = datasets_table(demo)
    assert "STAND-INS" in table.caption
    assert table.rows[0].cells[0].text == "Sintel-like [Sin] (stand-in for Sintel)"
    assert any("2 of the 2 datasets are stand-ins" in n for n in table.notes)


def overlaps(a, b) -> bool:
    return a.x0 < b.x1 and b.x0 < a.x1 and a.y0 < b.y1 and b.y0 < a.y1


def test_the_mix_curve_legend_covers_no_line():
    from orchestrator.report.figures import mix_curve_figure
    bench = ["kitti12", "kitti15", "middlebury", "eth3d"]
    rng = np.random.default_rng(0)
    rows = [ResultRow(f"MIX {k}", "mix", [f"d{i}" for i in range(k)], dict(zip(bench, rng.uniform(2, 20, 4))), k=k)
            for k in range(1, 12)]
    rows.append(ResultRow("SF", "baseline", [], dict(zip(bench, [10.0] * 4))))
    fig = mix_curve_figure(ReportData("e", "p", bench, rows=rows))
    FigureCanvasAgg(fig).draw()
    renderer = fig.canvas.get_renderer()
    (ax,) = fig.axes
    (legend,) = fig.legends
    assert not overlaps(legend.get_window_extent(renderer), ax.get_window_extent(renderer))


def test_the_qualitative_figure_shows_ground_truth_and_the_error_beside_each_prediction(tmp_path):
    from orchestrator.report.figures import qualitative_figure
    gt = np.full((8, 16), 4.0, np.float32)
    valid = np.ones((8, 16), bool)
    valid[:, :4] = False
    preds = []
    for run, offset in (("SF", 2.0), ("MIX 1", 0.5)):
        path = tmp_path / f"{run}.pfm"
        pred = gt + offset * np.linspace(0, 1, 16, dtype=np.float32)[None, :]
        write_pfm(path, pred)
        preds.append((run, path, float(np.abs(pred - gt)[valid].mean())))
    data = ReportData("e", "p", ["kitti15"], predictions=[Prediction(r, "kitti15", "000000_10", p) for r, p, _ in preds])
    data.ground_truth[("kitti15", "000000_10")] = (gt, valid)
    fig = qualitative_figure(data, runs=["SF", "MIX 1"])
    titles = [ax.get_title() for ax in fig.axes if ax.get_title()]
    assert titles == ["ground truth", "SF — K15 000000_10", f"error, EPE {preds[0][2]:.2f} px",
                      "MIX 1 — K15 000000_10", f"error, EPE {preds[1][2]:.2f} px"]


def test_shipped_documents_name_no_machine_paths():
    tracked = subprocess.run(["git", "ls-files", "README.md", "docs", "experiments.yaml"], cwd=REPO,
                             capture_output=True, text=True).stdout.split()
    assert tracked, "not a git checkout"
    pattern = re.compile(r"(?<![\w.])/(work|home|root|Users|scratch)/")
    found = [f"{f}:{i + 1}" for f in tracked if (REPO / f).is_file() and (REPO / f).suffix in (".md", ".csv", ".yaml")
             for i, line in enumerate((REPO / f).read_text(errors="replace").splitlines()) if pattern.search(line)]
    assert not found, found


def test_executor_gpus_default_to_the_machine(tmp_path, monkeypatch):
    cfg = tiny_experiment(tmp_path)
    data = yaml.safe_load(cfg.read_text())
    del data["executor"]["gpus"]
    cfg.write_text(yaml.safe_dump(data))
    gpus_present.cache_clear()
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "0,1")
    try:
        assert load_config(cfg).executor.gpus == 2
        assert load_config(cfg, executor="slurm").executor.gpus == 1
        assert load_config(cfg, ["executor.gpus=0"]).executor.gpus == 0
        gpus_present.cache_clear()
        monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "")
        assert load_config(cfg).executor.gpus == 0
    finally:
        gpus_present.cache_clear()


def test_the_demo_ends_with_the_top_of_its_ranking_and_where_the_report_is(tmp_path):
    import io
    from orchestrator.cli.demo import print_outcome
    cfg = load_config(tiny_experiment(tmp_path, train=("alpha", "beta", "gamma", "delta")))
    outcome = {"ranking": [{"rank": i + 1, "dataset": d, "mean": 10.0 + i} for i, d in
                           enumerate(["gamma", "alpha", "delta", "beta"])],
               "mixes": [{"k": 1, "mean": 9.5, "datasets": ["gamma"]}, {"k": 2, "mean": 8.25,
                                                                          "datasets": ["gamma", "alpha"]}]}
    out = io.StringIO()
    print_outcome(cfg, outcome, Path("results/demo.yaml"), Path("results/reports/report.md"), stream=out)
    lines = out.getvalue().splitlines()
    assert lines[0].startswith("demo ranking (stand-ins;") and lines[0].endswith("top 3 of 4:")
    assert [line.split()[1] for line in lines[1:4]] == ["gamma", "alpha", "delta"]
    assert lines[4] == "  best mix: MIX 2 (mean 8.25: gamma + alpha)"
    assert lines[5] == "report: results/reports/report.md"
    assert "--config results/demo.yaml" in lines[6]
