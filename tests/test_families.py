"""Parametric curve families (issue 20.5): deterministic from a seed, each with the shape it claims, written in
the export format and replayed from the file as from memory."""
from __future__ import annotations

import json

import numpy as np
import pytest

from orchestrator.cli import main
from orchestrator.results.curves import read_curves
from orchestrator.results.families import FAMILIES, family_curves
from orchestrator.results.strategies import parse_strategy, simulate
from stereo.errors import StereoError


def _means(cs, n):
    return {d: cs.at(d, n).mean(cs.benchmarks) for d in cs.datasets}


def _order(means):
    return sorted(means, key=lambda d: (means[d], d))


def test_families_are_deterministic_and_replicates_differ():
    for name in FAMILIES:
        a, b = family_curves(name, seed=3, replicates=2), family_curves(name, seed=3, replicates=2)
        assert [_means(c, 1000) for c in a] == [_means(c, 1000) for c in b]
        assert _means(a[0], 1000) != _means(a[1], 1000)                  # training noise between replicates
        assert _means(family_curves(name, seed=4, replicates=1)[0], 100) != _means(a[0], 100)
        cs = a[0]
        assert cs.fractions() == [0.1, 0.2, 0.33, 0.5] and len(cs.datasets) == 11 and cs.batch == 16
        s = cs.at(cs.datasets[0], 330)
        for bench in cs.benchmarks:                                      # the headline is the images' mean
            assert s.metrics[bench] == pytest.approx(float(np.mean(s.per_image[bench])))
    with pytest.raises(StereoError, match="unknown curve family 'nope'"):
        family_curves("nope")


def test_each_family_has_the_shape_it_claims():
    from orchestrator.stats import kendall_tau
    smooth = family_curves("smooth", replicates=1)[0]
    # settled at once: only image noise (sd 0.2 / sqrt(80)) swaps two finals that training noise brought close
    assert kendall_tau(_order(_means(smooth, 100)), _order(_means(smooth, 1000))) > 0.9
    late = family_curves("late-crossing", replicates=1)[0]
    final, early = _order(_means(late, 1000)), _order(_means(late, 100))
    assert set(early[-2:]) == {final[0], final[2]}                       # the two slow starters: worst early
    div = family_curves("diverging", replicates=1)[0]
    early, mid, final = _order(_means(div, 100)), _order(_means(div, 330)), _order(_means(div, 1000))
    assert early[0] == mid[0] == final[-1]                               # best up to a third, worst at the end
    plateau = family_curves("plateau", replicates=1)[0]
    spread = lambda n: np.ptp(list(_means(plateau, n).values()))         # noqa: E731
    assert spread(100) < 0.1 < 1.0 < spread(1000)
    noisy = family_curves("noisy-early", replicates=1)[0]
    # the early order is further from the final than smooth's
    assert kendall_tau(_order(_means(noisy, 100)), _order(_means(noisy, 1000))) < \
        kendall_tau(_order(_means(smooth, 100)), _order(_means(smooth, 1000)))


def test_budget_families_writes_curve_files_that_replay_as_the_family(tmp_path, capsys):
    assert main(["budget", "families", "--out", str(tmp_path), "--family", "late-crossing", "--seed", "2",
                 "--replicates", "2"]) == 0
    path = tmp_path / "late-crossing.csv"
    sets = read_curves(path)
    memory = family_curves("late-crossing", seed=2, replicates=2)
    assert len(sets) == 2
    for got, want in zip(sets, memory):
        assert _means(got, 200) == pytest.approx(_means(want, 200))
    specs = ["full", "halving:rungs=0.1/0.33", "asha:rungs=0.1/0.33", "extrapolate:rungs=0.1/0.33"]
    expected = simulate([(s, parse_strategy(s)) for s in specs], memory, slots=2)
    capsys.readouterr()
    for source in (["--curves", str(path)], ["--family", "late-crossing", "--seed", "2", "--replicates", "2"]):
        assert main(["budget", "simulate", *source, "--slots", "2", "--json",
                     *[a for s in specs for a in ("--strategy", s)]]) == 0
        result = json.loads(capsys.readouterr().out)
        assert [s["kendall_tau"]["mean"] for s in result["strategies"]] == \
            pytest.approx([s["kendall_tau"]["mean"] for s in expected["strategies"]])
        assert [s["makespan"]["mean"] for s in result["strategies"]] == \
            [s["makespan"]["mean"] for s in expected["strategies"]]
    # halving loses the late bloomers that extrapolation keeps
    taus = {s["strategy"]: s["kendall_tau"]["mean"] for s in expected["strategies"]}
    assert taus["extrapolate:rungs=0.1/0.33"] > taus["halving:rungs=0.1/0.33"] + 0.2
    assert main(["budget", "simulate", "--family", "nope"]) == 2
    assert "unknown curve family 'nope'" in capsys.readouterr().err
    assert main(["budget", "simulate", "--family", "smooth", "--curves", str(path)]) == 2
    assert "not both" in capsys.readouterr().err
