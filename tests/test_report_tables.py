"""Golden tests of the report's tables from a small hand-made ReportData (no store): exact Markdown text
(ordering, ranks, rounding, bold/underline, colour marks, check marks, missing cells) and the table decisions
every format shares. The expected numbers are worked out by hand in the comments."""
from __future__ import annotations

import re

from orchestrator.report.datasets_table import datasets_table
from orchestrator.report.markdown import render_table
from orchestrator.report.model import DatasetInfo, ReportData, ResultRow, RowGroup
from orchestrator.report.table import fmt
from orchestrator.report.tables import group_tables, methods_table, mix_table, single_table, strategy_table

B = ["kitti12", "kitti15", "middlebury", "eth3d"]


def _m(*values):
    return dict(zip(B, values))


def paper_like_data() -> ReportData:
    """Baseline mean (8.67+7.46+16.36+23.46)/4 = 13.9875 -> 13.99. Singles: FSD (4.13+3.64+6.56+2.76)/4 = 4.2725
    -> 4.27; SC (imported) (4.41+4.60+8.02+4.25)/4 = 5.32; Tar (5.005+9+7.3+3)/4 = 6.07625 -> 6.08 (5.005 shows
    as 5.01, 9.00 is worse than 7.46); CRE (8.67+6+10+3.004)/4 = 6.9185 -> 6.92 (8.67 equals the baseline: not
    lower; 3.004 shows as 3.00 and ties Tar's 3.00 for second); VK2 misses K15: no mean, no rank.
    Mixes: MIX 1 (4.45+3.67+6.59+3.20)/4 = 4.4775 -> 4.48; MIX 2 (4.02+3.51+5.98+3.31)/4 = 4.205 -> 4.21;
    MIX 3 misses E3D."""
    rows = [
        ResultRow("SF", "baseline", ["SceneFlow"], _m(8.67, 7.46, 16.36, 23.46), model="nmrf"),
        ResultRow("TartanAir", "single", ["TartanAir"], _m(5.005, 9.0, 7.3, 3.0), model="nmrf"),
        ResultRow("FoundationStereo", "single", ["FoundationStereo"], _m(4.13, 3.64, 6.56, 2.76), model="nmrf"),
        ResultRow("VKITTI2", "single", ["VKITTI2"], _m(20.1, None, 30.2, 25.0), model="nmrf"),
        ResultRow("CREStereo", "single", ["CREStereo"], _m(8.67, 6.0, 10.0, 3.004), model="nmrf"),
        ResultRow("SF→StereoCarla", "single", ["StereoCarla"], _m(4.41, 4.60, 8.02, 4.25), imported=True,
                  source="StereoCarla paper"),
        ResultRow("MIX 2", "mix", ["FoundationStereo", "StereoCarla"], _m(4.02, 3.51, 5.98, 3.31), k=2,
                  model="nmrf"),
        ResultRow("MIX 1", "mix", ["FoundationStereo"], _m(4.45, 3.67, 6.59, 3.20), k=1, model="nmrf"),
        ResultRow("MIX 3", "mix", ["FoundationStereo", "StereoCarla", "TartanAir"], _m(4.10, 3.60, 6.10, None),
                  k=3, model="nmrf"),
        ResultRow("PSMNet", "method", [], _m(30.51, 32.15, 33.53, 18.02), imported=True, source="published"),
        ResultRow("StereoAnything", "method", [], _m(3.01, 3.26, 2.69, 0.77), imported=True, source="published"),
    ]
    datasets = [DatasetInfo("FoundationStereo", "FSD"), DatasetInfo("StereoCarla", "SC"),
                DatasetInfo("TartanAir", "Tar")]
    return ReportData("paper", "stereo-anything", B, rows, datasets)


SINGLE_MD = """\
**Table: Zero-shot cross-domain error of single-dataset fine-tunes (protocol stereo-anything; lower is better)**

| Training data | K12 | K15 | Midd | E3D | Mean | Rank |
|:---|---:|---:|---:|---:|---:|---:|
| SF | 8.67 | 7.46 | 16.36 | 23.46 | 13.99 | – |
| SF→FoundationStereo | **4.13**▾ | **3.64**▾ | **6.56**▾ | **2.76**▾ | **4.27**▾ | 1 |
| SF→StereoCarla\\* | <u>4.41</u>▾ | <u>4.60</u>▾ | 8.02▾ | 4.25▾ | <u>5.32</u>▾ | 2 |
| SF→TartanAir | 5.01▾ | 9.00▴ | <u>7.30</u>▾ | <u>3.00</u>▾ | 6.08▾ | 3 |
| SF→CREStereo | 8.67▴ | 6.00▾ | 10.00▾ | <u>3.00</u>▾ | 6.92▾ | 4 |
| SF→VKITTI2 | 20.10▴ | – | 30.20▴ | 25.00▴ | – | – |

▾ lower than the baseline SF (green in the LaTeX), ▴ not lower (red).  
Bold: best, underlined: second best per column (baseline excluded).  
\\* imported results (StereoCarla paper), not measured by this experiment.
"""

MIX_MD = """\
**Table: Cumulative mixes of the top-ranked labelled datasets**

| Mix | FSD | SC | Tar | K12 | K15 | Midd | E3D | Mean |
|:---|:---:|:---:|:---:|---:|---:|---:|---:|---:|
| MIX 1 | ✓ |  |  | 4.45 | 3.67 | 6.59 | **3.20** | 4.48 |
| MIX 2 | ✓ | ✓ |  | **4.02** | **3.51** | **5.98** | 3.31 | **4.21** |
| MIX 3 | ✓ | ✓ | ✓ | 4.10 | 3.60 | 6.10 | – | – |
"""

METHODS_MD = """\
**Table: Comparison with other methods (zero-shot)**

| Method | K12 | K15 | Midd | E3D | Mean |
|:---|---:|---:|---:|---:|---:|
| PSMNet\\* | 30.51 | 32.15 | 33.53 | 18.02 | 28.55 |
| StereoAnything\\* | **3.01** | **3.26** | **2.69** | **0.77** | **2.43** |
| nmrf (SF) | 8.67 | 7.46 | 16.36 | 23.46 | 13.99 |
| nmrf + MIX 2 (ours) | 4.02 | 3.51 | 5.98 | 3.31 | 4.21 |

\\* imported results (published), not measured by this experiment.
"""

STRATEGY_MD = """\
**Table: Effect of the training strategy per model**

| Model | K12 | K15 | Midd | E3D | Mean |
|:---|---:|---:|---:|---:|---:|
| *Accuracy-focused model* |  |  |  |  |  |
| nmrf | 8.67 | 7.46 | 16.36 | 23.46 | 13.99 |
| nmrf† | 4.02 | 3.51 | 5.98 | 3.31 | 4.21 |
|  | ↓ 4.65 | ↓ 3.95 | ↓ 10.38 | ↓ 20.15 | ↓ 9.78 |
| *light* |  |  |  |  |  |
| light | 10.00 | 9.00 | 20.00 | 25.00 | 16.00 |
| light† | 5.00 | 9.50 | 7.00 | 4.30 | 6.45 |
|  | ↓ 5.00 | ↑ 0.50 | ↓ 13.00 | ↓ 20.70 | ↓ 9.55 |

† fine-tuned from the SF model on its best mix; ↓ the reduction of the error.
"""


def _with_second_model(data: ReportData) -> ReportData:
    """A second model (other experiment): baseline mean 64/4 = 16.00, best mix (5+9.5+7+4.3)/4 = 6.45."""
    light = [ResultRow("SF", "baseline", ["SceneFlow"], _m(10.0, 9.0, 20.0, 25.0), model="light"),
             ResultRow("MIX 1", "mix", ["FoundationStereo"], _m(5.0, 9.5, 7.0, 4.3), k=1, model="light"),
             ResultRow("MIX 2", "mix", ["FoundationStereo", "StereoCarla"], _m(6.0, 9.5, 7.0, 4.3), k=2,
                       model="light")]
    data.model_runs = [r for r in data.rows if r.kind in ("baseline", "mix")] + light
    data.model_groups = {"nmrf": "Accuracy-focused model"}
    return data


def test_single_table_markdown_golden():
    assert render_table(single_table(paper_like_data())) == SINGLE_MD


def test_single_table_rank_covers_measured_and_imported_rows():
    table = single_table(paper_like_data())
    names_ranks = [(r.cells[0].text, r.cells[-1].text) for r in table.rows]
    assert names_ranks == [("SF", "–"), ("SF→FoundationStereo", "1"), ("SF→StereoCarla", "2"),
                           ("SF→TartanAir", "3"), ("SF→CREStereo", "4"), ("SF→VKITTI2", None)]
    assert table.rows[2].cells[0].mark == "*"


def test_mix_table_markdown_golden():
    assert render_table(mix_table(paper_like_data())) == MIX_MD


def test_methods_table_markdown_golden():
    assert render_table(methods_table(paper_like_data())) == METHODS_MD


def test_strategy_table_only_with_several_models():
    data = paper_like_data()
    assert strategy_table(data) is None
    assert render_table(strategy_table(_with_second_model(data))) == STRATEGY_MD


def test_markdown_rows_have_the_header_column_count():
    data = _with_second_model(paper_like_data())
    data.groups = [RowGroup("pseudo", "Pseudo-stereo sources", data.of_kind("single")[:2],
                            columns=[("In", "indoor")])]
    tables = [single_table(data), mix_table(data), methods_table(data), strategy_table(data),
              *group_tables(data), datasets_table(data)]
    for table in tables:
        lines = [ln for ln in render_table(table).splitlines() if ln.startswith("|")]
        counts = {ln.replace("\\|", "").count("|") for ln in lines}
        assert counts == {len(table.columns) + 1}, table.key
        assert lines[1].count("---") == len(table.columns)


def test_group_table_bold_second_and_flags():
    data = paper_like_data()
    data.datasets += [DatasetInfo("COCO", meta={"indoor": True, "outdoor": True, "images": 118287}),
                      DatasetInfo("ADE20K", meta={"indoor": True, "outdoor": False})]
    rows = [ResultRow("COCO", "single", ["COCO"], _m(5.0, 5.5, 9.0, 4.0)),
            ResultRow("ADE20K", "single", ["ADE20K"], _m(6.0, 5.25, 9.5, 3.5))]
    data.groups = [RowGroup("pseudo", "Pseudo-stereo sources", rows,
                            columns=[("In", "indoor"), ("Out", "outdoor"), ("Images", "images")])]
    (table,) = group_tables(data)
    assert render_table(table).splitlines()[4:6] == [
        "| COCO | ✓ | ✓ | 118287 | **5.00** | <u>5.50</u> | **9.00** | <u>4.00</u> | **5.88** |",
        "| ADE20K | ✓ | — | – | <u>6.00</u> | **5.25** | <u>9.50</u> | **3.50** | <u>6.06</u> |"]


def test_datasets_table_measured_and_configured_columns():
    stats = {"resolutions": {"1280x720": 3}, "valid_pixels": 3 * 1280 * 720,
             "disparity": {"min": 1.2, "max": 700.4, "mean": 52.54, "median": 39.3}}
    sparse = {"resolutions": {"1242x375": 1, "1242x376": 1}, "valid_pixels": 100_000,
              "disparity": {"min": 4.0, "max": 232.0, "mean": 40.1, "median": 38.0}}
    data = ReportData("paper", "stereo-anything", B, datasets=[
        DatasetInfo("FoundationStereo", "FSD", meta={"venue": "CVPR25", "indoor": False, "outdoor": True,
                                                     "weather": True, "type": "Syn", "baseline": "-"}, stats=stats),
        DatasetInfo("KITTI2012", "K12", role="benchmark", meta={"type": "LiDAR", "focal_length": "720 px"},
                    stats=sparse),
        DatasetInfo("Sintel", meta={"resolution": "1024x436", "range": "0-972", "average": 66.5, "median": 25,
                                    "dense": True})])
    lines = render_table(datasets_table(data)).splitlines()
    # 3*1280*720 valid of 3*1280*720 pixels: dense. KITTI: 100000 of 1242*751 = 932742 pixels: not dense; two
    # sizes: (1242*375 + 1242*376) / 2 / 1e6 = 0.466 Mpx. Sintel: no stats, configured values.
    assert lines[4] == ("| FoundationStereo [FSD] | CVPR25 | — | ✓ | – | – | ✓ | ✓ | – | – | Syn | 1280×720 | – | – "
                        "| 1–700 | 52.5/39 |")
    assert lines[5] == "| Sintel | – | – | – | – | – | ✓ | – | – | – | – | 1024×436 | – | – | 0–972 | 66.5/25 |"
    assert lines[6] == ("| KITTI2012 (test) [K12] | – | – | – | – | – | — | – | – | – | LiDAR | ~0.5 Mpx | – | 720 px "
                        "| 4–232 | 40.1/38 |")


def test_rounding_is_half_up_once_and_never_minus_zero():
    assert [fmt(5.005), fmt(2.675), fmt(4.2725), fmt(-0.001), fmt(None)] == ["5.01", "2.68", "4.27", "0.00", "–"]


def test_missing_values_are_marked_not_zero():
    data = paper_like_data()
    vk2 = next(r for r in single_table(data).rows if r.cells[0].text == "SF→VKITTI2")
    assert vk2.cells[2].missing and vk2.cells[2].value is None
    assert not re.search(r"(?<![\d.])0\.00", render_table(single_table(data)))
