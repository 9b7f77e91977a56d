"""The paper's recipe in the configuration and the plan (clipping per node kind, render pass, FlyingThings3D
TRAIN), and several models in one experiment (keys per model, the single-model spelling unchanged)."""
from __future__ import annotations

import shutil
import sys
from pathlib import Path

import pytest
import yaml

from orchestrator.config import ConfigError, load_config
from orchestrator.planning.plan import Planner, model_planners
from stereo.datasets import build_dataset
from stereo.errors import DatasetError
from stereo.train import TrainConfig

sys.path.insert(0, str(Path(__file__).parent))
from native_writers import write_sceneflow  # noqa: E402
from orchestrator_data import tiny_experiment  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
TINY = {"name": "tiny", "target": "train_toys:tiny_stereo", "args": {"max_disp": 16}, "label": "TINY"}


def _plan_keys(config) -> dict[str, str]:
    out = {}
    for planner in model_planners(config):
        plan, _, _ = planner.rank_plan()
        plan.extend(planner.mix_plan(["beta", "alpha"], 2, ranking_id=None)[0])
        out.update({n.name: n.key for n in plan})
    return out


def _rewrite(path: Path, change) -> Path:
    data = yaml.safe_load(path.read_text())
    change(data)
    out = path.with_name(path.stem + "-changed.yaml")
    out.write_text(yaml.safe_dump(data, sort_keys=False))
    return out


# ------------------------------------------------------------------------------------------------ the recipe

def test_paper_configuration_trains_final_pass_and_flyingthings_train_only():
    config = load_config(REPO / "experiments.yaml")
    sf = config.pretrain.dataset
    assert sf.options["pass_"] == "final" and sf.options["params"] == {"things_split": "TRAIN"}
    assert config.dataset("Sintel").options["pass_"] == "final"
    # clipping per schedule: by value 0.1 for SceneFlow and mixes, by norm 1.0 for single-dataset fine-tunes
    specs = {k: config.schedule(k).to_spec() for k in ("pretrain", "finetune", "mix")}
    trainers = {k: TrainConfig(**spec) for k, spec in specs.items()}
    assert [(t.clip_mode, t.clip_value) for t in (trainers["pretrain"], trainers["mix"])] == [("value", 0.1)] * 2
    assert (trainers["finetune"].clip_mode, trainers["finetune"].max_norm) == ("norm", 1.0)
    assert "clip_mode" not in specs["pretrain"] and "clip_mode" not in specs["mix"]  # trainer default: old keys
    assert (trainers["pretrain"].lr, trainers["finetune"].lr) == (1e-3, 5e-4)


def test_paper_configuration_ranks_with_nmrf_and_its_ablation_example_is_valid(tmp_path):
    from orchestrator.planning.plan import check_runnable

    text = (REPO / "experiments.yaml").read_text()
    config = load_config(REPO / "experiments.yaml")
    assert config.model.name == "nmrf-swint" and not config.multi_model
    check_runnable(config)                                     # a registered model, known training options
    # the commented model-ablation block, uncommented, is a valid configuration of four models
    lines = text.splitlines()
    start = lines.index("# models:")
    block = [lines[start][2:]] + [line[2:] for line in lines[start + 1:] if line.startswith("#   - ")]
    data = yaml.safe_load(text)
    del data["model"]
    data.update(yaml.safe_load("\n".join(block)))
    (tmp_path / "ablation.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    ablation = load_config(tmp_path / "ablation.yaml")
    check_runnable(ablation)
    assert [m.display for m in ablation.models] == ["NMRF-SwinT", "LightStereo-S", "LightStereo-M", "LightStereo-L"]
    assert ablation.model.name == "nmrf-swint" and ablation.models[3].pretrain_checkpoint.name.endswith(".ckpt")


def test_things_split_keeps_flyingthings3d_train(tmp_path):
    write_sceneflow(tmp_path)
    things = tmp_path / "FlyingThings3D"
    for part in ("frames_cleanpass", "frames_finalpass", "disparity"):
        shutil.copytree(things / part / "TRAIN", things / part / "TEST")
    every = [f.name for f in build_dataset("sceneflow", tmp_path, pass_="final").files]
    assert sorted(every) == ["FlyingThings3D/TEST/A/0000/0006", "FlyingThings3D/TRAIN/A/0000/0006",
                             "Monkaa/a_rain_of_stones_x2/0006"]
    train = build_dataset("sceneflow", tmp_path, pass_="final", params={"things_split": "TRAIN"})
    assert sorted(f.name for f in train.files) == ["FlyingThings3D/TRAIN/A/0000/0006", "Monkaa/a_rain_of_stones_x2/0006"]
    with pytest.raises(DatasetError, match="things_split must be one of TRAIN, TEST, got 'train'"):
        build_dataset("sceneflow", tmp_path, params={"things_split": "train"})


def test_clipping_is_configurable_per_schedule_and_in_the_keys(tmp_path):
    path = tiny_experiment(tmp_path)
    base = load_config(path)
    assert base.schedule("finetune").clip == ("norm", 1.0) and base.schedule("mix").clip == ("value", 0.1)
    keys = _plan_keys(base)
    same = load_config(path, ["schedule.mix.clip={mode: value, max: 0.1}"])   # the default spelled out
    assert _plan_keys(same) == keys
    changed = load_config(path, ["schedule.mix.clip={mode: norm, max: 2.0}"])
    spec = changed.schedule("mix").to_spec()
    assert (spec["clip_mode"], spec["max_norm"]) == ("norm", 2.0)
    moved = {n for n, k in _plan_keys(changed).items() if keys[n] != k}
    assert moved == {n for n in keys if n.startswith(("mix:", "eval:MIX"))}
    off = load_config(path, ["schedule.finetune.clip={mode: none}"]).schedule("finetune").to_spec()
    assert off["clip_mode"] == "none" and TrainConfig(**off).clip_mode == "none"
    by_args = load_config(path, ["schedule.finetune.args={clip_mode: value, clip_value: 0.5}"])
    assert by_args.schedule("finetune").clip is None                          # args decide, no default added
    assert TrainConfig(**by_args.schedule("finetune").to_spec()).clip_value == 0.5
    with pytest.raises(ConfigError, match=r"schedule\.finetune\.clip\.mode.*expected one of value, norm, none"):
        load_config(path, ["schedule.finetune.clip={mode: elementwise}"])
    with pytest.raises(ConfigError, match="not both"):
        load_config(path, ["schedule.finetune.clip={mode: norm}", "schedule.finetune.args={max_norm: 2}"])


# ------------------------------------------------------------------------------------------------ several models

def test_single_model_spelled_as_a_list_keeps_every_key_name_and_label(tmp_path):
    path = tiny_experiment(tmp_path)
    single = load_config(path)
    listed = load_config(_rewrite(path, lambda d: d.update(models=[d.pop("model")])))
    assert not listed.multi_model and listed.models == (listed.model,)
    a, b = Planner(single).rank_plan()[0], Planner(listed).rank_plan()[0]
    assert [(n.key, n.name, n.label) for n in a] == [(n.key, n.name, n.label) for n in b]
    # a label is a display name, not part of what decides a result
    labelled = load_config(_rewrite(path, lambda d: d["model"].update(label="Mine")))
    assert [n.key for n in Planner(labelled).rank_plan()[0]] == [n.key for n in a]


def test_two_models_get_their_own_nodes_rows_and_baselines(tmp_path):
    path = tiny_experiment(tmp_path)
    single = load_config(path)
    two = load_config(_rewrite(path, lambda d: d.update(models=[dict(d.pop("model"), label="A"), TINY])))
    assert two.multi_model and [m.display for m in two.models] == ["A", "TINY"]
    first, second = model_planners(two)
    plan_a, base_a, singles_a = first.rank_plan()
    # the first model plans exactly the single-model keys; names and labels carry the model
    assert {n.key for n in plan_a} == {n.key for n in Planner(single).rank_plan()[0]}
    assert base_a.name == "pretrain:SF[A]" and base_a.label == "SF [A]"
    assert singles_a["alpha"].name == "finetune:ALP[A]" and singles_a["alpha"].label == "alpha [A]"
    _, base_b = second.baseline_plan()
    assert base_b.key != base_a.key and base_b.spec["model"]["target"] == "train_toys:tiny_stereo"
    plan_b, mixes_b = second.mix_plan(["beta", "alpha"], 2, ranking_id=None)
    _, mixes_a = first.mix_plan(["beta", "alpha"], 2, ranking_id=None)
    assert [m.datasets for m in mixes_a] == [m.datasets for m in mixes_b] == [["beta"], ["beta", "alpha"]]
    assert not {m.key for m in mixes_a} & {m.key for m in mixes_b}
    assert [m.label for m in mixes_b] == ["MIX 1 [TINY]", "MIX 2 [TINY]"]
    evals = sorted(n.name for n in plan_b if n.kind == "evaluate" and n.deps == [mixes_b[0].key])
    assert evals == ["eval:MIX1[TINY]@eth3d", "eval:MIX1[TINY]@middlebury"]
    assert all(n.spec["model_label"] == "TINY" for n in plan_b if n.kind != "synth")


@pytest.mark.parametrize("change,message", [
    (lambda d: d.update(models=[dict(d["model"], label="A"), dict(d.pop("model"), label="B")]),
     r"models\[1\] is the same model as models\[0\]"),
    (lambda d: d.update(models=[dict(d.pop("model"), label="X"), dict(TINY, label="x")]), "label 'x' used twice"),
    (lambda d: (d.pop("model"), d.update(models=[])), "no models"),
    (lambda d: d.update(models=[TINY]), "exactly one of model: .* or models:"),
    (lambda d: d.update(models=[d.pop("model"), dict(TINY, pretrain={"path": "x"})]), "unknown key 'path'"),
])
def test_bad_model_lists_are_refused_with_the_key(tmp_path, change, message):
    with pytest.raises(ConfigError, match=message):
        load_config(_rewrite(tiny_experiment(tmp_path), change))


def test_an_unknown_model_in_the_list_exits_2_naming_its_entry(tmp_path, capsys):
    from orchestrator.cli import main

    path = tiny_experiment(tmp_path)
    cfg = _rewrite(path, lambda d: d.update(models=[d.pop("model"), {"name": "no-such-net", "label": "X"}]))
    assert main(["--config", str(cfg), "rank", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "models[1].name" in err and "unknown model 'no-such-net'" in err
    assert not (tmp_path / "results" / "runs").exists()


def test_several_models_need_their_own_pretrain_checkpoints(tmp_path):
    path = tiny_experiment(tmp_path)
    ckpt = tmp_path / "sf.pt"
    ckpt.write_bytes(b"a checkpoint")

    def shared(d):
        d["pretrain"] = {"label": "SF", "checkpoint": str(ckpt)}
        d["models"] = [dict(d.pop("model"), label="A"), TINY]
    with pytest.raises(ConfigError, match=r"models\[0\].*give each its own models\[0\]\.pretrain\.checkpoint"):
        load_config(_rewrite(path, shared))
    other = tmp_path / "tiny-sf.pt"
    from stereo.models import create_model, save_checkpoint
    save_checkpoint(other, create_model(TINY["target"], **TINY["args"]))   # read at plan time: real weights

    def own(d):
        d["models"] = [dict(d.pop("model"), label="A"), dict(TINY, pretrain={"checkpoint": str(other)})]
    config = load_config(_rewrite(path, own))
    first, second = model_planners(config)
    assert first.pretrain().kind == "pretrain" and first.pretrain().spec.get("checkpoint") is None  # trains on SF
    assert second.pretrain().spec["checkpoint"] == str(other) and second.pretrain().deps == []
    other.unlink()
    with pytest.raises(ConfigError, match=r"models\[1\]\.pretrain\.checkpoint .* does not exist"):
        second.pretrain()


@pytest.mark.slow
def test_model_ablation_runs_as_one_experiment_and_fills_the_strategy_table(tmp_path, capsys, monkeypatch):
    """Two models, SF-only vs MIX: `mix` ranks with the first model, trains MIX 1 for both, and the report's
    strategy table shows each model's stored baseline, its mix and the difference."""
    import json

    from orchestrator.cli import main
    from orchestrator.report import load_report_data
    from orchestrator.report.tables import strategy_table
    from orchestrator.store import Store

    monkeypatch.setenv("PYTHONPATH", str(Path(__file__).parent))   # the jobs import train_toys
    path = tiny_experiment(tmp_path)
    cfg = _rewrite(path, lambda d: d.update(models=[dict(d.pop("model"), label="A"), TINY]))
    assert main(["--config", str(cfg), "mix", "--up-to", "1", "--quiet", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["ranking_model"] == "A" and [b["model"] for b in out["baselines"]] == ["A", "TINY"]
    assert [(m["model"], m["k"]) for m in out["mixes"]] == [("A", 1), ("TINY", 1)]
    assert out["mixes"][0]["datasets"] == out["mixes"][1]["datasets"] == [out["ranking"][0]["dataset"]]
    assert out["mixes"][0]["node"] != out["mixes"][1]["node"]

    store = Store(f"sqlite:///{(tmp_path / 'results' / 'experiments.db').resolve()}")
    try:
        stored = {n: {e.benchmark: e.value for e in store.evaluations(model_keys=[n])}
                  for n in [b["node"] for b in out["baselines"]] + [m["node"] for m in out["mixes"]]}
        data = load_report_data(store, predictions=False)
    finally:
        store.close()
    bench = ["eth3d", "middlebury"]
    assert all(set(v) == set(bench) for v in stored.values())
    table = strategy_table(data)
    body = [r for r in table.rows if r.kind != "heading"]
    assert [r.kind for r in body] == ["data", "data", "delta"] * 2
    for i, model in enumerate(["A", "TINY"]):
        base_row, mix_row, delta_row = body[3 * i:3 * i + 3]
        base, mixed = stored[out["baselines"][i]["node"]], stored[out["mixes"][i]["node"]]
        assert base_row.cells[0].text == mix_row.cells[0].text == model
        assert [c.value for c in base_row.cells[1:]] == pytest.approx([*(base[b] for b in bench),
                                                                       sum(base.values()) / 2])
        assert [c.value for c in mix_row.cells[1:]] == pytest.approx([*(mixed[b] for b in bench),
                                                                      sum(mixed.values()) / 2])
        assert [c.delta for c in delta_row.cells[1:3]] == pytest.approx([mixed[b] - base[b] for b in bench])
    # the command-line report holds the strategy table and the per-model mix rows; status lists every node
    assert main(["--config", str(cfg), "report", "--format", "markdown", "--no-figures", "--out",
                 str(tmp_path / "report")]) == 0
    markdown = (tmp_path / "report" / "report.md").read_text()
    assert "Effect of the training strategy per model" in markdown
    assert "MIX 1 (A)" in markdown and "MIX 1 (TINY)" in markdown
    capsys.readouterr()
    assert main(["--config", str(cfg), "status"]) == 0
    assert "pretrain:SF[TINY]" in capsys.readouterr().out
    assert main(["--config", str(cfg), "rank", "--quiet"]) == 0           # all stored: prints the table only
    printed = capsys.readouterr().out
    assert "SF A" in printed and "SF TINY" in printed and "ranked with A" in printed
    # a second run trains nothing and plans the same nodes
    assert main(["--config", str(cfg), "mix", "--up-to", "1", "--quiet", "--json"]) == 0
    again = json.loads(capsys.readouterr().out)
    assert [m["node"] for m in again["mixes"]] == [m["node"] for m in out["mixes"]]


def test_report_tables_of_two_models_keep_each_models_rows_apart():
    """Hand-made rows: the ranking model A has the single runs; B only its baseline and mix. The single table's
    baseline is A's (not B's, though B's row comes first), the mix table names each model's mixes, and the
    strategy table's deltas are mix − baseline per model: A (2−10, 4−20) = (−8, −16), B (6−8, 9−12) = (−2, −3)."""
    from orchestrator.report.figures import default_runs
    from orchestrator.report.markdown import render_table
    from orchestrator.report.model import ReportData, ResultRow
    from orchestrator.report.tables import mix_table, pick_baseline, single_table, strategy_table

    bench = ["kitti15", "eth3d"]
    rows = [ResultRow("SF [B]", "baseline", ["SceneFlow"], dict(kitti15=8.0, eth3d=12.0), model="B"),
            ResultRow("SF [A]", "baseline", ["SceneFlow"], dict(kitti15=10.0, eth3d=20.0), model="A"),
            ResultRow("alpha [A]", "single", ["alpha"], dict(kitti15=3.0, eth3d=5.0), model="A"),
            ResultRow("MIX 1 [B]", "mix", ["alpha"], dict(kitti15=6.0, eth3d=9.0), k=1, model="B"),
            ResultRow("MIX 1 [A]", "mix", ["alpha"], dict(kitti15=2.0, eth3d=4.0), k=1, model="A")]
    data = ReportData(experiment="ablation", protocol="stereo-anything", benchmarks=bench, rows=rows)
    assert data.ranking_model() == "A" and pick_baseline(data).name == "SF [A]"
    single = render_table(single_table(data))
    assert "| SF | 10.00 | 20.00 | 15.00 |" in single and "8.00" not in single
    mixes = mix_table(data)
    assert [r.cells[0].text for r in mixes.rows] == ["MIX 1 (A)", "MIX 1 (B)"]
    strategy = [r for r in strategy_table(data).rows if r.kind == "delta"]
    assert [[c.delta for c in r.cells[1:]] for r in strategy] == [[-8.0, -16.0, -12.0], [-2.0, -3.0, -2.5]]
    assert default_runs(data) == []                            # no stored predictions: nothing to show
    one = ReportData(experiment="one", protocol="stereo-anything", benchmarks=bench,
                     rows=[r for r in rows if r.model == "A"])
    assert one.ranking_model() is None and [r.cells[0].text for r in mix_table(one).rows] == ["MIX 1"]
