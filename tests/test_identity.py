"""Node identity: a key holds exactly what decides a node's result (docs/ARCHITECTURE.md, "What is in a key").

One table row per configuration field: the field is changed through `--set`, the run graph is planned again,
and each node kind's keys are compared with the unchanged plan's. Fingerprints see edits in place, and one
command fingerprints each dataset once.
"""
from __future__ import annotations

import os
from pathlib import Path

import pytest
import yaml

from orchestrator.cli import main
from orchestrator.config import load_config
from orchestrator.planning.plan import KINDS, Planner
from stereo.datasets.base import StereoDataset
from test_pseudo_orchestrated import experiment_with_pseudo_source

TRAININGS = {"pretrain", "finetune", "mix"}
BELOW_PRETRAIN = {"pretrain", "finetune", "mix", "evaluate"}
RUNTIME = ("workers=3", "log_every=7", "tensorboard=true", "device=cpu", "compile=true", "keep_at=[1]", "stop_at=1",
           "mlflow={uri: 'sqlite:///mlflow.db'}")
# plans are made with evaluations at half the schedule, so that segments (orchestrator.planning.segments) are planned: a
# segment is keyed by its model node and iteration, so its keys change exactly with its fine-tune's or mix's
AT = "evaluation.at=[0.5, 1.0]"

# (field changed, --set assignments, node kinds whose keys change)
TABLE = [
    ("model.name", ["model.name=gwcnet"], BELOW_PRETRAIN),
    ("model.args", ["model.args.max_disp=96"], BELOW_PRETRAIN),
    ("seed", ["seed=1"], BELOW_PRETRAIN),
    ("revision", ["revision=1"], set(KINDS)),
    ("protocol", ["protocol=igev"], {"evaluate"}),
    ("schedule.pretrain.iters", ["schedule.pretrain.iters=3"], BELOW_PRETRAIN),
    ("schedule.finetune.iters", ["schedule.finetune.iters=3"], {"finetune", "evaluate"}),
    ("schedule.mix.iters", ["schedule.mix.iters=3"], {"mix", "evaluate"}),
    ("schedule.finetune.batch_size", ["schedule.finetune.batch_size=2"], {"finetune", "evaluate"}),
    ("schedule.finetune.lr", ["schedule.finetune.lr=0.0001"], {"finetune", "evaluate"}),
    ("schedule.finetune.crop", ["schedule.finetune.crop=[32, 32]"], {"finetune", "evaluate"}),
    ("schedule.finetune.args.max_disp", ["schedule.finetune.args.max_disp=96"], {"finetune", "evaluate"}),
    ("schedule.mix.args.amp", ["schedule.mix.args.amp=bf16"], {"mix", "evaluate"}),
    ("pretrain.dataset.options", ["pretrain.dataset.options.scale=2.0"], BELOW_PRETRAIN),
    ("train[].options", ["train.alpha.options.scale=2.0"], {"finetune", "mix", "evaluate"}),
    ("train[].fingerprint", ["train.alpha.fingerprint=content"], {"finetune", "mix", "evaluate"}),
    ("benchmarks[].options", ["benchmarks.bench1.options.scale=2.0"], {"evaluate"}),
    ("train[].synth (result option)", ["train.mono.synth.seed=4"], {"synth", "finetune", "mix", "evaluate"}),
    # runtime-only or descriptive: no key changes
    ("schedule.*.checkpoint_every", [f"schedule.{k}.checkpoint_every=5" for k in TRAININGS], set()),
    *[(f"schedule.*.args.{a.split('=')[0]}", [f"schedule.{k}.args.{a}" for k in TRAININGS], set()) for a in RUNTIME],
    ("train[].synth.workers", ["train.mono.synth.workers=2"], set()),
    ("benchmarks[].metric", ["benchmarks.bench1.metric=epe"], set()),
    ("train[].label", ["train.alpha.label=ALPHA2"], set()),
    ("train[].name", ["train.alpha.name=alpha2"], set()),
    ("train[].metadata", ["train.alpha.metadata={venue: X}"], set()),
    ("experiment", ["experiment=renamed"], set()),
    ("description", ["description=another"], set()),
    ("executor", ["executor.slots=1", "executor.threads=2", "executor.lease_seconds=9", "executor.gpus=1"], set()),
    ("evaluation.save_predictions", ["evaluation.save_predictions=true"], set()),
    ("evaluation.at", ["evaluation.at=[]"], {"segment", "evaluate"}),  # no fine-tune or mix key changes
    ("results", ["results=elsewhere"], set()),
    ("tracking", ["tracking={tensorboard: false, mlflow: {uri: 'sqlite:///mlflow.db', experiment: x}}"], set()),
]


@pytest.fixture(scope="module")
def experiment(tmp_path_factory):
    return experiment_with_pseudo_source(tmp_path_factory.mktemp("identity"))


def keys_by_kind(path: Path, overrides=()) -> dict[str, set[str]]:
    """Every node key of the rank plan and of MIX_1..MIX_2, grouped by node kind."""
    config = load_config(path, (AT, *overrides))
    planner = Planner(config)
    plan, _, _ = planner.rank_plan()
    mixes, _ = planner.mix_plan([ds.name for ds in config.train], 2, ranking_id=None)
    plan.extend(mixes)
    out: dict[str, set[str]] = {kind: set() for kind in KINDS}
    for node in plan:
        out[node.kind].add(node.key)
    return out


@pytest.fixture(scope="module")
def base_keys(experiment):
    keys = keys_by_kind(experiment)
    assert all(keys[kind] for kind in KINDS)
    return keys


@pytest.mark.parametrize("field, overrides, changes", TABLE, ids=[row[0] for row in TABLE])
def test_a_key_changes_exactly_with_what_decides_the_result(experiment, base_keys, field, overrides, changes):
    keys = keys_by_kind(experiment, overrides)
    changed = {kind for kind in KINDS if keys[kind] != base_keys[kind]}
    segments = {"segment"} if changes & {"finetune", "mix"} else set()
    assert changed == changes | segments, field


def test_every_training_option_is_either_in_the_key_or_runtime_only():
    """The table covers each runtime-only field of `stereo.train.TrainConfig` (a new one must be added)."""
    from stereo.train import TrainConfig
    covered = {row[0].rsplit(".", 1)[-1] for row in TABLE if not row[2]}
    assert set(TrainConfig.RUNTIME_FIELDS) <= covered


def test_editing_a_file_in_place_changes_the_fingerprint(tmp_path):
    """Same byte size, new bytes: the file is hashed again once its mtime moved, and its content hash shows the
    edit. The per-machine hash cache trusts an unchanged (inode, size, mtime): an edit whose mtime was put back
    before any scan saw it is seen only by `fingerprint: content`, which trusts no stat."""
    from orchestrator_data import tiny_experiment
    path = tiny_experiment(tmp_path, train=("alpha",))
    gt = tmp_path / "data" / "alpha" / "0_d.pfm"
    stamp = os.stat(gt)

    def finetune_key(*overrides):
        _, _, singles = Planner(load_config(path, overrides)).rank_plan()
        return singles["alpha"].key

    before, before_content = finetune_key(), finetune_key("train.alpha.fingerprint=content")
    data = bytearray(gt.read_bytes())
    data[-1] ^= 0xFF
    gt.write_bytes(bytes(data))
    os.utime(gt, ns=(stamp.st_atime_ns, stamp.st_mtime_ns))       # the mtime put back at once
    assert os.path.getsize(gt) == stamp.st_size
    assert finetune_key() == before                                 # the cache trusted the unchanged stat
    assert finetune_key("train.alpha.fingerprint=content") != before_content
    os.utime(gt, ns=(stamp.st_atime_ns, stamp.st_mtime_ns + 1_000_000))
    assert finetune_key() != before                                 # touched: hashed again, the bytes show it
    os.utime(gt, ns=(stamp.st_atime_ns, stamp.st_mtime_ns))
    assert finetune_key() != before                                 # the new hash stays with the file


def _keys_by_name(path: Path) -> dict[str, str]:
    config = load_config(path, (AT,))
    planner = Planner(config)
    plan, _, _ = planner.rank_plan()
    mixes, _ = planner.mix_plan([ds.name for ds in config.train], 2, ranking_id=None)
    plan.extend(mixes)
    return {node.name: node.key for node in plan}


def _pointed_at(path: Path, old: Path, new: Path) -> Path:
    """The configuration at `path` with every dataset root under `old` moved under `new` (written beside it)."""
    text = path.read_text().replace(str(old), str(new))
    out = path.with_name(f"{path.stem}-{new.name}.yaml")
    out.write_text(text)
    return out


def test_copied_or_moved_data_keeps_every_key(tmp_path, monkeypatch):
    """`cp -r` (new inodes and mtimes), a move to another root, and a copy on another machine (an empty hash
    cache) plan the same keys; the copy's files are hashed once, then their hashes are read from the cache."""
    import shutil
    import sqlite3
    from orchestrator_data import tiny_experiment
    path = tiny_experiment(tmp_path)
    before = _keys_by_name(path)
    data = tmp_path / "data"
    copy = tmp_path / "copy"
    shutil.copytree(data, copy, copy_function=shutil.copyfile)     # like cp -r: contents only, new mtimes
    some = next(copy.rglob("*.png"))
    assert some.stat().st_mtime_ns != (data / some.relative_to(copy)).stat().st_mtime_ns
    copied = _pointed_at(path, data, copy)
    assert _keys_by_name(copied) == before
    with sqlite3.connect(os.environ["STEREO_HASH_CACHE"]) as con:   # this machine now remembers the copy's hashes
        remembered = {row[0] for row in con.execute("SELECT path FROM hashes")}
    assert {str(p) for p in copy.rglob("*") if p.suffix in (".png", ".pfm")} <= remembered
    assert _keys_by_name(copied) == before
    moved = tmp_path / "elsewhere" / "data"
    moved.parent.mkdir()
    copy.rename(moved)
    assert _keys_by_name(_pointed_at(path, data, moved)) == before
    monkeypatch.setenv("STEREO_HASH_CACHE", str(tmp_path / "another-machine.sqlite"))
    assert _keys_by_name(_pointed_at(path, data, moved)) == before


def test_a_content_edit_rekeys_only_its_dependents(tmp_path):
    from orchestrator_data import tiny_experiment
    path = tiny_experiment(tmp_path)
    before = _keys_by_name(path)
    image = tmp_path / "data" / "beta" / "1_l.png"
    data = bytearray(image.read_bytes())
    data[len(data) // 2] ^= 0x01
    image.write_bytes(bytes(data))
    os.utime(image, ns=(0, image.stat().st_mtime_ns + 1_000_000))
    after = _keys_by_name(path)
    assert after.keys() == before.keys()
    changed = {name for name in before if after[name] != before[name]}
    assert changed == {name for name in before if "BET" in name or name.startswith(("mix:2", "eval:MIX2"))}
    assert "finetune:BET" in changed and "mix:1" not in changed and "pretrain:SF" not in changed


def test_backbone_weights_are_keyed_by_content_not_path(tmp_path, capsys):
    """`model.args.backbone_weights`: copying or moving the file keeps every key; a one-byte edit (same size)
    changes every training node's key and its evaluations'; a file that is not there is refused before planning
    finishes (exit 2), and a dry run names it as missing."""
    import shutil
    from orchestrator_data import tiny_experiment
    weights = tmp_path / "imagenet" / "mobilenetv2_100.pth"
    weights.parent.mkdir()
    weights.write_bytes(bytes(range(256)) * 1024)         # 256 KiB: more than `sample` mode would read

    def keys(file: Path) -> dict[str, str]:
        model = {"name": "lightstereo-s", "args": {"backbone_weights": str(file)}}
        return _keys_by_name(tiny_experiment(tmp_path, name="weights", extra={"model": model}))

    before = keys(weights)
    copy = tmp_path / "elsewhere" / "copy.pth"
    copy.parent.mkdir()
    shutil.copyfile(weights, copy)
    assert keys(copy) == before
    moved = tmp_path / "moved.pth"
    weights.rename(moved)
    assert keys(moved) == before
    data = bytearray(moved.read_bytes())
    data[80_000] ^= 0x01              # between the first and the middle 64 KiB block: only a full hash sees it
    moved.write_bytes(bytes(data))
    after = keys(moved)
    assert after.keys() == before.keys()
    assert {name for name in before if after[name] != before[name]} == set(before)   # every node trains or evaluates
    gone = tmp_path / "gone.pth"
    path = tiny_experiment(tmp_path, name="weights",
                           extra={"model": {"name": "lightstereo-s", "args": {"backbone_weights": str(gone)}}})
    assert main(["--config", str(path), "rank", "--dry-run"]) == 0
    capsys.readouterr()
    assert main(["--config", str(path), "rank"]) == 2
    err = capsys.readouterr().err
    assert f"model.args.backbone_weights {gone} is not a file" in err and "Traceback" not in err


def test_one_command_fingerprints_each_dataset_once(experiment, monkeypatch):
    """rank and mix plans of one configuration, with a benchmark that is the same files as a training set
    under another name: each distinct dataset is fingerprinted once."""
    raw = yaml.safe_load(experiment.read_text())
    twin = dict(raw["train"][0], name="alpha-twin", label="ATW", benchmark="kitti15")
    calls: list[str] = []
    real = StereoDataset.fingerprint

    def counting(self, mode="stat"):
        calls.append(str(self.root))
        return real(self, mode)

    monkeypatch.setattr(StereoDataset, "fingerprint", counting)
    path = experiment.parent / "twin.yaml"
    path.write_text(yaml.safe_dump(dict(raw, benchmarks=raw["benchmarks"] + [twin]), sort_keys=False))
    config = load_config(path)
    for _ in range(2):
        planner = Planner(config)
        planner.rank_plan()
        planner.mix_plan(["alpha", "mono"], 2, ranking_id=None)
    roots = [str(d.root) for d in config.all_datasets() if not d.synth]
    assert len(set(roots)) == len(roots) - 1                       # alpha and alpha-twin share their files
    assert sorted(calls) == sorted(set(roots))


def test_a_training_set_named_like_the_pretraining_set_is_refused(tmp_path, capsys):
    from orchestrator_data import tiny_experiment
    path = tiny_experiment(tmp_path, train=("alpha", "beta"))
    rc = main(["--config", str(path), "--set", "train.beta.name=pre", "rank"])
    err = capsys.readouterr().err
    assert rc == 2
    assert "train[1].name" in err and "'pre' is already used by pretrain.dataset" in err
    assert not (tmp_path / "results" / "experiments.db").exists()
