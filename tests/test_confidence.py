"""Bootstrap confidence: intervals hold the point estimate, shrink with more images, match the normal
approximation, are reproducible from the seed; ranks that the data cannot separate are flagged."""
from __future__ import annotations

import numpy as np

from orchestrator.report.confidence import bootstrap, single_table_bootstrap
from orchestrator.report.markdown import render_table
from orchestrator.report.model import ReportData, ResultRow
from orchestrator.report.tables import single_table

B = ["kitti12", "kitti15", "middlebury", "eth3d"]


def _row(name, per_image: dict[str, np.ndarray], kind="single") -> ResultRow:
    return ResultRow(name, kind, [name], {b: float(np.mean(v)) for b, v in per_image.items()},
                     per_image=per_image)


def _sample(rng, n, loc, scale=3.0):
    return {b: np.clip(rng.normal(loc + j, scale, n), 0, 100) for j, b in enumerate(B)}


def test_interval_contains_point_estimate_and_matches_normal_approximation():
    rng = np.random.default_rng(1)
    rows = [_row(f"d{i}", _sample(rng, 200, 5 + 3 * i)) for i in range(3)]
    result = bootstrap(rows, B, n_boot=2000, seed=0)
    for row, (lo, hi), per_bench in zip(rows, result.mean_interval, result.benchmark_interval):
        point = row.mean(B)
        assert lo < point < hi
        # the mean of four independent benchmark means: sd = sqrt(sum(var_b / n)) / 4
        sd = np.sqrt(sum(np.var(row.per_image[b]) / 200 for b in B)) / 4
        assert abs((hi - lo) - 2 * 1.96 * sd) < 0.15 * (2 * 1.96 * sd)
        for b in B:
            assert per_bench[b][0] < row.value(b) < per_bench[b][1]


def test_interval_shrinks_with_more_images():
    widths = []
    for n in (20, 80, 320):
        rng = np.random.default_rng(7)
        (lo, hi), = bootstrap([_row("d", _sample(rng, n, 8.0))], B, n_boot=1000, seed=3).mean_interval
        widths.append(hi - lo)
    assert widths[0] > widths[1] > widths[2]
    assert 1.5 < widths[0] / widths[1] < 2.7  # ~ sqrt(4) = 2


def test_seeded_and_reproducible():
    rng = np.random.default_rng(2)
    rows = [_row("a", _sample(rng, 50, 5)), _row("b", _sample(rng, 50, 5.2))]
    one = bootstrap(rows, B, n_boot=300, seed=11)
    two = bootstrap(rows, B, n_boot=300, seed=11)
    other = bootstrap(rows, B, n_boot=300, seed=12)
    assert one.mean_interval == two.mean_interval and one.rank_probability == two.rank_probability
    assert one.mean_interval != other.mean_interval


def test_rank_probability_and_separability():
    rng = np.random.default_rng(4)
    clear = [_row("best", _sample(rng, 100, 2.0, 1.0)), _row("worst", _sample(rng, 100, 10.0, 1.0))]
    result = bootstrap(clear, B, n_boot=500)
    assert result.rank_probability == [1.0, 1.0]
    assert result.separable_from_next(0) and result.separable_from_next(1)
    base = _sample(rng, 100, 6.0, 4.0)
    twins = [_row("x", base), _row("y", {b: v[::-1].copy() for b, v in base.items()})]  # same mean, other images
    result = bootstrap(twins, B, n_boot=500)
    assert not result.separable_from_next(0)
    assert 0.3 < result.rank_probability[0] < 0.7


def test_paired_resampling_separates_a_small_consistent_gain():
    """Every image 0.2 better, large spread between images: only a paired bootstrap can tell the rows apart."""
    rng = np.random.default_rng(5)
    base = {b: rng.uniform(10, 60, 40) for b in B}
    better = {b: v - 0.2 for b, v in base.items()}
    result = bootstrap([_row("better", better), _row("base", base)], B, n_boot=500)
    assert result.beats_next == [1.0] and result.separable_from_next(0)
    lo0, hi0 = result.mean_interval[0]
    lo1, hi1 = result.mean_interval[1]
    assert lo1 < hi0  # the marginal intervals overlap nevertheless


def test_rows_without_per_image_metrics_count_as_exact():
    rng = np.random.default_rng(6)
    measured = _row("m", _sample(rng, 60, 5.0))
    imported = ResultRow("imp", "single", ["imp"], {b: 50.0 for b in B}, imported=True)
    result = bootstrap([measured, imported], B, n_boot=200)
    assert result.mean_interval[1] is None and result.mean_interval[0] is not None
    assert result.rank_probability == [1.0, 1.0]


def test_single_table_shows_intervals_and_flags():
    rng = np.random.default_rng(8)
    base = _sample(rng, 30, 6.0, 4.0)
    rows = [_row("SF", _sample(rng, 30, 20.0), kind="baseline"), _row("FSD", _sample(rng, 30, 2.0, 1.0)),
            _row("SC", base), _row("Tar", {b: v[::-1] + 0.01 for b, v in base.items()})]
    data = ReportData("e", "stereo-anything", B, rows)
    conf = single_table_bootstrap(data, n_boot=300)
    assert conf.baseline_interval is not None
    table = single_table(data, conf)
    assert table.columns[-1] == "P(rank)"
    text = render_table(table)
    fsd = next(ln for ln in text.splitlines() if ln.startswith("| SF→FSD"))
    sc = next(ln for ln in text.splitlines() if ln.startswith("| SF→SC"))
    lo, hi = conf.mean_interval[0]
    assert f"[{lo:.2f}, {hi:.2f}]" in fsd and fsd.split("|")[-3].strip() == "1"
    assert sc.split("|")[-3].strip() == "2≈"  # Tar: SC's values on other images, + 0.01
    assert "≈: the data cannot separate" in text
