"""Ranking on a budget: intermediate evaluations, successive halving with bootstrap confidence, its fidelity.

The halving rule is checked on a hand-made store whose per-image errors make the answer plain (clearly worse,
a tie inside the interval); the end-to-end test pauses a fine-tune, stops a dataset and continues it later,
against an uninterrupted run of the same experiment in another store.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from orchestrator.results.budget import (Standing, budget_figures, budget_ranking, fidelity, halving_step, kendall_tau,
                                 keep_count, read_standing, rungs)
from orchestrator.cli import main
from orchestrator.config import load_config
from orchestrator.planning.plan import Planner
from orchestrator.planning.segments import segment_iterations, segment_key, segments_of
from orchestrator.store import DONE, Store

sys.path.insert(0, str(Path(__file__).parent))
from orchestrator_data import tiny_experiment  # noqa: E402

BENCH = (("bench1", "eth3d"), ("bench2", "middlebury"))


def test_rung_iterations_and_the_keep_count():
    assert segment_iterations([0.1, 0.25, 0.5, 1.0], 30) == [3, 8, 15]      # round(0.25·30) = 8 (banker's: 7.5→8)
    assert segment_iterations([0.01, 1.0], 30) == [1]
    assert keep_count(11, 3, 3) == 4 and keep_count(6, 3, 3) == 3 and keep_count(2, 3, 3) == 3


def test_kendall_tau_and_top_k_agree_with_a_second_method():
    from scipy.stats import kendalltau
    order, reference = list("BACEDF"), list("ABCDEF")
    expected = kendalltau([reference.index(x) for x in order], range(len(order))).statistic
    assert kendall_tau(order, reference) == pytest.approx(expected)       # (15 - 2·2) / 15
    assert kendall_tau(order, reference) == pytest.approx(11 / 15)
    f = fidelity(order, reference, 3)
    assert f["top_k_identical"] is False and f["top_k_overlap"] == 3
    assert fidelity(reference, reference, 3)["kendall_tau"] == 1.0


def test_budget_ranking_puts_stopped_datasets_below_and_counts_the_compute():
    def s(name, iteration, *values):
        return Standing(dataset=name, label=name, node=name, iteration=iteration, iters=30,
                        metrics=dict(zip(["eth3d", "middlebury"], values)))
    # E is the best at 3 iterations, but stopped: it ranks below every dataset that ran further
    standings = [s("A", 30, 2.0, 4.0), s("B", 30, 1.0, 2.0), s("C", 10, 5.0, 5.0), s("D", 10, 4.0, 4.0),
                 s("E", 3, 0.5, 0.5)]
    entries, failures = budget_ranking(standings, ["eth3d", "middlebury"])
    assert [e["dataset"] for e in entries] == ["B", "A", "D", "C", "E"] and failures == []
    assert [e["rank"] for e in entries] == [1, 2, 3, 4, 5]
    assert [e["fraction_reached"] for e in entries] == [1.0, 1.0, pytest.approx(1 / 3), pytest.approx(1 / 3), 0.1]
    figures = budget_figures("halving", {x.dataset: x.iteration for x in standings}, 30, 16)
    assert figures == {"strategy": "halving", "iterations_spent": (30 + 30 + 10 + 10 + 3) * 16,
                       "iterations_full": 5 * 30 * 16, "fraction": 83 / 150}


def test_curves_are_ordered_like_the_budget_ranking_and_tabled_point_by_point():
    from orchestrator.report.curves import Curve, curves_table, order_curves
    from orchestrator.report.model import ReportData
    b = ["eth3d", "middlebury"]
    def pts(*points):
        return [(n, {"eth3d": e, "middlebury": m}) for n, e, m in points]
    curves = [Curve("late", "single", 30, pts((3, 9.0, 9.0), (30, 4.0, 6.0))),
              Curve("MIX 1", "mix", 50, pts((5, 3.0, 3.0), (50, 1.0, 1.0)), k=1),
              Curve("stopped", "single", 30, pts((3, 0.5, 0.5))),
              Curve("best", "single", 30, pts((3, 8.0, 8.0), (30, 2.0, 2.0)))]
    data = ReportData(experiment="x", protocol="stereo-anything", benchmarks=b, curves=order_curves(curves, b))
    assert [c.name for c in data.curves] == ["best", "late", "stopped", "MIX 1"]
    table = curves_table(data)
    values = [[c.value for c in row.cells[1:]] for row in table.rows]
    assert values[:3] == [[3.0, 0.1, 8.0, 8.0, 8.0], [30.0, 1.0, 2.0, 2.0, 2.0], [3.0, 0.1, 9.0, 9.0, 9.0]]
    assert values[-1] == [50.0, 1.0, 1.0, 1.0, 1.0] and len(values) == 7
    assert [row.cells[0].text for row in table.rows] == ["best", "", "late", "", "stopped", "MIX 1", ""]


def _hand_made_store(tmp_path, errors: dict[str, dict[str, np.ndarray]]) -> Store:
    """A store holding, for each dataset, one done segment node (iteration 10) and its evaluations with the
    given per-image errors, written through the store's own claim/finish path."""
    store = Store(f"sqlite:///{tmp_path / 'hand.db'}")
    owner = "test:1:hand"
    for name, per_bench in errors.items():
        seg = f"seg-{name}"
        store.add_nodes([{"key": seg, "kind": "segment", "name": f"finetune:{name}@10", "spec": {}, "deps": []}])
        assert store.claim(seg, owner, 60)
        assert store.finish(seg, owner, DONE, result={"status": "ok", "outputs": {"checkpoint": "x", "iters": 10}})
        for bench, values in per_bench.items():
            key = f"ev-{name}-{bench}"
            store.add_nodes([{"key": key, "kind": "evaluate", "name": key, "spec": {}, "deps": [seg]}])
            assert store.claim(key, owner, 60)
            images = [{"name": f"im{i:02d}", "epe": float(v)} for i, v in enumerate(values)]
            evaluation = {"model_key": seg, "benchmark": bench, "dataset": bench, "protocol": "stereo-anything",
                          "metric": "epe", "value": float(np.mean(values)), "mean": {"epe": float(np.mean(values))},
                          "images": images}
            assert store.finish(key, owner, DONE, result={"status": "ok"}, evaluation=evaluation)
    return store


def test_halving_rule_on_a_hand_made_store_stops_exactly_the_confidently_worse(tmp_path):
    rng = np.random.default_rng(3)
    difficulty = {b: rng.uniform(1, 3, 20) for b in ("eth3d", "middlebury")}
    wiggle = np.tile([1.0, -1.0], 10)
    errors = {
        "A": {b: d + 0.0 for b, d in difficulty.items()},
        "B": {b: d + 1.0 for b, d in difficulty.items()},            # the K-th best (K = 2)
        "C": {b: d + 1.05 + wiggle for b, d in difficulty.items()},  # 0.05 worse on average, ±1 per image: a tie
        "D": {b: d + 3.0 + 0.5 * wiggle for b, d in difficulty.items()},  # worse on every image: stopped
        "E": {b: d + 6.0 for b, d in difficulty.items()},            # far behind: stopped
    }
    store = _hand_made_store(tmp_path, errors)
    # the hand-made evaluations hold EPE only: the configuration names it as the headline metric
    cfg = load_config(tiny_experiment(tmp_path, train=tuple("abcde"), benchmarks=BENCH),
                      [f"benchmarks.{name}.metric=epe" for name, _ in BENCH])
    datasets = {ds.name.upper(): ds for ds in cfg.train}
    standings = [read_standing(store, cfg, datasets[n], f"seg-{n}", 10, 30) for n in errors]
    assert all(s.error is None for s in standings)
    c = next(s for s in standings if s.dataset == "c")
    assert c.metrics["eth3d"] == pytest.approx(np.mean(errors["C"]["eth3d"]))
    assert np.allclose(c.per_image["middlebury"], errors["C"]["middlebury"])   # aligned by image name
    # K = max(keep 2, ceil(5 / eta 3) = 2) = 2: B is the K-th best; C's interval around B's holds 0, D's and E's not
    assert halving_step(standings, ["eth3d", "middlebury"], keep=2, eta=3) == ["d", "e"]
    # with a larger keep nothing below the 4th is examined but E, which is far behind
    assert halving_step(standings, ["eth3d", "middlebury"], keep=4, eta=3) == ["e"]
    assert halving_step(standings, ["eth3d", "middlebury"], keep=5, eta=3) == []
    # without per-image metrics nothing can be shown worse: everybody is kept
    bare = [Standing(s.dataset, s.label, s.node, s.iteration, s.iters, metrics=s.metrics) for s in standings]
    assert halving_step(bare, ["eth3d", "middlebury"], keep=2, eta=3) == []


def test_default_rungs_follow_eta_unless_evaluation_at_is_configured(tmp_path):
    cfg = load_config(tiny_experiment(tmp_path, benchmarks=BENCH))
    assert rungs(cfg, 3) == pytest.approx([1 / 9, 1 / 3])
    cfg = load_config(tiny_experiment(tmp_path, benchmarks=BENCH, name="at",
                                      extra={"evaluation": {"at": [1.0, 0.5, 0.25]}}))
    assert cfg.evaluation.at == (0.25, 0.5, 1.0) and rungs(cfg, 3) == [0.25, 0.5]


def _run_json(argv, capsys) -> dict:
    capsys.readouterr()
    code = main(argv)
    out = capsys.readouterr().out
    assert code == 0, out
    return json.loads(out)


def _final_state(run_dir: Path) -> dict:
    return torch.load(run_dir / "final.pt", weights_only=True)["model_state"]


@pytest.mark.slow
def test_halving_pauses_stops_and_a_full_run_continues_to_the_uninterrupted_weights(tmp_path, capsys):
    from stereo.datasets import build_dataset
    from stereo.evaluate import evaluate
    from stereo.models import load_model

    import yaml
    plain = tiny_experiment(tmp_path, iters=4, benchmarks=BENCH, name="plain")
    at = tiny_experiment(tmp_path, iters=4, benchmarks=BENCH, name="paused",
                         extra={"evaluation": {"at": [0.5, 1.0]}})
    for path in (plain, at):  # the end-point error as the headline metric: it moves with every iteration
        data = yaml.safe_load(path.read_text())
        for b in data["benchmarks"]:
            b["metric"] = "epe"
        path.write_text(yaml.safe_dump(data, sort_keys=False))
    r1, r2 = tmp_path / "r-full", tmp_path / "r-halving"
    full = _run_json(["--config", str(plain), "--results", str(r1), "rank", "--quiet", "--json"], capsys)
    assert full["budget"] == {"strategy": "full", "iterations_spent": 8, "iterations_full": 8, "fraction": 1.0}
    halved = _run_json(["--config", str(at), "--results", str(r2), "rank", "--budget", "halving", "--keep", "1",
                        "--eta", "100", "--quiet", "--json"], capsys)

    # the keys do not depend on evaluations at fractions: both plans name the same fine-tunes
    cfg = load_config(at, overrides=())
    planner = Planner(cfg)
    plan, _, singles = planner.rank_plan()
    assert {n: s.key for n, s in singles.items()} == \
        {n: s.key for n, s in Planner(load_config(plain)).rank_plan()[2].items()}
    assert [e["node"] for e in full["entries"]] == [singles[e["dataset"]].key for e in full["entries"]]

    # one rung at iteration 2; the dataset worse on every benchmark image than the best was stopped there
    (step,) = halved["rungs"]
    assert step["iteration"] == 2 and step["k"] == 1
    stopped = step["stopped"]
    assert len(stopped) == 1, halved
    kept = [n for n in singles if n not in stopped]
    assert [e["dataset"] for e in halved["entries"]] == kept + stopped
    assert [e["fraction_reached"] for e in halved["entries"]] == [1.0, 0.5]
    assert halved["budget"] == {"strategy": "halving", "iterations_spent": 4 + 2, "iterations_full": 8,
                                "fraction": 0.75}
    assert halved["fidelity"] is None            # the stopped dataset's full run is not in this store

    # an intermediate evaluation equals an evaluation of the same checkpoint run by hand
    store = Store(f"sqlite:///{r2 / 'experiments.db'}")
    seg = segment_key(singles[stopped[0]].key, 2)
    assert [s.key for s in segments_of(plan, singles[stopped[0]].key)] == [seg]
    checkpoint = r2 / "runs" / seg / "iter_2.pt"
    for ev in store.evaluations(model_keys=[seg]):
        b = cfg.benchmark(ev.benchmark)
        by_hand = evaluate(load_model(checkpoint), build_dataset(b.format, b.root, name=b.name, **b.options),
                           ev.benchmark, protocol=cfg.protocol)
        assert ev.metric == "epe" and ev.value == pytest.approx(by_hand.to_dict()["mean"]["epe"], rel=1e-6)
    assert len(store.evaluations(model_keys=[seg])) == 2
    assert not (r2 / "runs" / singles[stopped[0]].key / "final.pt").exists()

    # continuing later: the paused run trains only its remaining iterations, to the uninterrupted weights
    again = _run_json(["--config", str(at), "--results", str(r2), "rank", "--quiet", "--json"], capsys)
    assert [e["dataset"] for e in again["entries"]] == [e["dataset"] for e in full["entries"]]
    continued = r2 / "runs" / singles[stopped[0]].key
    log = [json.loads(line) for line in (continued / "log.jsonl").read_text().splitlines()]
    assert [r["iter"] for r in log] == [3, 4]
    for name, node in singles.items():
        a, b = _final_state(r1 / "runs" / node.key), _final_state(r2 / "runs" / node.key)
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), name
    # now the full ranking is in the store: the halving ranking is measured against it
    measured = _run_json(["--config", str(at), "--results", str(r2), "rank", "--budget", "halving", "--keep", "1",
                          "--eta", "100", "--quiet", "--json"], capsys)
    assert measured["fidelity"]["full_order"] == [e["dataset"] for e in full["entries"]]
    assert measured["fidelity"]["kendall_tau"] == (1.0 if kept[0] == full["entries"][0]["dataset"] else -1.0)
    assert measured["budget"]["iterations_spent"] == 6

    # the report: the learning-curve table holds the stored values, the budget table the measured figures
    out = tmp_path / "report"
    assert main(["--config", str(at), "--results", str(r2), "report", "--format", "json", "--out", str(out)]) == 0
    table = json.loads((out / "learning_curves.json").read_text())
    assert table["columns"] == ["Run", "Iteration", "Fraction", "E3D", "Midd", "Mean"]
    stored = {}
    for name, node in singles.items():
        for key, n in ((segment_key(node.key, 2), 2), (node.key, 4)):
            stored[(name, n)] = {e.benchmark: e.value for e in store.evaluations(model_keys=[key])}
    got, run = {}, None
    for row in table["rows"]:
        cells = [c["value"] for c in row["cells"]]
        run = row["cells"][0]["text"] or run
        got[(run, int(cells[1]))] = {"eth3d": cells[3], "middlebury": cells[4]}
        assert cells[2] == int(cells[1]) / 4 and cells[5] == pytest.approx((cells[3] + cells[4]) / 2)
    assert got == stored
    assert [row["cells"][0]["text"] for row in table["rows"] if row["cells"][0]["text"]] == \
        [e["dataset"] for e in full["entries"]]                            # the legend's order: the final ranking
    assert (out / "figures" / "learning_curves.png").is_file()
    budget = json.loads((out / "budget.json").read_text())
    cells = [c.get("value") for c in budget["rows"][0]["cells"]]
    assert cells[1:5] == [6, 8, 75.0, measured["fidelity"]["kendall_tau"]]

    # a halving ranking is a ranking of the current fine-tunes: `mix --no-run` builds on it as it stands
    mixed = _run_json(["--config", str(at), "--results", str(r2), "mix", "--up-to", "1", "--no-run", "--quiet",
                       "--json"], capsys)
    assert [m["datasets"] for m in mixed["mixes"]] == [[measured["entries"][0]["dataset"]]]


def test_a_full_run_replans_each_fine_tunes_own_pauses_and_no_others(tmp_path):
    from orchestrator.planning.plan import plan_rank
    cfg = load_config(tiny_experiment(tmp_path, iters=4, benchmarks=BENCH, extra={"evaluation": {"at": [0.5]}}))
    _, plan, _, singles = plan_rank(cfg)
    alpha, beta = singles["alpha"], singles["beta"]
    assert [s.spec["stop_at"] for s in segments_of(plan, alpha.key)] == [2]
    _, plan, _, singles = plan_rank(cfg, paused={alpha.key: [0.25]})   # alpha was paused at iteration 1 once
    assert [s.spec["stop_at"] for s in segments_of(plan, alpha.key)] == [1, 2]
    assert [s.spec["stop_at"] for s in segments_of(plan, beta.key)] == [2]
    first, second = segments_of(plan, alpha.key)
    assert second.spec["resume"] == first.key and singles["alpha"].spec["resume"] == second.key
    assert {s.key for s in segments_of(plan, alpha.key)} == {segment_key(alpha.key, 1), segment_key(alpha.key, 2)}
    assert singles["alpha"].key == alpha.key                             # pauses never change a key



@pytest.mark.slow
def test_a_budgeted_ranking_never_passes_for_the_full_one(tmp_path, capsys):
    """After a full `rank`, `rank --budget halving` stores its ranking with its strategy and the fraction each
    dataset reached; mix, export and report keep using the full ranking (and say so); `mix --ranking budget`
    uses the budgeted one; with only a budgeted ranking stored, it is the one used (named as such)."""
    import yaml
    cfg = tiny_experiment(tmp_path, iters=4, benchmarks=BENCH, extra={"evaluation": {"at": [0.5, 1.0]}})
    data = yaml.safe_load(cfg.read_text())
    for b in data["benchmarks"]:
        b["metric"] = "epe"
    cfg.write_text(yaml.safe_dump(data, sort_keys=False))
    base = ["--config", str(cfg)]
    full = _run_json([*base, "rank", "--quiet", "--json"], capsys)
    halved = _run_json([*base, "rank", "--budget", "halving", "--keep", "1", "--eta", "100", "--quiet", "--json"],
                       capsys)
    assert full["basis"]["strategy"] == "full" and set(full["basis"]["fractions"].values()) == {1.0}
    assert halved["basis"]["strategy"] == "halving" and sorted(halved["basis"]["fractions"].values()) == [0.5, 1.0]
    assert halved["ranking_id"] != full["ranking_id"]
    # the full ranking again: the same entries and basis, so no second copy of it is stored
    again = _run_json([*base, "rank", "--quiet", "--json"], capsys)
    assert again["ranking_id"] == full["ranking_id"] and again["entries"] == full["entries"]
    store = Store(f"sqlite:///{tmp_path / 'results' / 'experiments.db'}")
    try:
        exp = store.experiment(load_config(cfg).name).id
        assert [r.id for r in store.rankings(exp)] == [halved["ranking_id"], full["ranking_id"]]
    finally:
        store.close()
    mixed = _run_json([*base, "mix", "--up-to", "1", "--no-run", "--quiet", "--json"], capsys)
    assert (mixed["ranking_id"], mixed["ranking_strategy"]) == (full["ranking_id"], "full")
    assert main([*base, "export", "--format", "json"]) == 0
    exported = json.loads(capsys.readouterr().out)
    assert exported["ranking"]["id"] == full["ranking_id"] and exported["ranking"]["strategy"] == "full"
    ranks = {r["node"]: r["rank"] for r in exported["rows"] if r["kind"] == "single"}
    assert ranks == {e["node"]: e["rank"] for e in full["entries"]}       # every single run has its full rank
    out = tmp_path / "report"
    assert main([*base, "report", "--format", "markdown", "--out", str(out)]) == 0
    text = (out / "report.md").read_text()
    assert f"#{full['ranking_id']} (measured, full ranking" in text
    budget = _run_json([*base, "mix", "--up-to", "1", "--no-run", "--ranking", "budget", "--quiet", "--json"], capsys)
    assert (budget["ranking_id"], budget["ranking_strategy"]) == (halved["ranking_id"], "halving")
    # another store holding only a budgeted ranking: it is used where no full one exists, and named
    other = ["--config", str(cfg), "--results", str(tmp_path / "only-budget")]
    alone = _run_json([*other, "rank", "--budget", "halving", "--keep", "1", "--eta", "100", "--quiet", "--json"],
                      capsys)
    assert main([*other, "mix", "--up-to", "1", "--no-run", "--ranking", "full", "--quiet"]) == 2
    assert "no full ranking of the current fine-tunes is stored" in capsys.readouterr().err
    used = _run_json([*other, "mix", "--up-to", "1", "--no-run", "--quiet", "--json"], capsys)
    assert (used["ranking_id"], used["ranking_strategy"]) == (alone["ranking_id"], "halving")


def test_a_live_budgeted_run_starts_one_executor_for_all_its_observations(tmp_path, monkeypatch, capsys):
    # each observation (a rung, the final stretch) is one `execute`; they share one executor, so the local fork
    # server warms up once per ranking instead of once per rung, and it is closed when the walk ends
    from orchestrator.results import budget
    from orchestrator.running import scheduler
    made, real = [], budget.create_executor

    def counting(config, **kwargs):
        made.append(real(config, **kwargs))
        return made[-1]

    def refused(config, **kwargs):
        raise AssertionError("an observation created an executor of its own")

    monkeypatch.setattr(budget, "create_executor", counting)
    monkeypatch.setattr(scheduler, "create_executor", refused)
    at = tiny_experiment(tmp_path, iters=4, benchmarks=BENCH, extra={"evaluation": {"at": [0.5, 1.0]}})
    out = _run_json(["--config", str(at), "--results", str(tmp_path / "r"), "rank", "--budget", "halving",
                     "--keep", "1", "--eta", "100", "--quiet", "--json"], capsys)
    assert [s["iteration"] for s in out["rungs"]] == [2]     # two observations: the rung, then the rest
    assert len(made) == 1
    assert made[0]._fork is None and all(j.done() for j in made[0]._jobs.values())   # closed at the end


def _epe_means(store, node_key: str, benchmarks) -> dict[str, float]:
    """{benchmark: stored end-point error} of a trained node's evaluations, straight from the store."""
    return {e.benchmark: e.metrics["epe"] for e in store.evaluations(model_keys=[node_key]) if e.benchmark in benchmarks}


@pytest.mark.slow
def test_a_budgeted_run_with_seed_replicates_decides_on_their_means_and_its_replay_agrees(tmp_path, capsys):
    """With `replicates: 2`, `rank --budget` trains both replicates of every alive dataset to the rung and decides
    on the mean over them (checked by hand from the stored evaluations), counts both replicates' compute, records
    the replicate keys in the basis; after the full ranking `budget simulate` replays the same decisions on the
    replicate means, for the plain and the confidence rule."""
    import yaml
    from orchestrator.results.current import replicate_keys
    cfg = tiny_experiment(tmp_path, iters=4, train=("alpha", "beta", "gamma"), benchmarks=BENCH,
                          extra={"evaluation": {"at": [0.5, 1.0]}, "replicates": 2})
    data = yaml.safe_load(cfg.read_text())
    for b in data["benchmarks"]:     # the end-point error moves with every iteration (no ties)
        b["metric"] = "epe"
    cfg.write_text(yaml.safe_dump(data, sort_keys=False))
    bench = [bid for _, bid in BENCH]
    spec = "halving:confidence=no,keep=1,eta=100"
    base = ["--config", str(cfg)]
    capsys.readouterr()
    assert main([*base, "rank", "--budget", spec, "--quiet", "--json"]) == 0
    captured = capsys.readouterr()
    live = json.loads(captured.out)
    assert "replicate 0 only" not in captured.err
    planner = Planner(load_config(cfg))
    pre = planner.pretrain()
    runs = {ds.name: [planner.finetune(ds, pre, replicate=r) for r in (0, 1)] for ds in planner.config.train}
    store = Store(f"sqlite:///{tmp_path / 'results' / 'experiments.db'}")
    try:
        def hand_mean(name: str, n: int) -> float:
            per = [_epe_means(store, node.key if n == 4 else segment_key(node.key, n), bench) for node in runs[name]]
            assert all(sorted(p) == sorted(bench) for p in per)        # both replicates evaluated there
            return float(np.mean([np.mean([p[b] for p in per]) for b in bench]))

        at_rung = {name: hand_mean(name, 2) for name in runs}
        order = sorted(at_rung, key=lambda d: (at_rung[d], d))
        (step,) = live["rungs"]
        assert step["iteration"] == 2 and sorted(step["stopped"]) == sorted(order[1:])    # K = 1 goes on
        winner = order[0]
        assert [e["dataset"] for e in live["entries"]] == order
        assert live["entries"][0]["mean"] == pytest.approx(hand_mean(winner, 4))
        for e in live["entries"][1:]:
            assert e["mean"] == pytest.approx(at_rung[e["dataset"]]) and e["fraction_reached"] == 0.5
            assert [r["replicate"] for r in e["replicates"]] == [0, 1]
        states = store.states([node.key for nodes in runs.values() for node in nodes])
        assert all(states.get(runs[winner][r].key) == DONE for r in (0, 1))         # both to the end
        assert all(states.get(runs[d][1].key) != DONE for d in order[1:])           # the stopped: not
        assert live["budget"] == {"strategy": "halving", "replicates": 2, "iterations_spent": (4 + 2 + 2) * 2,
                                  "iterations_full": 3 * 4 * 2, "fraction": 8 / 12}
        assert live["basis"]["replicates"] == replicate_keys(planner.replicates(pre))
        assert live["basis"]["replicates"] == {d: [runs[d][1].key] for d in runs}
    finally:
        store.close()
    # the full ranking, then the replay on the replicate means decides as the live run did
    assert main([*base, "rank", "--quiet", "--json"]) == 0
    for budget in ([spec], ["halving", "--keep", "1", "--eta", "100"]):
        capsys.readouterr()
        if budget[0] != spec:                  # the confidence rule, live on the now complete store
            assert main([*base, "rank", "--budget", *budget, "--quiet", "--json"]) == 0
            live = json.loads(capsys.readouterr().out)
        replayed = spec if budget[0] == spec else "halving:keep=1,eta=100"
        assert main([*base, "budget", "simulate", "--strategy", replayed, "--json"]) == 0
        (s,) = json.loads(capsys.readouterr().out)["strategies"]
        over = s["over_replicates"]
        assert over["ranking"] == [e["dataset"] for e in live["entries"]]
        assert [(r["iteration"], r["k"], r["stopped"]) for r in over["rungs"]] == \
            [(r["iteration"], r["k"], r["stopped"]) for r in live["rungs"]]
        assert dict(over["budget"], strategy="halving") == live["budget"]
