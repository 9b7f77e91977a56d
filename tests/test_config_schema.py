"""`orchestrate config schema`: the JSON Schema of experiments.yaml, made from the validator's section tables.

It is a valid draft 2020-12 schema; the committed docs/experiments.schema.json is exactly what the command
writes; the shipped experiments.yaml and the demo configuration name it on their first line and validate against
it; and every bad configuration the validator refuses, where a schema can say so, the schema refuses too (the
existing bad-config cases included). What only the validator can see (the disk, names across sections) is listed
as such: the schema accepts those, the validator refuses them.
"""
from __future__ import annotations

import copy
from pathlib import Path

import jsonschema
import pytest
import yaml

import test_bad_config
import test_config
from orchestrator.cli import main
from orchestrator.cli.demo import demo_config, write_demo_config
from orchestrator.config import load_config
from orchestrator.config.schema import SCHEMA_FILE, experiment_schema, schema_text
from orchestrator.demo.corpus import build_demo_corpus
from orchestrator_data import tiny_experiment

REPO = Path(__file__).resolve().parents[1]
COMMITTED = REPO / "docs" / SCHEMA_FILE
DELETE = object()


@pytest.fixture(scope="module")
def schema() -> dict:
    return experiment_schema()


@pytest.fixture(scope="module")
def validator(schema):
    return jsonschema.Draft202012Validator(schema)


def schema_line(path: Path) -> str:
    """The schema a configuration names on its first line, resolved against the configuration's folder (as the
    YAML language server resolves it)."""
    first = path.read_text().splitlines()[0]
    prefix = "# yaml-language-server: $schema="
    assert first.startswith(prefix), first
    return first[len(prefix):]


def test_schema_is_valid_draft_2020_12(schema):
    jsonschema.Draft202012Validator.check_schema(schema)
    assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    assert schema["additionalProperties"] is False and "experiment" in schema["required"]


def test_committed_schema_is_the_commands_output(capsys, tmp_path):
    assert COMMITTED.read_text() == schema_text(), \
        "docs/experiments.schema.json is stale: run `orchestrate config schema --out docs/experiments.schema.json`"
    capsys.readouterr()
    assert main(["config", "schema"]) == 0
    assert capsys.readouterr().out == COMMITTED.read_text()
    out = tmp_path / "s.json"
    assert main(["config", "schema", "--out", str(out)]) == 0
    assert out.read_text() == COMMITTED.read_text()
    assert main(["config", "schema", "--out", str(tmp_path / "no" / "s.json")]) == 2
    assert "cannot write the schema to" in capsys.readouterr().err


def test_registries_are_the_enums(schema):
    from stereo.datasets import list_formats
    from stereo.models import list_models
    from stereo.protocols import list_protocols
    assert schema["properties"]["protocol"]["enum"] == list(list_protocols())
    assert schema["$defs"]["dataset"]["properties"]["format"]["enum"] == list(list_formats())
    named = schema["$defs"]["model"]["allOf"][1]["then"]["properties"]["name"]["enum"]
    assert named == list(list_models()) and "nmrf-swint" in named
    bench = schema["$defs"]["benchmark"]["properties"]
    assert bench["benchmark"]["enum"] == ["kitti12", "kitti15", "middlebury", "eth3d"]
    assert "metric" not in schema["$defs"]["dataset"]["properties"]


def test_shipped_experiment_names_the_schema_and_validates(validator):
    path = REPO / "experiments.yaml"
    assert (path.parent / schema_line(path)).resolve() == COMMITTED
    validator.validate(yaml.safe_load(path.read_text()))
    load_config(path)                               # and the comment line changes nothing for the reader


@pytest.fixture(scope="module")
def demo_yaml(tmp_path_factory) -> Path:
    results = tmp_path_factory.mktemp("demo")
    corpus = build_demo_corpus(results / "demo-data", quick=True)
    return write_demo_config(results, demo_config(corpus, quick=True, slots=2))


def test_demo_config_names_the_schema_beside_it_and_validates(demo_yaml, validator):
    beside = demo_yaml.parent / schema_line(demo_yaml)
    assert beside == demo_yaml.parent / SCHEMA_FILE and beside.read_text() == schema_text()
    validator.validate(yaml.safe_load(demo_yaml.read_text()))
    assert load_config(demo_yaml).name == "stereo-anything-demo-quick"


# ---------------------------------------------------------------------------------------------- bad input

def mutate(data: dict, changes: dict) -> dict:
    """A copy of `data` with each dotted key (list items by index) set, or removed when the value is DELETE."""
    data = copy.deepcopy(data)
    for dotted, value in changes.items():
        *parents, last = [int(p) if p.isdigit() else p for p in dotted.split(".")]
        node = data
        for p in parents:
            node = node[p]
        if value is DELETE:
            del node[last]
        else:
            node[last] = value
    return data


def refused_by_validator(capsys, tmp_path: Path, data: dict) -> str:
    """The error line of `orchestrate config check` for `data` (all the checks `rank` makes before it starts),
    asserting that it refuses it with exit 2."""
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    capsys.readouterr()
    code = main(["--config", str(path), "config", "check"])
    lines = capsys.readouterr().err.splitlines()
    # a configuration that parses is named on the first line (which file the command uses); the refusal follows
    if lines and lines[0].startswith("configuration: "):
        lines = lines[1:]
    err = "\n".join(lines)
    assert code == 2, err
    assert err.startswith("orchestrate: error: "), err
    return err


@pytest.fixture
def tiny(tmp_path) -> dict:
    return yaml.safe_load(tiny_experiment(tmp_path).read_text())


#: (changes to the tiny experiment, a piece of the validator's message): mistakes a schema can state
SCHEMA_CAN_SAY = [
    ({"bogus": 1}, "unknown key 'bogus'"),
    ({"schedule.finetune.iter": 3}, "unknown key 'iter'"),
    ({"seed": "zero"}, "expected an integer"),
    ({"seed": -1}, "must be at least 0"),
    ({"revision": 1.5}, "expected an integer or a string"),
    ({"experiment": DELETE}, "missing value for 'experiment'"),
    ({"train.0.format": DELETE}, "missing value for 'format'"),
    ({"train.0.format": "kitti2099"}, "unknown dataset format"),
    ({"train.0.root": DELETE}, "missing value for 'root'"),
    ({"train.0.metric": "d1"}, "unknown key 'metric'"),            # a benchmark's key on a training set
    ({"train.0.fingerprint": "mtime"}, "expected sample, full or content, got 'mtime'"),
    ({"train.0.options.pass": "dirty"}, "expected 'clean' or 'final'"),
    ({"train.0.options.resolution": "X"}, "expected Q, H or F"),
    ({"train.0.options.subset": "yes"}, "expected true or false"),
    ({"train.0.options.scale": -1}, "must be positive"),
    ({"train.0.options.colour": 1}, "unknown key 'colour'"),
    ({"train.0.synth": {"bogus": 1}}, "unknown key 'bogus'"),
    ({"benchmarks.0.benchmark": "eth4d"}, "unknown benchmark 'eth4d'"),
    ({"benchmarks.0.metric": "d2"}, "unknown metric 'd2'"),
    ({"benchmarks.0.all_pixels": "yes"}, "expected true or false"),
    ({"train": []}, "no training datasets"),
    ({"benchmarks": []}, "no benchmarks"),
    ({"pretrain.checkpoint": "sf.pt"}, "give exactly one of pretrain.dataset"),
    ({"pretrain.label": 3}, "expected a string"),
    ({"schedule.mix": DELETE}, "missing value for 'mix'"),
    ({"schedule.pretrain": DELETE}, "missing value for 'pretrain'"),
    ({"schedule.finetune.iters": 0}, "must be at least 1"),
    ({"schedule.finetune.batch_size": 0}, "must be at least 1"),
    ({"schedule.finetune.lr": 0}, "must be positive"),
    ({"schedule.finetune.crop": [32]}, "expected [height, width] in pixels"),
    ({"schedule.finetune.crop": [32, -64]}, "expected [height, width] in pixels"),
    ({"schedule.finetune.clip": {"mode": "abs"}}, "expected one of value, norm, none"),
    ({"schedule.finetune.clip": {"mode": "none", "max": 1}}, "mode none takes no max"),
    ({"schedule.finetune.clip": {"mode": "norm", "max": -1}}, "must be positive"),
    ({"schedule.finetune.clip": {"mode": "norm"}, "schedule.finetune.args.max_norm": 2},
     "give clipping either as clip or as args"),
    ({"schedule.finetune.args.wings": 3}, "unknown training option(s) wings"),
    ({"schedule.finetune.args": [1]}, "expected a mapping"),
    ({"executor.kind": "cloud"}, "unknown executor 'cloud'"),
    ({"executor.gpus": -1}, "must be at least 0"),
    ({"executor.slots": 0}, "must be at least 1"),
    ({"executor.lease_seconds": 0}, "must be positive"),
    ({"executor.max_attempts": 0}, "must be at least 1"),
    ({"executor.slurm": {"tme": 60}}, "unknown key 'tme'"),
    ({"tracking": {"tensorboard": "yes"}}, "expected true or false"),
    ({"tracking": {"mlflow": {"experiment": "x"}}}, "missing value for 'uri'"),
    ({"tracking": {"wandb": {}}}, "unknown key 'wandb'"),
    ({"store": {"url": "sqlite:///a.db", "url_file": "url.txt"}}, "give store.url or store.url_file, not both"),
    ({"store": {"uri": "sqlite:///a.db"}}, "unknown key 'uri'"),
    ({"store": 5}, "expected a mapping, got int"),
    ({"evaluation": {"at": [1.5]}}, "expected a list of fractions of the schedule in (0, 1]"),
    ({"evaluation": {"save_predictions": ["kitti99"]}}, "expected true or a list of configured benchmarks"),
    ({"protocol": "kitti-official"}, "unknown protocol 'kitti-official'"),
    ({"model": DELETE}, "give exactly one of model: (one model) or models:"),
    ({"models": [{"name": "corr2d-s"}]}, "give exactly one of model: (one model) or models:"),
    ({"model": DELETE, "models": []}, "no models"),
    ({"model.name": "no-such-model"}, "unknown model 'no-such-model'"),
    ({"model.args": [1]}, "expected a mapping"),
    ({"model.train_command": ["python", "train.py"]}, "needs both train_command and predict_command"),
    ({"model.predict_command": []}, "empty command"),
    ({"model.pretrain": {"checkpoint": "x.pt"}}, "unknown key 'pretrain'"),   # only a models: entry has it
]

#: what needs the whole document or the disk: the validator refuses it, a schema cannot say it
VALIDATOR_ONLY = [
    ({"train.1.name": "alpha"}, "is already used by train[0]"),
    ({"benchmarks.1.benchmark": "eth3d"}, "a benchmark is listed twice"),
    ({"executor.heartbeat_seconds": 5}, "must be below executor.lease_seconds"),
    ({"model": DELETE, "models": [{"name": "corr2d-s"}, {"name": "corr2d-s", "label": "again"}]},
     "is the same model as models[0]"),
    ({"store": {"url_file": "no-such-file.txt"}}, "cannot read"),
    ({"evaluation": {"save_predictions": ["kitti15"]}}, "expected true or a list of configured benchmarks"),
]


@pytest.mark.parametrize("changes, message", SCHEMA_CAN_SAY)
def test_schema_refuses_what_the_validator_refuses(capsys, tmp_path, tiny, validator, changes, message):
    validator.validate(tiny)
    bad = mutate(tiny, changes)
    assert message in refused_by_validator(capsys, tmp_path, bad)
    assert not validator.is_valid(bad), f"the schema accepts {changes}"


@pytest.mark.parametrize("changes, message", VALIDATOR_ONLY)
def test_what_only_the_validator_sees(capsys, tmp_path, tiny, validator, changes, message):
    bad = mutate(tiny, changes)
    assert message in refused_by_validator(capsys, tmp_path, bad)
    assert validator.is_valid(bad)


def parametrized(test) -> list:
    """The cases of an existing parametrized bad-config test."""
    return next(mark for mark in test.pytestmark if mark.name == "parametrize").args[1]


CLI_MISTAKES = parametrized(test_config.test_cli_config_mistakes_exit_2_and_start_nothing)


@pytest.mark.parametrize("mutation, message", CLI_MISTAKES)
def test_schema_refuses_the_cli_config_mistakes(capsys, tmp_path, tiny, validator, mutation, message):
    bad = dict(tiny, **mutation)
    assert message in refused_by_validator(capsys, tmp_path, bad)
    # a missing root is on the disk, not in the document
    assert validator.is_valid(bad) == ("does not exist" in message)


@pytest.mark.parametrize("arg, message", parametrized(test_bad_config.test_reserved_or_duplicated_schedule_args))
def test_schema_refuses_reserved_schedule_args(capsys, tmp_path, tiny, validator, arg, message):
    bad = mutate(tiny, {f"schedule.finetune.args.{arg}": 3})
    assert message in refused_by_validator(capsys, tmp_path, bad) and not validator.is_valid(bad)

