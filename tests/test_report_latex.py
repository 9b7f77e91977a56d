"""Golden LaTeX of the tables (colours, bold, underline, check marks, deltas, shading) and the standalone report
compiled with pdflatex, whose text (pdftotext) must hold the table's numbers."""
from __future__ import annotations

import shutil
import subprocess

import numpy as np
import pytest

from conftest import require
from orchestrator.report.latex import REQUIRED_STY, escape, render_table
from orchestrator.report.model import DatasetInfo, ResultRow, RowGroup
from orchestrator.report.render import write_report
from orchestrator.report.tables import mix_table, single_table, strategy_table
from test_report_tables import _with_second_model, paper_like_data

G = r"\textcolor{OliveGreen}"
R = r"\textcolor{red}"
SHADE = r"\rowcolor{gray!10} "

SINGLE_TEX = "\n".join([
    r"\begin{table}[htbp]",
    r"\centering",
    r"\caption{Zero-shot cross-domain error of single-dataset fine-tunes (protocol stereo-anything; lower is better)}",
    r"\label{tab:single}",
    r"\begin{tabular}{lrrrrrr}",
    r"\toprule",
    r"Training data & K12 & K15 & Midd & E3D & Mean & Rank \\",
    r"\midrule",
    r"SF & 8.67 & 7.46 & 16.36 & 23.46 & 13.99 & -- \\",
    r"\midrule",
    SHADE + rf"SF$\rightarrow$FoundationStereo & {G}{{\textbf{{4.13}}}} & {G}{{\textbf{{3.64}}}} & "
            rf"{G}{{\textbf{{6.56}}}} & {G}{{\textbf{{2.76}}}} & {G}{{\textbf{{4.27}}}} & 1 \\",
    rf"SF$\rightarrow$StereoCarla$^{{*}}$ & {G}{{\underline{{4.41}}}} & {G}{{\underline{{4.60}}}} & {G}{{8.02}} & "
    rf"{G}{{4.25}} & {G}{{\underline{{5.32}}}} & 2 \\",
    SHADE + rf"SF$\rightarrow$TartanAir & {G}{{5.01}} & {R}{{9.00}} & {G}{{\underline{{7.30}}}} & "
            rf"{G}{{\underline{{3.00}}}} & {G}{{6.08}} & 3 \\",
    rf"SF$\rightarrow$CREStereo & {R}{{8.67}} & {G}{{6.00}} & {G}{{10.00}} & {G}{{\underline{{3.00}}}} & "
    rf"{G}{{6.92}} & 4 \\",
    SHADE + rf"SF$\rightarrow$VKITTI2 & {R}{{20.10}} & -- & {R}{{30.20}} & {R}{{25.00}} & -- & -- \\",
    r"\bottomrule",
    r"\end{tabular}",
    r"\par\smallskip{\footnotesize \textcolor{OliveGreen}{Green}: lower than the baseline SF; "
    r"\textcolor{red}{red}: not lower.\par Bold: best, underlined: second best per column (baseline excluded).\par "
    r"* imported results (StereoCarla paper), not measured by this experiment.\par}",
    r"\end{table}", ""])

MIX_TEX = "\n".join([
    r"\begin{table}[htbp]",
    r"\centering",
    r"\caption{Cumulative mixes of the top-ranked labelled datasets}",
    r"\label{tab:mix}",
    r"\resizebox{\ifdim\width>\linewidth\linewidth\else\width\fi}{!}{%",
    r"\begin{tabular}{lcccrrrrr}",
    r"\toprule",
    r"Mix & FSD & SC & Tar & K12 & K15 & Midd & E3D & Mean \\",
    r"\midrule",
    r"MIX 1 & \checkmark{} &  &  & 4.45 & 3.67 & 6.59 & \textbf{3.20} & 4.48 \\",
    SHADE + r"MIX 2 & \checkmark{} & \checkmark{} &  & \textbf{4.02} & \textbf{3.51} & \textbf{5.98} & 3.31 & "
            r"\textbf{4.21} \\",
    r"MIX 3 & \checkmark{} & \checkmark{} & \checkmark{} & 4.10 & 3.60 & 6.10 & -- & -- \\",
    r"\bottomrule",
    r"\end{tabular}",
    r"}",
    r"\end{table}", ""])

DOWN = r"${\color{red}\downarrow "
STRATEGY_ROWS = [
    r"\multicolumn{6}{l}{\textit{Accuracy-focused model}} \\",
    r"nmrf & 8.67 & 7.46 & 16.36 & 23.46 & 13.99 \\",
    SHADE + r"nmrf$^\dagger$ & 4.02 & 3.51 & 5.98 & 3.31 & 4.21 \\",
    f" & {DOWN}4.65}}$ & {DOWN}3.95}}$ & {DOWN}10.38}}$ & {DOWN}20.15}}$ & {DOWN}9.78}}$ \\\\",
    r"\midrule",
    r"\multicolumn{6}{l}{\textit{light}} \\",
    r"light & 10.00 & 9.00 & 20.00 & 25.00 & 16.00 \\",
    SHADE + r"light$^\dagger$ & 5.00 & 9.50 & 7.00 & 4.30 & 6.45 \\",
    f" & {DOWN}5.00}}$ & $\\uparrow 0.50$ & {DOWN}13.00}}$ & {DOWN}20.70}}$ & {DOWN}9.55}}$ \\\\",
]


def test_single_table_latex_golden():
    assert render_table(single_table(paper_like_data())) == SINGLE_TEX


def test_mix_table_latex_golden():
    assert render_table(mix_table(paper_like_data())) == MIX_TEX


def test_strategy_table_latex_golden():
    lines = render_table(strategy_table(_with_second_model(paper_like_data()))).splitlines()
    assert lines[8:8 + len(STRATEGY_ROWS)] == STRATEGY_ROWS
    assert lines[-2] == (r"\par\smallskip{\footnotesize $^\dagger$ fine-tuned from the SF model on its best mix; "
                         r"$\downarrow$ the reduction of the error.\par}")


def test_escape_specials_and_symbols():
    assert escape("my_run & 50% #1 {x} ~ ^") == r"my\_run \& 50\% \#1 \{x\} \textasciitilde{} \textasciicircum{}"
    assert escape("SF→FSD ✓ 0–972 1280×720") == r"SF$\rightarrow$FSD \checkmark{} 0--972 1280$\times$720"


def _pdftext(tex_dir) -> str:
    run = subprocess.run(["pdflatex", "-interaction=nonstopmode", "-halt-on-error", "report.tex"], cwd=tex_dir,
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stdout[-3000:]
    return subprocess.run(["pdftotext", "-layout", "report.pdf", "-"], cwd=tex_dir, capture_output=True,
                          text=True, check=True, timeout=60).stdout


@pytest.mark.latex
def test_latex_report_compiles_and_holds_the_numbers(tmp_path):
    require(shutil.which("pdflatex") is not None, "pdflatex")
    require(shutil.which("pdftotext") is not None, "pdftotext (poppler-utils)")
    found = subprocess.run(["kpsewhich", *REQUIRED_STY], capture_output=True, text=True).stdout.split()
    missing = [sty for sty in REQUIRED_STY if not any(path.endswith("/" + sty) for path in found)]
    require(not missing, f"TeX files {missing} (apt-get install texlive-latex-recommended texlive-latex-extra "
                         "texlive-fonts-recommended, as the README says)")
    data = _with_second_model(paper_like_data())
    custom = ResultRow("my_run & 50%", "custom", ["FoundationStereo"], {"kitti12": 7.77})
    data.rows.append(custom)
    data.groups = [RowGroup("custom", "Custom training sets", [custom])]
    edges = list(range(0, 101, 5))
    counts = np.histogram(np.random.default_rng(0).gamma(2.0, 10.0, 2000), bins=edges)[0].tolist()
    data.datasets[0].stats = {"resolutions": {"1280x720": 2}, "valid_pixels": 2 * 1280 * 720,
                              "disparity": {"min": 1, "max": 700, "mean": 52.5, "median": 39},
                              "histogram": {"edges": edges, "counts": counts}}
    data.datasets.append(DatasetInfo("KITTI2015", "K15", role="benchmark"))
    rng = np.random.default_rng(1)
    for row in data.rows[:3]:  # SF, TartanAir, FoundationStereo: per-image metrics for the intervals
        noise = {b: rng.normal(0.0, 1.0, 25) for b in row.metrics}
        row.per_image = {b: v + noise[b] - noise[b].mean() for b, v in row.metrics.items()}
    files = write_report(data, tmp_path, "latex", ci=True, n_boot=200)
    assert {p.name for p in files.tables} == {"datasets.tex", "single.tex", "mix.tex", "methods.tex",
                                              "strategy.tex", "group-custom.tex"}
    assert {p.name for p in files.figures} >= {"disparity_histograms.pdf", "mix_curve.pdf"}
    text = _pdftext(tmp_path)
    single = [ln.split() for ln in text.splitlines() if "FoundationStereo" in ln and "4.27" in ln]
    assert single and single[0][1:6] == ["4.13", "3.64", "6.56", "2.76", "4.27"]
    assert single[0][6].startswith("[") and single[0][8] == "1"  # "[lo," "hi]" then the rank, P(rank)
    for number in ("13.99", "6.08", "4.21", "28.55", "2.43", "9.78", "52.5/39", "1280×720"):
        assert number in text, number
    assert "MIX 3" in text and "✓" in text and "my_run & 50%" in text
