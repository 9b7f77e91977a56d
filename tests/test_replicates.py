"""Seed replicates (issue 20, item 1): the ranking over each dataset's mean across its replicates, the bootstrap
that resamples replicates and images together, and the noise ceiling (the agreement of the rankings of disjoint
replicate halves), by hand-made cases and through `orchestrate rank` on a tiny experiment.

That a replicate's key differs from replicate 0's only by its seed is tests/test_plan.py
(test_a_replicate_differs_from_replicate_0_only_by_its_seed)."""
from __future__ import annotations

import json
from itertools import combinations

import numpy as np
import pytest
import yaml

from orchestrator.cli import main
from orchestrator.config import load_config
from orchestrator.planning.plan import Planner
from orchestrator.report.model import ReportData, ResultRow
from orchestrator.report.tables import single_table
from orchestrator.results.ranking import Candidate, over_replicates, rank
from orchestrator.stats import balanced_splits, bootstrap, noise_ceiling
from orchestrator.store import Store
from orchestrator_data import tiny_experiment

B = ["eth3d", "middlebury"]


# ------------------------------------------------------------------------------------------------ noise ceiling

def test_noise_ceiling_of_identical_replicates_is_one():
    means = {"a": [1.0, 1.0, 1.0, 1.0], "b": [2.5] * 4, "c": [0.7] * 4, "d": [3.1] * 4, "e": [2.0] * 4}
    nc = noise_ceiling(means)
    assert nc["kendall_tau"] == 1.0 and nc["kendall_tau_range"] == [1.0, 1.0]
    assert nc["top_k"] == 3 and nc["top_k_agreement"] == 1.0 and nc["top_k_identical"] == 1.0
    # 4 replicates: every split into two halves of two, each pair once: {01|23}, {02|13}, {03|12}
    assert (nc["replicates"], nc["half"], nc["splits"], nc["split_rule"]) == (4, 2, 3, "all")
    assert nc["datasets"] == 5 and nc["left_out"] == []


def test_noise_ceiling_by_hand():
    # two replicates: replicate 0's order a b c d, replicate 1's b a c d: one discordant pair of 6
    nc = noise_ceiling({"a": [1.0, 2.1], "b": [2.0, 1.5], "c": [3.0, 3.0], "d": [4.0, 5.0]})
    assert nc["splits"] == 1 and nc["kendall_tau"] == pytest.approx((5 - 1) / 6)
    assert nc["top_k_agreement"] == 1.0                       # the same three on top, in another order
    # the top 3 differ in one dataset: 2 of 3 in common
    nc = noise_ceiling({"a": [1.0, 1.0], "b": [2.0, 2.0], "c": [3.0, 4.5], "d": [4.0, 3.5]})
    assert nc["top_k_agreement"] == pytest.approx(2 / 3) and nc["top_k_identical"] == 0.0
    assert nc["kendall_tau"] == pytest.approx(4 / 6)
    # a dataset without every replicate is left out; fewer than two replicates: no ceiling
    assert noise_ceiling({"a": [1.0, 2.0], "b": [2.0, 1.0], "c": [1.0, None]})["left_out"] == ["c"]
    assert noise_ceiling({"a": [1.0], "b": [2.0]}) is None


def test_noise_ceiling_averages_every_balanced_split():
    rng = np.random.default_rng(4)
    means = {d: list(rng.normal(i * 0.3, 0.5, 5)) for i, d in enumerate("abcdef")}
    nc = noise_ceiling(means)
    # 5 replicates: halves of 2 (one sits out), every unordered pair of disjoint pairs: 5 * C(4, 2) / 2 = 15
    splits, rule = balanced_splits(5)
    assert len(splits) == nc["splits"] == 15 and rule == "all" and len(set(splits)) == 15
    taus = []
    for a, b in splits:
        assert len(a) == len(b) == 2 and not set(a) & set(b)
        order = [sorted(means, key=lambda d: (np.mean([means[d][r] for r in half]), d)) for half in (a, b)]
        pos = {d: i for i, d in enumerate(order[1])}
        pairs = list(combinations(order[0], 2))
        taus.append(sum(1 if pos[x] < pos[y] else -1 for x, y in pairs) / len(pairs))
    assert nc["kendall_tau"] == pytest.approx(np.mean(taus))
    # many replicates: a seeded random sample of the splits, the same each time
    many, rule = balanced_splits(12, limit=50, seed=1)
    assert rule == "random" and len(many) == 50 and many == balanced_splits(12, limit=50, seed=1)[0]


# ------------------------------------------------------------------------------------------------ ranking

def test_ranking_over_replicate_means_equals_a_hand_calculation():
    rep0 = [Candidate("x", node="x0", metrics={"eth3d": 2.0, "middlebury": 4.0}),
            Candidate("y", node="y0", metrics={"eth3d": 1.0, "middlebury": 3.0}),
            Candidate("z", node="z0", metrics={"eth3d": 5.0, "middlebury": 5.0})]
    rep1 = [Candidate("x", node="x1", metrics={"eth3d": 1.0, "middlebury": 2.0}),
            Candidate("y", node="y1", metrics={"eth3d": 3.0, "middlebury": 5.0}),
            Candidate("z", node="z1", error="fine-tune failed: out of memory")]
    entries, failures = rank(over_replicates([rep0, rep1], B), B)
    # x: eth3d (2 + 1) / 2 = 1.5, middlebury (4 + 2) / 2 = 3, mean 2.25; y: 2, 4, mean 3 (replicate 0 alone
    # would have ranked y first: 2 against 3)
    assert [(e["dataset"], e["rank"], e["mean"]) for e in entries] == [("x", 1, 2.25), ("y", 2, 3.0)]
    assert entries[0]["metrics"] == {"eth3d": 1.5, "middlebury": 3.0} and entries[0]["node"] == "x0"
    assert [(r["node"], r["mean"]) for r in entries[0]["replicates"]] == [("x0", 3.0), ("x1", 1.5)]
    assert entries[0]["spread"] == [1.5, 3.0] and entries[1]["spread"] == [2.0, 4.0]
    assert failures == [{"dataset": "z", "label": "z", "node": "z0",
                         "reason": "replicate 1: fine-tune failed: out of memory"}]
    # one replicate: the candidates as they are, no replicate fields
    alone, _ = rank(over_replicates([rep0], B), B)
    assert [e["dataset"] for e in alone] == ["y", "x", "z"] and "replicates" not in alone[0]


# ------------------------------------------------------------------------------------------------ bootstrap

def _run(name, per_image):
    return ResultRow(name, "replicate", [name], {b: float(np.mean(v)) for b, v in per_image.items()},
                     per_image=per_image)


def _with_replicates(name, runs):
    row = ResultRow(name, "single", [name], {b: float(np.mean([r.value(b) for r in runs])) for b in B},
                    replicates=runs)
    return row


def test_bootstrap_over_replicates_is_wider_than_over_images_alone():
    # exactly: two replicates without image noise (4 and 6 on every image): images alone see no noise (5, 5);
    # drawing the replicates with replacement gives 4, 5, 6 with probabilities 1/4, 1/2, 1/4
    flat = _with_replicates("d", [_run("d#0", {b: np.full(30, 4.0) for b in B}),
                                  _run("d#1", {b: np.full(30, 6.0) for b in B})])
    images = bootstrap([flat], B, n_boot=2000, over_replicates=False)
    both = bootstrap([flat], B, n_boot=2000)
    assert images.mean_interval == [(5.0, 5.0)]
    assert both.mean_interval == [(4.0, 6.0)]
    # replicates that disagree, with image noise too: the interval over both sources is the wider one
    rng = np.random.default_rng(0)
    rows = []
    for i, offsets in enumerate(([0.0, 1.5, -1.0], [0.5, -0.8, 1.2])):
        runs = [_run(f"r{i}#{r}", {b: rng.normal(5 + i + off, 1.0, 60) for b in B}) for r, off in enumerate(offsets)]
        rows.append(_with_replicates(f"r{i}", runs))
    images = bootstrap(rows, B, n_boot=1000, over_replicates=False)
    both = bootstrap(rows, B, n_boot=1000)
    for (lo_i, hi_i), (lo_b, hi_b), row in zip(images.mean_interval, both.mean_interval, rows):
        assert hi_b - lo_b > 1.5 * (hi_i - lo_i)
        assert lo_b < row.mean(B) < hi_b
    # the rank probabilities carry the training noise too: less certain than over the images alone
    assert both.rank_probability[0] < images.rank_probability[0]
    # rows without replicates: the bootstrap is the images-only one, draw for draw
    single = [_run("s", {b: rng.normal(3, 1, 40) for b in B})]
    assert bootstrap(single, B, n_boot=200).mean_interval == bootstrap(single, B, n_boot=200,
                                                                      over_replicates=False).mean_interval


def test_single_table_shows_the_replicate_spread_and_both_noise_sources():
    runs = {"a": (2.0, 3.0), "b": (4.0, 4.5)}
    rows = [ResultRow("SF", "baseline", [], {b: 9.0 for b in B})]
    for rank_, (name, values) in enumerate(runs.items(), 1):
        reps = [_run(f"{name}#{r}", {b: np.full(10, v) for b in B}) for r, v in enumerate(values)]
        row = _with_replicates(name, reps)
        row.rank = rank_
        rows.append(row)
    data = ReportData("e", "p", B, rows=rows, noise_ceiling=noise_ceiling({n: list(v) for n, v in runs.items()}))
    table = single_table(data, bootstrap([r for r in rows if r.kind == "single"], B, n_boot=200))
    assert table.columns[-1] == "Seeds min–max"
    assert [r.cells[-1].text for r in table.rows[1:]] == ["2.00–3.00", "4.00–4.50"]
    assert [r.cells[len(B) + 1].value for r in table.rows[1:]] == [2.5, 4.25]
    notes = " ".join(table.notes)
    assert "both sources of noise" in notes and "seed replicates" in notes
    assert "Noise ceiling" in notes and "Kendall's tau 1.00" in notes


# ------------------------------------------------------------------------------------------------ end to end

@pytest.mark.timeout(400)
def test_rank_with_two_replicates_ranks_their_means_and_prints_the_noise_ceiling(tmp_path, capsys):
    cfg = tiny_experiment(tmp_path, train=("alpha", "beta", "gamma"), name="seeds")
    data = yaml.safe_load(cfg.read_text())
    data["replicates"] = 2
    for b in data["benchmarks"]:
        b["metric"] = "epe"     # continuous: the replicates' errors differ
    cfg.write_text(yaml.safe_dump(data, sort_keys=False))
    capsys.readouterr()
    assert main(["--config", str(cfg), "rank", "--quiet", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    store = Store(f"sqlite:///{tmp_path / 'results' / 'experiments.db'}")
    try:
        def stored_mean(key):
            values = {e.benchmark: e.metrics["epe"] for e in store.evaluations(model_keys=[key])}
            return sum(values[b] for b in B) / len(B)

        per_dataset = {}
        for e in out["entries"]:
            reps = e["replicates"]
            assert [r["replicate"] for r in reps] == [0, 1] and reps[0]["node"] == e["node"]
            means = [stored_mean(r["node"]) for r in reps]
            assert [r["mean"] for r in reps] == pytest.approx(means)
            assert e["mean"] == pytest.approx(np.mean(means))
            per_dataset[e["dataset"]] = means
        assert len(per_dataset) == 3 and any(m[0] != m[1] for m in per_dataset.values())
        order = sorted(per_dataset, key=lambda d: (np.mean(per_dataset[d]), d))
        assert [e["dataset"] for e in out["entries"]] == order
        # the noise ceiling: replicate 0's ranking against replicate 1's
        by = [sorted(per_dataset, key=lambda d: (per_dataset[d][r], d)) for r in (0, 1)]
        pos = {d: i for i, d in enumerate(by[1])}
        pairs = list(combinations(by[0], 2))
        tau = sum(1 if pos[x] < pos[y] else -1 for x, y in pairs) / len(pairs)
        nc = out["noise_ceiling"]
        assert nc["kendall_tau"] == pytest.approx(tau) and nc["splits"] == 1 and nc["top_k"] == 3
        assert nc["top_k_agreement"] == 1.0            # three datasets: the top 3 is everyone
        # stored with the ranking, in its basis
        ranking = store.ranking(store.experiment("seeds").id, source="measured")
        assert ranking.basis["noise_ceiling"] == nc and len(ranking.basis["replicates"]["alpha"]) == 1
        assert [e["dataset"] for e in ranking.entries] == order
    finally:
        store.close()
    # the printed ranking says so; a second rank runs nothing and prints the same
    assert main(["--config", str(cfg), "rank", "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "means over 2 seed replicates per dataset" in printed
    assert f"noise ceiling (rankings of disjoint replicate halves, replicate 0 against 1): Kendall's tau " \
           f"{tau:.2f}" in printed
    # the report's single table: the means, the spread, the bootstrap over both sources
    report = tmp_path / "report"
    assert main(["--config", str(cfg), "report", "--format", "json", "--out", str(report), "--no-figures",
                 "--ci"]) == 0
    single = json.loads((report / "single.json").read_text())
    assert single["columns"][-1] == "Seeds min–max"
    mean_cells = [row["cells"][len(B) + 1]["value"] for row in single["rows"][1:]]
    assert mean_cells == pytest.approx([e["mean"] for e in out["entries"]])
    notes = " ".join(single["notes"])
    assert "both sources of noise" in notes and f"Kendall's tau {tau:.2f}" in notes
    # the mixes are trained twice too (their replicate differs only by its seed), valued by the means
    capsys.readouterr()
    assert main(["--config", str(cfg), "mix", "--up-to", "2", "--quiet", "--json"]) == 0
    mixed = json.loads(capsys.readouterr().out)
    store = Store(f"sqlite:///{tmp_path / 'results' / 'experiments.db'}")
    try:
        for row in mixed["mixes"]:
            nodes = [r["node"] for r in row["replicates"]]
            assert nodes[0] == row["node"] and len(set(nodes)) == 2
            assert all(n.state == "done" for n in store.nodes(nodes))
            assert row["mean"] == pytest.approx(np.mean([stored_mean(n) for n in nodes]))
    finally:
        store.close()
    planner = Planner(load_config(cfg))
    _, mixes = planner.mix_plan([e["dataset"] for e in out["entries"]], 2, mixed["ranking_id"])
    for mix, row in zip(mixes, mixed["mixes"]):
        (rep,) = planner.mix_replicates(mix, planner.pretrain())
        assert [mix.key, rep.key] == [r["node"] for r in row["replicates"]]
        assert {k for k in mix.inputs if mix.inputs[k] != rep.inputs[k]} == {"seed"}
    assert main(["--config", str(cfg), "report", "--format", "json", "--out", str(report), "--no-figures"]) == 0
    mix_table = json.loads((report / "mix.json").read_text())
    assert "Each mix trained 2 times" in " ".join(mix_table["notes"])


def test_a_ranking_of_another_replicate_count_does_not_count():
    from orchestrator.results.current import basis_problem
    one = {"benchmarks": {"eth3d": {"metric": "epe", "protocol": "p"}}, "finetunes": {"a": "k0", "b": "j0"}}
    two = dict(one, replicates={"a": ["k1"], "b": ["j1"]}, noise_ceiling={"kendall_tau": 1.0})
    assert basis_problem(one, one) is None and basis_problem(two, dict(two, noise_ceiling=None)) is None
    assert basis_problem(one, two) == ("it was made from 1 seed replicate per dataset, configured now: 2")
    assert basis_problem(two, one) == ("it was made from 2 seed replicates per dataset, configured now: 1")
    # another replicate key (its seed or data changed): the ranking is not the current one either
    assert basis_problem(dict(two, replicates={"a": ["k1"], "b": ["other"]}), two) is not None
