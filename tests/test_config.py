"""experiments.yaml validation: typed objects, every mistake located by line and key, overrides, exit 2."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import pytest
import yaml

from orchestrator.cli import main
from orchestrator.config import ConfigError, load_config, load_config_from_args

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).parent))
from orchestrator_data import tiny_experiment  # noqa: E402

PAPER_LABELS = ["FSD", "SC", "Tar", "CRE", "SP", "ST", "DR", "FT", "I2K", "VK2", "U4K"]


def test_paper_experiment_loads_as_typed_objects():
    config = load_config(REPO / "experiments.yaml")
    assert [d.label for d in config.train] == PAPER_LABELS
    assert [b.benchmark for b in config.benchmarks] == ["kitti12", "kitti15", "middlebury", "eth3d"]
    assert [b.metric for b in config.benchmarks] == ["d1", "d1", "bad2", "bad1"]
    assert config.schedule("finetune").iters == 31250 and config.schedule("mix").iters == 81000
    assert config.schedule("finetune").batch_size == 16 and config.schedule("finetune").lr == 5e-4
    assert config.schedule("pretrain").lr == 1e-3
    assert config.protocol == "stereo-anything"
    assert config.pretrain.dataset.format == "sceneflow" and config.pretrain.label == "SF"
    fsd = config.dataset("FSD")
    assert fsd.name == "FoundationStereo" and fsd.format == "fsd"
    assert fsd.root == REPO / "data" / "FoundationStereo"       # relative to the file's folder
    assert fsd.metadata["average"] == 52.5 and fsd.metadata["median"] == 39
    assert config.dataset("middlebury").options["resolution"] == "H"
    assert config.store.startswith("sqlite:///") and config.store.endswith("results/experiments.db")


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "exp.yaml"
    path.write_text(text)
    return path


def _paper_text() -> str:
    return (REPO / "experiments.yaml").read_text()


def _line_of(text: str, needle: str) -> int:
    return next(i for i, line in enumerate(text.splitlines(), 1) if needle in line)


def test_unknown_key_names_line_and_path(tmp_path):
    text = _paper_text().replace("finetune: {iters: 31250,", "finetune: {iter: 31250,")
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError) as err:
        load_config(path)
    msg = str(err.value)
    assert f"line {_line_of(text, 'finetune: {iter:')}" in msg
    assert "schedule.finetune.iter" in msg and "unknown key 'iter'" in msg


def test_wrong_type_and_missing_value(tmp_path):
    text = _paper_text().replace("seed: 0", "seed: zero")
    with pytest.raises(ConfigError, match=rf"line {_line_of(text, 'seed: zero')}, key seed: expected an integer"):
        load_config(_write(tmp_path, text))
    text = _paper_text().replace("    label: SC\n    format: stereocarla\n", "    label: SC\n")
    with pytest.raises(ConfigError, match=r"key train\[1\].*missing value for 'format'"):
        load_config(_write(tmp_path, text))
    text = _paper_text().replace("    benchmark: eth3d\n", "    benchmark: eth4d\n")
    with pytest.raises(ConfigError, match=r"benchmarks\[3\]\.benchmark: unknown benchmark 'eth4d'"):
        load_config(_write(tmp_path, text))


def test_yaml_syntax_error_has_line(tmp_path):
    path = _write(tmp_path, "experiment: x\nmodel: [unclosed\n")
    with pytest.raises(ConfigError, match=r"line \d+.*not valid YAML"):
        load_config(path)


def test_overrides(tmp_path):
    path = REPO / "experiments.yaml"
    config = load_config(path, ["schedule.finetune.iters=100", "train.FSD.root=/elsewhere/fsd", "seed=7",
                                "executor.gpus=0"])
    assert config.schedule("finetune").iters == 100 and config.seed == 7 and config.executor.gpus == 0
    assert config.dataset("FSD").root == Path("/elsewhere/fsd")
    with pytest.raises(ConfigError, match="no list item 'NOPE'"):
        load_config(path, ["train.NOPE.root=/x"])
    with pytest.raises(ConfigError, match="schedule.finetune.iters: expected an integer"):
        load_config(path, ["schedule.finetune.iters=many"])


def test_missing_root_rejected_with_dataset_and_path(tmp_path):
    config = load_config(REPO / "experiments.yaml", ["train.SC.root=/no/such/carla"])
    with pytest.raises(ConfigError, match=r"dataset 'StereoCarla': root /no/such/carla does not exist"):
        config.check_roots([config.dataset("SC")])


def test_results_folder_demo_config_and_default_store(tmp_path):
    base = tmp_path / "exp"
    cfg = tiny_experiment(base)
    results = tmp_path / "res"
    results.mkdir()
    (results / "demo.yaml").write_text(cfg.read_text().replace("results: results", "results: ."))
    args = argparse.Namespace(config=None, results=str(results), store=None, executor=None, overrides=[])
    config = load_config_from_args(args)
    assert config.path == results / "demo.yaml"
    assert config.store == f"sqlite:///{(results / 'experiments.db').resolve()}"
    args = argparse.Namespace(config=str(cfg), results=None, store="sqlite:///x.db", executor="local", overrides=[])
    assert load_config_from_args(args).store == "sqlite:///x.db"


@pytest.mark.parametrize("mutation, message", [
    ({"train": [{"name": "alpha", "format": "list", "root": "/no/such/root"}]}, "root /no/such/root does not exist"),
    ({"schedule": {"finetune": {"iters": 0}, "mix": {"iters": 1}, "pretrain": {"iters": 1}}}, "must be at least 1"),
    ({"model": {"name": "no-such-model"}}, "unknown model 'no-such-model'"),
    ({"bogus": 1}, "unknown key 'bogus'"),
])
def test_cli_config_mistakes_exit_2_and_start_nothing(tmp_path, capsys, mutation, message):
    cfg = tiny_experiment(tmp_path)
    data = yaml.safe_load(cfg.read_text())
    data.update(mutation)
    cfg.write_text(yaml.safe_dump(data))
    code = main(["--config", str(cfg), "rank", "--quiet"])
    err = capsys.readouterr().err
    assert code == 2
    assert message in err and "Traceback" not in err
    assert not (tmp_path / "results" / "runs").exists()
