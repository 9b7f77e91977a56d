"""Budget strategies replayed on a hand-made curve set whose right answers are plain (issue 20.3): each strategy
stops exactly the datasets it should, its compute is counted exactly, its fidelity matches scipy's tau."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import kendalltau

from orchestrator.cli import main
from orchestrator.results.curves import COLUMNS, CurveSet, Standing, curves_frame, read_curves
from orchestrator.results.strategies import (Asha, Extrapolate, Full, Halving, Hyperband, TopK, full_makespan,
                                            halving_step, parse_strategy, power_law_final, replay, simulate)
from stereo.errors import StereoError

sys.path.insert(0, str(Path(__file__).parent))

BENCH = ["kitti", "eth3d"]
# mean error at iterations 10, 30 and 100 of a 100-iteration schedule; E starts worst and ends best
MEANS = {"A": (5, 3, 1), "B": (6, 4, 2), "C": (7, 5, 3), "D": (8, 6, 4), "E": (20, 2.5, 0.5), "F": (9, 7, 5)}
WIGGLE = np.tile([1.0, -1.0], 10)             # 20 images


def _curves(noisy_c_at_30: bool = False, replicate: int = 0, shift: dict | None = None) -> CurveSet:
    """Per-image values are the mean plus a wiggle shared by every dataset (paired differences are exact), but
    C at 30 with its own ±8 wiggle when `noisy_c_at_30` (a tie with the K-th best under the confidence rule)."""
    cs = CurveSet(experiment="hand", model="m", replicate=replicate, iters=100, batch=2, benchmarks=BENCH,
                  metrics={b: "epe" for b in BENCH}, datasets=list(MEANS))
    for d, means in MEANS.items():
        for n, m in zip((10, 30, 100), means):
            m = m + (shift or {}).get(d, 0.0)
            wiggle = WIGGLE * 8 if (noisy_c_at_30 and d == "C" and n == 30) else WIGGLE
            cs.points.setdefault(d, {})[n] = Standing(
                dataset=d, label=d, node=f"{d}@{n}", iteration=n, iters=100, metrics={b: float(m) for b in BENCH},
                per_image={b: m + wiggle for b in BENCH}, images={b: [f"im{i:02d}" for i in range(20)] for b in BENCH})
    return cs


FULL = ["E", "A", "B", "C", "D", "F"]


def _tau(order, reference=FULL):
    return kendalltau([reference.index(x) for x in order], range(len(order))).statistic


def test_full_trains_everything_and_agrees_with_itself():
    out = replay(Full(), _curves())
    assert out.reached == {d: 100 for d in MEANS} and out.steps == []
    (s,) = simulate([("full", Full())], [_curves()])["strategies"]
    assert s["replicates"][0]["ranking"] == FULL
    assert s["compute_fraction"]["mean"] == 1.0 and s["kendall_tau"]["mean"] == 1.0
    assert s["top_k_recall"]["mean"] == 1.0 and s["regret"]["mean"] == 0.0


def test_one_shot_top_k_stops_all_but_the_k_best_at_f_and_loses_the_late_bloomer():
    out = replay(TopK(k=3, f=0.1), _curves())
    assert [st["stopped"] for st in out.steps] == [["D", "F", "E"]]
    assert out.reached == {"A": 100, "B": 100, "C": 100, "D": 10, "E": 10, "F": 10}
    (s,) = simulate([("topk:k=3,f=0.1", TopK(k=3, f=0.1))], [_curves()])["strategies"]
    rep = s["replicates"][0]
    assert rep["ranking"] == ["A", "B", "C", "D", "F", "E"]
    assert rep["budget"] == {"strategy": "topk:k=3,f=0.1", "iterations_spent": (3 * 100 + 3 * 10) * 2,
                             "iterations_full": 6 * 100 * 2, "fraction": 660 / 1200}
    assert rep["kendall_tau"] == pytest.approx(_tau(rep["ranking"]))
    assert rep["top_k_recall"] == pytest.approx(2 / 3)         # {A, B, C} against {E, A, B}
    assert rep["regret"] == pytest.approx(1.0 - 0.5)             # A's final error minus E's


def test_plain_halving_stops_every_dataset_below_k_at_each_rung():
    h = Halving(eta=2, keep=2, rungs=(0.1, 0.3), confidence=False)
    out = replay(h, _curves())
    # rung 10: K = max(2, ceil(6/2)) = 3 -> D, F, E stopped; rung 30: K = max(2, ceil(3/2)) = 2 -> C stopped
    assert [(st["iteration"], st["k"], st["stopped"]) for st in out.steps] == [(10, 3, ["D", "F", "E"]),
                                                                             (30, 2, ["C"])]
    assert out.reached == {"A": 100, "B": 100, "C": 30, "D": 10, "E": 10, "F": 10}
    (s,) = simulate([("h", h)], [_curves()])["strategies"]
    assert s["replicates"][0]["ranking"] == ["A", "B", "C", "D", "F", "E"]
    assert s["compute_fraction"]["mean"] == (100 + 100 + 30 + 3 * 10) * 2 / 1200


def test_the_confidence_rule_keeps_a_tie_that_the_plain_rule_stops():
    h = Halving(eta=2, keep=2, rungs=(0.1, 0.3), confidence=True, n_boot=500)
    out = replay(h, _curves(noisy_c_at_30=True))
    # at 30, C is 1 worse than B on average but ±7 per image: within the interval, kept to the end
    assert [st["stopped"] for st in out.steps] == [["D", "F", "E"], []]
    assert out.reached == {"A": 100, "B": 100, "C": 100, "D": 10, "E": 10, "F": 10}
    plain = replay(Halving(eta=2, keep=2, rungs=(0.1, 0.3), confidence=False), _curves(noisy_c_at_30=True))
    assert plain.reached["C"] == 30
    # without per-image values nothing can be shown worse: the confidence rule stops nobody
    bare = _curves()
    for by_n in bare.points.values():
        for s in by_n.values():
            s.per_image, s.images = {}, {}
    assert replay(h, bare).reached == {d: 100 for d in MEANS}


def test_power_law_extrapolation_recovers_known_curves():
    assert power_law_final([(10, 5.0)], 100) == 5.0                       # one point predicts itself
    assert power_law_final([(10, 5.0), (30, 3.0)], 100) == pytest.approx(2.0 + 30 / 100)   # y = 2 + 30/n
    curve = [(n, 1 + 4 * n ** -0.5) for n in (4, 16, 64)]                 # c = 0.5 lies on the grid
    assert power_law_final(curve, 256) == pytest.approx(1.25)
    assert power_law_final([(10, 20.0), (30, 2.5)], 100) == 0.0           # falls below 0: clamped


def test_extrapolation_keeps_the_late_bloomer_that_halving_drops():
    x = Extrapolate(eta=2, keep=2, rungs=(0.1, 0.3))
    out = replay(x, _curves())
    # rung 10: one point each, no decision; rung 30: predicted finals (y = a + b/n through both points)
    # A 2.3, B 3.3, C 4.3, D 5.3, E 0 (clamped), F 6.3; K = max(2, ceil(6/2)) = 3 -> C, D, F stopped
    assert [(st["iteration"], st["stopped"]) for st in out.steps] == [(10, []), (30, ["C", "D", "F"])]
    assert out.reached == {"A": 100, "B": 100, "C": 30, "D": 30, "E": 100, "F": 30}
    (s,) = simulate([("x", x)], [_curves()])["strategies"]
    rep = s["replicates"][0]
    assert rep["ranking"] == FULL and rep["kendall_tau"] == 1.0 and rep["regret"] == 0.0
    assert rep["budget"]["fraction"] == (3 * 100 + 3 * 30) * 2 / 1200


def test_hyperband_brackets_hedge_against_the_first_rung():
    hb = Hyperband(eta=2, keep=2, rungs=(0.1, 0.3))
    out = replay(hb, _curves())
    # bracket 0 is plain halving from rung 10 (A, B to the end; C at 30; D, E, F at 10); bracket 1 starts at 30:
    # K = 3 of 6 -> E, A, B to the end, C, D, F stopped at 30. Each dataset ends at its furthest point.
    assert [(st["bracket"], st["iteration"], st["stopped"]) for st in out.steps] == \
        [(0, 10, ["D", "F", "E"]), (0, 30, ["C"]), (1, 30, ["C", "D", "F"])]
    assert out.reached == {"A": 100, "B": 100, "C": 30, "D": 30, "E": 100, "F": 30}
    (s,) = simulate([("hb", hb)], [_curves()])["strategies"]
    assert s["replicates"][0]["ranking"] == FULL and s["compute_fraction"]["mean"] == (3 * 100 + 3 * 30) * 2 / 1200


def test_asha_on_two_slots_promotes_as_datasets_finish_and_its_make_span_is_counted_by_hand():
    a = Asha(eta=2, keep=2, rungs=(0.1, 0.3))
    out = replay(a, _curves(), slots=2)
    # segments take 10, 20 and 70 iterations. t=0 A, B start; t=10 both at rung 10: top floor(2/2) = 1 -> A goes on
    # (to 30 at t=30), C starts; t=20 C: A still the only one; D starts; t=30 A at 30 (alone: floor(1/2) = 0),
    # D at 10: top 2 of 4 -> B on (t=50), E starts (t=40); t=40 F starts; t=50 B at 30: top 1 of 2 -> A on
    # (t=120); every dataset is through rung 10 (closed): K = max(2, ceil(6/2)) = 3 -> C on (t=70); t=70 rung 30
    # closed: K = max(2, ceil(3/2)) = 2 -> B on (t=140). The same datasets as plain halving stops.
    assert out.reached == {"A": 100, "B": 100, "C": 30, "D": 10, "E": 10, "F": 10}
    assert [(st["iteration"], st["k"], st["stopped"]) for st in out.steps] == [(10, 3, ["D", "E", "F"]),
                                                                             (30, 2, ["C"])]
    assert out.makespan == 140
    plain = Halving(eta=2, keep=2, rungs=(0.1, 0.3), confidence=False)
    # synchronous on 2 slots: 6 x 10 -> 30; A, B, C x 20 -> 70; A, B x 70 -> 140
    assert replay(plain, _curves(), slots=2).makespan == 140
    # on 3 slots halving waits less (20 + 20 + 70 = 110) and ASHA's early floor(n/eta) holds A back: 120
    assert replay(plain, _curves(), slots=3).makespan == 110 and replay(a, _curves(), slots=3).makespan == 120
    assert replay(Full(), _curves(), slots=2).makespan == 300 == full_makespan(6, 100, 2)
    # Hyperband on 2 slots: bracket 0 as halving (140); bracket 1 trains D, E, F from 10 to 30 (2 rounds of 20:
    # 180) and E from 30 to 100 (250); A, B, C are already there
    assert replay(Hyperband(eta=2, keep=2, rungs=(0.1, 0.3)), _curves(), slots=2).makespan == 250
    (s,) = simulate([("asha:eta=2,keep=2", a)], [_curves()], slots=2)["strategies"]
    rep = s["replicates"][0]
    assert rep["budget"]["iterations_spent"] == (100 + 100 + 30 + 3 * 10) * 2
    assert rep["makespan"] == 140 and rep["makespan_fraction"] == 140 / 300
    assert rep["ranking"] == ["A", "B", "C", "D", "F", "E"]


def test_asha_promotes_an_early_finisher_that_synchronous_halving_would_stop():
    c = _curves()
    c.datasets = ["D", "F", "A", "B", "C", "E"]       # the mediocre D and F start first
    out = replay(Asha(eta=2, keep=2, rungs=(0.1, 0.3)), c, slots=2)
    # t=10: D best of {D, F} -> on to 30 although 4th of 6 at rung 10; later A, B (and C once rung 10 closes)
    # follow; rung 30 closes with A 3, B 4, C 5, D 6 -> A (on at t=40), B (on at t=100, ends at 170)
    assert out.reached == {"D": 30, "F": 10, "A": 100, "B": 100, "C": 30, "E": 10}
    assert [(st["iteration"], st["k"], st["stopped"]) for st in out.steps] == [(10, 4, ["F", "E"]),
                                                                             (30, 2, ["D", "C"])]
    assert out.makespan == 170
    assert replay(Halving(eta=2, keep=2, rungs=(0.1, 0.3), confidence=False), c).reached["D"] == 10


def test_default_rungs_are_the_recorded_fractions():
    assert _curves().fractions() == [0.1, 0.3]
    assert Halving().fractions(_curves().fractions()) == [0.1, 0.3]
    assert Halving(eta=3).fractions([1.0]) == pytest.approx([1 / 9, 1 / 3])
    assert TopK().fractions([0.3, 0.1, 1.0]) == [0.1]


def test_fidelity_is_scored_against_other_replicates_when_there_are_some():
    # replicate 1 swaps A and B at the end: replicate 0's full ranking is then one swap from the reference
    sets = [_curves(replicate=0), _curves(replicate=1, shift={"A": 1.5})]
    result = simulate([("full", Full())], sets)
    assert result["reference"] == "other replicates"
    taus = [r["kendall_tau"] for r in result["strategies"][0]["replicates"]]
    assert taus == pytest.approx([_tau(FULL, ["E", "B", "A", "C", "D", "F"]),
                                  _tau(["E", "B", "A", "C", "D", "F"], FULL)])
    assert result["strategies"][0]["kendall_tau"]["n"] == 2


@pytest.mark.parametrize("text, match", [
    ("halving:foo=1,eta=2,bar=3", r"unknown parameter\(s\) foo, bar"),
    ("topk:k=x", "k='x' is not a valid value"),
    ("halving:eta=1", "eta must be > 1"),
    ("hyperband2", "unknown strategy 'hyperband2'"),
    ("halving:confidence=maybe", "confidence='maybe'"),
])
def test_bad_strategies_name_what_is_wrong(text, match):
    with pytest.raises(StereoError, match=match):
        parse_strategy(text)


def test_parse_strategy_reads_every_parameter():
    h = parse_strategy("halving:eta=2,keep=4,confidence=no,rungs=0.3/0.1,level=0.9,n_boot=50,seed=7")
    assert h == Halving(eta=2.0, keep=4, rungs=(0.1, 0.3), confidence=False, level=0.9, n_boot=50, seed=7)
    assert parse_strategy("topk:k=2,f=0.25") == TopK(k=2, f=0.25) and parse_strategy("full") == Full()
    assert parse_strategy("hyperband:eta=2,confidence=yes") == Hyperband(eta=2.0, confidence=True)
    assert parse_strategy("extrapolate:min_points=3,keep=2") == Extrapolate(min_points=3, keep=2)
    assert parse_strategy("asha:eta=2,keep=1,rungs=0.1/0.3") == Asha(eta=2.0, keep=1, rungs=(0.1, 0.3))
    with pytest.raises(StereoError, match=r"unknown parameter\(s\) confidence \(asha takes: eta, keep, rungs\)"):
        parse_strategy("asha:confidence=no")


def test_budget_simulate_on_a_file_prints_json_and_refuses_bad_input(tmp_path, capsys):
    path = tmp_path / "hand.csv"
    curves_frame([_curves()], per_image=True).to_csv(path, index=False)
    (back,) = read_curves(path)
    assert back.at("C", 30).per_image["eth3d"].tolist() == (5 + WIGGLE).tolist()
    capsys.readouterr()
    assert main(["budget", "simulate", "--curves", str(path), "--strategy", "topk:k=3,f=0.1",
                 "--strategy", "halving:eta=2,keep=2,confidence=no", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert [s["compute_fraction"]["mean"] for s in result["strategies"]] == [660 / 1200, 520 / 1200]
    assert result["strategies"][1]["replicates"][0]["ranking"] == ["A", "B", "C", "D", "F", "E"]
    assert main(["budget", "simulate", "--curves", str(path), "--strategy", "asha:eta=2,keep=2", "--slots", "2",
                 "--json"]) == 0
    (a,) = json.loads(capsys.readouterr().out)["strategies"]
    assert a["makespan"]["mean"] == 140 and a["makespan_fraction"]["mean"] == 140 / 300
    assert main(["budget", "simulate", "--curves", str(path), "--slots", "0"]) == 2
    assert "--slots must be >= 1" in capsys.readouterr().err
    assert main(["budget", "simulate", "--curves", str(path), "--strategy", "halving:kep=2"]) == 2
    assert "unknown parameter(s) kep" in capsys.readouterr().err
    frame = curves_frame([_curves()])
    frame.loc[3, "value"] = np.nan
    frame[COLUMNS].to_csv(path, index=False)
    assert main(["budget", "simulate", "--curves", str(path)]) == 2
    assert "line 5: column 'value'" in capsys.readouterr().err


def _run(d: str, per_image_mean: float, rep: int, n: int = 30) -> Standing:
    values = per_image_mean + 0.01 * WIGGLE
    return Standing(dataset=d, label=d, node=f"{d}#{rep}@{n}", iteration=n, iters=100,
                    metrics={b: float(values.mean()) for b in BENCH}, per_image={b: values for b in BENCH},
                    images={b: [f"im{i:02d}" for i in range(20)] for b in BENCH})


def test_the_confidence_rule_on_replicate_means_draws_the_replicates_too():
    # A: both replicates at 1.0; B: 0.5 and 3.5 (mean 2.0), each with almost no image noise. Over the images
    # alone B is surely worse than A; drawing B's replicates (1 in 4 draws: replicate 0 twice, 0.5) it is not
    from orchestrator.results.curves import replicate_standing
    a = replicate_standing([_run("A", 1.0, 0), _run("A", 1.0, 1)], BENCH)
    b = replicate_standing([_run("B", 0.5, 0), _run("B", 3.5, 1)], BENCH)
    assert b.metrics == {k: pytest.approx(2.0) for k in BENCH} and b.node == "B#0@30"
    assert b.per_image["kitti"] == pytest.approx(2.0 + 0.01 * WIGGLE)
    assert halving_step([a, b], BENCH, keep=1, eta=100) == []
    # the same means as one run each (no replicates to draw): B is stopped
    assert halving_step([_run("A", 1.0, 0), _run("B", 2.0, 0)], BENCH, keep=1, eta=100) == ["B"]
    assert replicate_standing([a.replicates[0]], BENCH) is a.replicates[0]    # one replicate: the run itself


def test_the_replay_over_replicate_means_decides_on_the_means_and_counts_every_replicate():
    # replicate 1 moves C far below A at 30 and B above everyone: the means at 30 are A 3, B 6, C 3.5, ...
    sets = [_curves(replicate=0), _curves(replicate=1, shift={"C": -3.0, "B": 4.0})]
    result = simulate([("halving:eta=2,keep=2,confidence=no,rungs=0.3", Halving(eta=2, keep=2, rungs=(0.3,),
                                                                                confidence=False))], sets)
    (s,) = result["strategies"]
    over = s["over_replicates"]
    # means at 30 (A 3, B 6, C 3.5, D 6, E 2.5, F 7): K = max(2, ceil(6/2)) = 3 go on: E, A, C
    assert over["rungs"][0]["stopped"] == ["B", "D", "F"]          # by mean, ties (B, D at 6) by name
    assert over["ranking"][:3] == ["E", "A", "C"] and over["ranking"][3:] == ["B", "D", "F"]
    assert over["budget"] == {"strategy": "halving:eta=2,keep=2,confidence=no,rungs=0.3", "replicates": 2,
                              "iterations_spent": (3 * 100 + 3 * 30) * 2 * 2, "iterations_full": 6 * 100 * 2 * 2,
                              "fraction": 390 / 600}
    # replicate 0 alone would stop C (5 at 30, below A 3, E 2.5, B 4): the mean is what decided
    assert "C" in s["replicates"][0]["rungs"][0]["stopped"]
    # one replicate: no replay over means, and compute as before (no replicates key)
    (one,) = simulate([("full", Full())], [_curves()])["strategies"]
    assert "over_replicates" not in one and "replicates" not in one["replicates"][0]["budget"]


def test_the_simulators_noise_ceiling_is_the_one_rank_stores():
    # three replicates: the ceiling is stats.noise_ceiling (disjoint halves of one replicate each: every pair),
    # not each replicate against the others' mean, which is what the full strategy's fidelity still measures
    from orchestrator.stats import noise_ceiling
    sets = [_curves(replicate=0), _curves(replicate=1, shift={"A": 1.5}),
            _curves(replicate=2, shift={"B": -1.5, "E": 3.0})]
    orders = [["E", "A", "B", "C", "D", "F"], ["E", "B", "A", "C", "D", "F"], ["B", "A", "C", "E", "D", "F"]]
    result = simulate([("full", Full())], sets)
    ceiling = result["noise_ceiling"]
    pairs = [(0, 1), (0, 2), (1, 2)]
    assert ceiling["kendall_tau"]["mean"] == pytest.approx(np.mean([_tau(orders[a], orders[b]) for a, b in pairs]))
    assert ceiling["top_k_recall"]["mean"] == pytest.approx((3 + 2 + 2) / 9)
    finals = {d: [c.points[d][100].mean(BENCH) for c in sets] for d in MEANS}
    assert ceiling["measure"] == noise_ceiling(finals)
    assert ceiling["measure"]["splits"] == 3 and ceiling["replicates"] == 3
    # the full strategy is still scored against the other replicates' mean final errors
    full_taus = [r["kendall_tau"] for r in result["strategies"][0]["replicates"]]
    others = {0: ["B", "A", "E", "C", "D", "F"]}          # means of replicates 1 and 2: B 1.25, A 1.75, E 2
    assert full_taus[0] == pytest.approx(_tau(orders[0], others[0]))
    assert result["strategies"][0]["kendall_tau"]["mean"] != pytest.approx(ceiling["kendall_tau"]["mean"])
    # two replicates: one split, replicate 0 against 1
    two = simulate([("full", Full())], sets[:2])["noise_ceiling"]
    assert two["kendall_tau"]["mean"] == pytest.approx(_tau(orders[0], orders[1])) and two["measure"]["splits"] == 1
    assert simulate([("full", Full())], sets[:1])["noise_ceiling"] is None
