"""Bad configuration input, as a user meets it on the command line: a clear one-line error naming the file and
the line or key path, exit 2, and nothing stored or started (the store is created only for a valid
configuration)."""
from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from native_writers import write_eth3d
from orchestrator.cli import main
from orchestrator.config import load_config
from orchestrator.running.jobs import run_node
from orchestrator.planning.plan import Planner
from orchestrator_data import tiny_experiment
from stereo.datasets.base import StereoDataset


def refused(capsys, base: Path, cfg: Path, *argv) -> str:
    """Run `rank` (or argv) and return the error line; asserts exit 2 and that nothing was stored or run."""
    capsys.readouterr()
    code = main(["--config", str(cfg), *(argv or ("rank", "--quiet")), ])
    err = capsys.readouterr().err
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("orchestrate: error: ") and "Traceback" not in err, err
    assert not (base / "results" / "experiments.db").exists() and not (base / "results" / "runs").exists()
    return lines[0]


def line_of(cfg: Path, text: str, nth: int = 1) -> int:
    found = [i + 1 for i, line in enumerate(cfg.read_text().splitlines()) if text in line]
    return found[nth - 1]


def test_duplicate_yaml_key_names_both_lines(tmp_path, capsys):
    cfg = tiny_experiment(tmp_path)
    text = cfg.read_text().replace("experiment: tiny\n", "experiment: tiny\nseed: 1\nseed: 2\n")
    cfg.write_text(text)
    err = refused(capsys, tmp_path, cfg)
    first, second = line_of(cfg, "seed: 1"), line_of(cfg, "seed: 2")
    assert f"{cfg}, line {second}, key seed: key 'seed' is given twice, on lines {first} and {second}" in err


def test_non_utf8_configuration_names_the_line(tmp_path, capsys):
    cfg = tiny_experiment(tmp_path)
    text = cfg.read_text().replace("experiment: tiny\n", "experiment: tiny\ndescription: caf\xe9\n")
    cfg.write_bytes(text.encode("latin-1"))
    err = refused(capsys, tmp_path, cfg)
    assert f"{cfg}, line {2}: not UTF-8 text (byte 0xe9" in err


def test_unwritable_results_folder(tmp_path, capsys):
    cfg = tiny_experiment(tmp_path)
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder\n")
    capsys.readouterr()
    assert main(["--config", str(cfg), "--results", str(blocker / "results"), "rank", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert f"results folder {blocker / 'results'}: {blocker} is a file, not a folder" in err
    assert blocker.read_text() == "not a folder\n" and not (tmp_path / "results").exists()


@pytest.mark.parametrize("arg, message", [
    ("seed", "'seed' is set by the orchestrator from the top-level seed, not per schedule"),
    ("model", "'model' is set by the orchestrator from model.name"),
    ("init", "'init' is set by the orchestrator from the pretrained model"),
    ("iters", "'iters' is a key of the schedule itself: write schedule.finetune.iters, not "
              "schedule.finetune.args.iters"),
])
def test_reserved_or_duplicated_schedule_args(tmp_path, capsys, arg, message):
    cfg = tiny_experiment(tmp_path)
    data = yaml.safe_load(cfg.read_text())
    data["schedule"]["finetune"]["args"][arg] = 3
    cfg.write_text(yaml.safe_dump(data, sort_keys=False))
    err = refused(capsys, tmp_path, cfg)
    assert f"line {line_of(cfg, f'    {arg}: 3')}, key schedule.finetune.args.{arg}: {message}" in err


def test_unknown_model_and_protocol_are_refused_before_fingerprinting(tmp_path, capsys, monkeypatch):
    taken = []
    real = StereoDataset.fingerprint
    monkeypatch.setattr(StereoDataset, "fingerprint", lambda self, mode="stat": taken.append(self.root) or
                        real(self, mode))
    cfg = tiny_experiment(tmp_path, extra={"model.name": "lightstereo-xl"})
    err = refused(capsys, tmp_path, cfg)
    assert f"line {line_of(cfg, 'name: lightstereo-xl')}, key model.name: unknown model 'lightstereo-xl'" in err
    assert "lightstereo-s" in err                                   # the known names are listed
    cfg = tiny_experiment(tmp_path, extra={"protocol": "kitti-official"})
    err = refused(capsys, tmp_path, cfg)
    assert f"line {line_of(cfg, 'protocol: kitti-official')}, key protocol: unknown protocol 'kitti-official'" in err
    assert taken == []


def test_slurm_typo_is_refused_with_the_local_executor(tmp_path, capsys):
    cfg = tiny_experiment(tmp_path)
    data = yaml.safe_load(cfg.read_text())
    data["executor"]["slurm"] = {"partition": "gpu", "tme": 60}
    cfg.write_text(yaml.safe_dump(data, sort_keys=False))
    err = refused(capsys, tmp_path, cfg)
    assert f"line {line_of(cfg, 'tme: 60')}, key executor.slurm.tme: unknown key 'tme'" in err
    data["executor"]["slurm"] = {"time": "soon"}
    cfg.write_text(yaml.safe_dump(data, sort_keys=False))
    err = refused(capsys, tmp_path, cfg)
    assert "key executor.slurm.time: 'soon' is not a time limit" in err


def test_every_missing_root_at_once_under_its_key_path(tmp_path, capsys):
    """Several missing roots: one per line (issue 17), then the two ways on; nothing stored or started."""
    cfg = tiny_experiment(tmp_path, train=("alpha", "beta"))
    capsys.readouterr()
    code = main(["--config", str(cfg), "--set", "pretrain.dataset.root=/nope/sf", "--set", "train.beta.root=/nope/b",
                 "--set", "benchmarks.bench2.root=/nope/m", "rank", "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err
    assert not (tmp_path / "results" / "experiments.db").exists() and not (tmp_path / "results" / "runs").exists()
    lines = {key: line_of(cfg, text) for key, text in (("pretrain", "root:"), ("beta", "root:"))}
    out = err.strip().splitlines()
    assert out[0].startswith("orchestrate: error: ") and out[0].endswith("3 dataset roots do not exist:")
    assert out[1] == f"  pretrain.dataset.root (line {lines['pretrain']}): /nope/sf"
    assert out[2].startswith("  train[1].root (line") and out[2].endswith(": /nope/b")
    assert out[3].startswith("  benchmarks[1].root (line") and out[3].endswith(": /nope/m")
    assert out[4].startswith("Two ways on: edit these roots in ") and "`orchestrate demo`" in out[4]
    # after a demo in the same results folder the second way is the demo's configuration
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "demo.yaml").write_text("experiment: x\n")
    capsys.readouterr()
    assert main(["--config", str(cfg), "--set", "pretrain.dataset.root=/nope/sf", "--set", "train.beta.root=/nope/b",
                 "rank", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert f"continue the demo with `--config {tmp_path / 'results' / 'demo.yaml'}`" in err


def eth3d_experiment(base: Path, **extra) -> Path:
    root = base / "eth3d"
    write_eth3d(root)
    cfg = tiny_experiment(base, train=("alpha",))
    data = yaml.safe_load(cfg.read_text())
    data["benchmarks"] = [dict({"name": "ETH3D", "label": "E3D", "format": "eth3d", "root": str(root),
                                "benchmark": "eth3d", "options": {"subset": True}}, **extra)]
    cfg.write_text(yaml.safe_dump(data, sort_keys=False))
    return cfg


def test_benchmark_without_its_nocc_masks(tmp_path, capsys):
    cfg = eth3d_experiment(tmp_path)
    mask = tmp_path / "eth3d" / "two_view_training" / "terrains_2s" / "mask0nocc.png"
    mask.unlink()
    err = refused(capsys, tmp_path, cfg)
    assert "key benchmarks[0]: benchmark 'ETH3D': protocol 'stereo-anything' scores non-occluded pixels, but " \
           "mask0nocc.png is missing for 1 of its samples (terrains_2s)" in err and "all_pixels: true" in err
    # under a protocol that scores every GT pixel the masks are not needed
    Planner(load_config(cfg, ["protocol=raft-stereo"])).rank_plan()
    # opted in: planned, and the result says how it was scored
    data = yaml.safe_load(cfg.read_text())
    data["benchmarks"][0]["all_pixels"] = True
    cfg.write_text(yaml.safe_dump(data, sort_keys=False))
    plan, base, _ = Planner(load_config(cfg)).rank_plan()
    ev = next(n for n in plan if n.kind == "evaluate" and n.deps == [base.key])
    assert ev.spec["all_pixels"] == ["terrains_2s"]
    out = run_node(dict(ev.spec, inputs={base.key: {}}), tmp_path / "run")["evaluation"]
    assert out["protocol"] == "stereo-anything+all-pixels" and out["all_pixels"] == ["terrains_2s"]
    assert json.dumps(out)  # plain data, as stored


def test_nocc_masks_present_need_no_opt_in(tmp_path):
    cfg = eth3d_experiment(tmp_path)
    plan, _, _ = Planner(load_config(cfg)).rank_plan()
    assert all("all_pixels" not in n.spec for n in plan if n.kind == "evaluate")
