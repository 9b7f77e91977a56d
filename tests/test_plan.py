"""Planning: content keys are stable and change exactly when an input that decides a result changes."""
from __future__ import annotations

import shutil
import sys
from pathlib import Path

import pytest

from orchestrator.config import ConfigError, load_config
from orchestrator.planning.plan import Planner, content_key, critical_path

sys.path.insert(0, str(Path(__file__).parent))
from orchestrator_data import tiny_experiment, write_list_dataset  # noqa: E402


@pytest.fixture()
def experiment(tmp_path):
    return tiny_experiment(tmp_path, train=("alpha", "beta", "gamma"))


def _keys(config) -> dict[str, str]:
    planner = Planner(config)
    plan, _, _ = planner.rank_plan()
    mixes, _ = planner.mix_plan(["beta", "alpha", "gamma"], 3, ranking_id=None)
    plan.extend(mixes)
    return {n.name: n.key for n in plan}


def test_rank_plan_shape_and_stable_keys(experiment):
    config = load_config(experiment)
    planner = Planner(config)
    plan, base, singles = planner.rank_plan()
    kinds = sorted(n.kind for n in plan)
    assert kinds.count("pretrain") == 1 and kinds.count("finetune") == 3 and kinds.count("evaluate") == 4 * 2
    assert all(singles[d].deps == [base.key] for d in singles)
    assert all(n.deps == [singles["alpha"].key] for n in plan if n.name.startswith("eval:ALP@"))
    assert _keys(config) == _keys(load_config(experiment))       # a second process plans the same keys
    assert content_key({"b": 1, "a": [1, 2]}) == content_key({"a": [1, 2], "b": 1})


def test_mix_k_holds_the_top_k_of_the_ranking(experiment):
    config = load_config(experiment)
    plan, mixes = Planner(config).mix_plan(["gamma", "alpha", "beta"], 3, ranking_id=5)
    assert [m.datasets for m in mixes] == [["gamma"], ["gamma", "alpha"], ["gamma", "alpha", "beta"]]
    assert [m.k for m in mixes] == [1, 2, 3] and all(m.ranking_id == 5 for m in mixes)
    assert len([n for n in plan if n.kind == "evaluate"]) == (3 + 1) * 2
    with pytest.raises(ConfigError, match="larger than the number of ranked datasets"):
        Planner(config).mix_plan(["gamma", "alpha"], 3, ranking_id=None)


def test_keys_change_exactly_with_what_decides_the_result(experiment, tmp_path):
    base = _keys(load_config(experiment))
    # one more sample in beta: beta's fine-tune and evals, and every mix holding beta, change; nothing else
    write_list_dataset(tmp_path / "data" / "beta", n=4, disparity=3, seed=1)
    changed = _keys(load_config(experiment))
    diff = {name for name in base if base[name] != changed[name]}
    assert diff == {"finetune:BET", "eval:BET@eth3d", "eval:BET@middlebury",
                    *(f"mix:{k}" for k in (1, 2, 3)), *(f"eval:MIX{k}@{b}" for k in (1, 2, 3)
                                                         for b in ("eth3d", "middlebury"))}
    base = changed
    # the protocol only changes evaluations; the schedule of fine-tunes only fine-tunes and what depends on them
    proto = _keys(load_config(experiment, ["protocol=igev"]))
    assert {n for n in base if base[n] != proto[n]} == {n for n in base if n.startswith("eval:")}
    sched = _keys(load_config(experiment, ["schedule.finetune.iters=3"]))
    moved = {n for n in base if base[n] != sched[n]}
    assert moved == {n for n in base if n.startswith(("finetune:", "eval:ALP", "eval:BET", "eval:GAM"))}
    # revision forces everything; the seed every training
    rev = _keys(load_config(experiment, ["revision=1"]))
    assert all(base[n] != rev[n] for n in base)
    seed = _keys(load_config(experiment, ["seed=1"]))
    assert all(base[n] != seed[n] for n in base)


def test_moving_identical_files_keeps_every_key(experiment, tmp_path):
    base = _keys(load_config(experiment))
    moved_root = tmp_path / "moved"
    shutil.copytree(tmp_path / "data" / "alpha", moved_root)
    assert _keys(load_config(experiment, [f"train.alpha.root={moved_root / 'list.txt'}"])) == base


def test_critical_path_orders_long_chains_first(experiment):
    plan, base, singles = Planner(load_config(experiment)).rank_plan()
    prio = critical_path(plan)
    assert prio[base.key] > max(prio[s.key] for s in singles.values()) > 0
    evals = [n for n in plan if n.kind == "evaluate"]
    assert all(prio[e.key] == e.cost for e in evals)


def test_a_replicate_differs_from_replicate_0_only_by_its_seed(experiment):
    from orchestrator.planning.plan import replicate_seed
    one = load_config(experiment)
    three = load_config(experiment, ["replicates=3"])
    assert one.replicates == 1 and three.replicates == 3
    plan1, _, singles1 = Planner(one).rank_plan()
    planner = Planner(three)
    plan3, base, singles3 = planner.rank_plan()
    # replicate 0 keeps today's keys: the whole single-replicate plan is inside the three-replicate one
    assert {n: s.key for n, s in singles3.items()} == {n: s.key for n, s in singles1.items()}
    assert set(plan1.nodes) < set(plan3.nodes)
    reps = planner.replicates(base)
    assert [r for r, _ in reps] == [1, 2]
    seeds = {0}
    for r, nodes in reps:
        for name, node in nodes.items():
            assert node.key in plan3.nodes and node.role == "replicate"
            zero = singles3[name].inputs
            assert {k for k in zero if zero[k] != node.inputs[k]} == {"seed"}
            assert node.inputs["seed"] == replicate_seed(one.seed, r) == node.spec["seed"]
            seeds.add(node.inputs["seed"])
    assert len(seeds) == 3 and replicate_seed(5, 0) == 5
    # 2 more fine-tunes per dataset, each evaluated on every benchmark
    extra = len(plan3.nodes) - len(plan1.nodes)
    assert extra == 2 * len(one.train) * (1 + len(one.benchmarks))
    with pytest.raises(ConfigError, match="replicates.*at least 1"):
        load_config(experiment, ["replicates=0"])
