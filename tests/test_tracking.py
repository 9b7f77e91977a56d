"""Tracking: TensorBoard scalars read back with TensorBoard's own reader, an MLflow run read back with
mlflow.search_runs from a real local MLflow store, through `stereo.train` and through the orchestrator; enabling
tracking never changes a node's key."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
import yaml

sys.path.insert(0, str(Path(__file__).parent))
from orchestrator_data import tiny_experiment  # noqa: E402
from test_train import tiny_config  # noqa: E402
from train_toys import synthetic_dataset  # noqa: E402

pytest.importorskip("tensorboard")
mlflow = pytest.importorskip("mlflow")


def _log(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]


def test_training_writes_tensorboard_scalars_by_default(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from stereo.train import train
    out = tmp_path / "run"
    train(tiny_config(iters=4), synthetic_dataset(2, 32, 64, 32), out)      # tensorboard not asked for
    events = EventAccumulator(str(out / "tb"))
    events.Reload()
    assert {"loss", "lr", "it_s"} <= set(events.Tags()["scalars"])
    logged = _log(out)
    for name in ("loss", "lr"):
        scalars = events.Scalars(name)
        assert [s.step for s in scalars] == [r["iter"] for r in logged] == [1, 2, 3, 4]
        assert [s.value for s in scalars] == pytest.approx([r[name] for r in logged], rel=1e-6)   # float32
    off = tmp_path / "off"
    train(tiny_config(iters=1, tensorboard=False), synthetic_dataset(2, 32, 64, 32), off)
    assert not (off / "tb").exists()


def test_training_logs_an_mlflow_run(tmp_path):
    from mlflow.tracking import MlflowClient
    from stereo.train import train
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    out = tmp_path / "abc123"
    config = tiny_config(iters=3, tensorboard=False, mlflow={"uri": uri, "experiment": "unit"})
    result = train(config, synthetic_dataset(2, 32, 64, 32), out)
    mlflow.set_tracking_uri(uri)
    runs = mlflow.search_runs(experiment_names=["unit"])
    assert len(runs) == 1
    run = runs.iloc[0]
    assert run["tags.node_key"] == "abc123" and run["status"] == "FINISHED"
    assert run["params.model"] == config.model and run["params.iters"] == "3" and run["params.lr"] == "0.001"
    assert run["metrics.final_loss"] == pytest.approx(result.final_loss)
    assert run["tags.checkpoint"] == (out / "final.pt").resolve().as_uri()
    history = MlflowClient(uri).get_metric_history(run["run_id"], "loss")
    assert [(m.step, m.value) for m in history] == [(r["iter"], pytest.approx(r["loss"])) for r in _log(out)]


def test_tracking_never_changes_a_key(tmp_path):
    from orchestrator.config import load_config
    from orchestrator.planning.plan import Planner
    cfg = tiny_experiment(tmp_path)
    plain = {n.name: n.key for n in Planner(load_config(cfg)).rank_plan()[0]}
    tracked = load_config(cfg, [f"tracking={{mlflow: {{uri: 'sqlite:///{tmp_path}/m.db'}}, tensorboard: false}}"])
    plan = Planner(tracked).rank_plan()[0]
    assert {n.name: n.key for n in plan} == plain
    assert all(n.spec["tracking"]["mlflow"]["uri"].endswith("m.db") for n in plan)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_an_experiment_logs_every_training_and_its_scores_to_mlflow(tmp_path, capsys):
    from orchestrator.cli import main
    cfg = tiny_experiment(tmp_path, train=("alpha",), benchmarks=(("bench1", "eth3d"),))
    data = yaml.safe_load(cfg.read_text())
    data["tracking"] = {"mlflow": {"uri": "sqlite:///mlflow.db"}}         # relative to the configuration file
    cfg.write_text(yaml.safe_dump(data))
    assert main(["--config", str(cfg), "rank", "--quiet", "--json"]) == 0
    ranking = json.loads(capsys.readouterr().out)
    mlflow.set_tracking_uri(f"sqlite:///{tmp_path / 'mlflow.db'}")
    runs = mlflow.search_runs(experiment_names=["tiny"]).set_index("tags.mlflow.runName")
    assert sorted(runs.index) == ["finetune:ALP", "pretrain:SF"]
    single = ranking["entries"][0]
    assert runs.loc["finetune:ALP", "tags.node_key"] == single["node"]
    assert runs.loc["finetune:ALP", "metrics.eth3d.bad1"] == pytest.approx(single["metrics"]["eth3d"])
    assert runs.loc["finetune:ALP", "params.datasets"] == "['alpha']"
