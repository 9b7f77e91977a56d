"""A pseudo-stereo source in experiments.yaml (`format: pseudo` with a `synth:` block) is a node of the plan:
`rank` synthesises it, fine-tunes on it and ranks it like any labelled dataset; its key follows its inputs."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from orchestrator.cli import main
from orchestrator.config import load_config
from orchestrator.planning.plan import Planner
from orchestrator_data import tiny_experiment


def write_collection(root: Path, n: int = 3, size=(64, 128)) -> tuple[Path, Path]:
    """Monocular images with inverse-depth maps beside them (a near square in front of a ramp)."""
    images, depth = root / "images", root / "depth"
    images.mkdir(parents=True)
    depth.mkdir(parents=True)
    rng = np.random.default_rng(7)
    h, w = size
    for i in range(n):
        img = cv2.GaussianBlur(rng.integers(0, 256, (h, w, 3), dtype=np.uint8), (3, 3), 0)
        cv2.imwrite(str(images / f"img{i}.png"), img)
        inv = np.tile(np.linspace(0.2, 0.5, w, dtype=np.float32), (h, 1))
        inv[h // 4: h // 2, w // 4: w // 2] = 1.0
        np.save(depth / f"img{i}.npy", inv)
    return images, depth


def experiment_with_pseudo_source(tmp_path: Path) -> Path:
    images, depth = write_collection(tmp_path / "mono")
    path = tiny_experiment(tmp_path, train=("alpha",))
    config = yaml.safe_load(path.read_text())
    config["train"].append({"name": "mono", "label": "MONO", "format": "pseudo",
                            "synth": {"images_dir": str(images), "depth_dir": str(depth), "depth_kind": "inverse",
                                      "fill": "random", "seed": 3, "width": 128, "height": 64, "workers": 1}})
    path.write_text(yaml.safe_dump(config, sort_keys=False))
    return path


def synth_keys(path: Path) -> list[str]:
    plan = Planner(load_config(path))
    config = plan.config
    return [plan.synth_node(ds).key for ds in config.train if ds.synth]


def test_rank_synthesises_trains_on_and_ranks_a_pseudo_source(tmp_path, capsys):
    cfg = experiment_with_pseudo_source(tmp_path)
    assert main(["--config", str(cfg), "rank"]) == 0
    capsys.readouterr()

    assert main(["--config", str(cfg), "export", "--format", "json"]) == 0
    rows = json.loads(capsys.readouterr().out)["rows"]
    singles = {tuple(r["datasets"]): r for r in rows if r["kind"] == "single"}
    assert set(singles) == {("alpha",), ("mono",)}
    assert all(np.isfinite(r["mean"]) for r in singles.values())
    assert sorted(r["rank"] for r in singles.values()) == [1, 2]

    assert main(["--config", str(cfg), "status", "--json"]) == 0
    nodes = json.loads(capsys.readouterr().out)["nodes"]
    synth = [n for n in nodes if n["kind"] == "synth"]
    assert len(synth) == 1 and synth[0]["state"] == "done" and synth[0]["attempts"] == 1
    out = next(Path(tmp_path).rglob("manifest.json"))
    manifest = json.loads(out.read_text())
    assert len(manifest["images"]) == 3
    assert {p.stem for p in (out.parent / "disparity").glob("*.pfm")} == {"img0", "img1", "img2"}

    # a second rank reuses everything, the synth node included
    assert main(["--config", str(cfg), "rank"]) == 0
    capsys.readouterr()
    assert main(["--config", str(cfg), "status", "--json"]) == 0
    again = {n["key"]: n["attempts"] for n in json.loads(capsys.readouterr().out)["nodes"]}
    assert again == {n["key"]: n["attempts"] for n in nodes}


def test_synth_key_follows_the_collection_and_the_options_but_not_the_workers(tmp_path):
    cfg = experiment_with_pseudo_source(tmp_path)
    base = synth_keys(cfg)

    config = yaml.safe_load(cfg.read_text())
    config["train"][-1]["synth"]["workers"] = 4
    cfg.write_text(yaml.safe_dump(config, sort_keys=False))
    assert synth_keys(cfg) == base

    config["train"][-1]["synth"]["fill"] = "telea"
    cfg.write_text(yaml.safe_dump(config, sort_keys=False))
    changed_fill = synth_keys(cfg)
    assert changed_fill != base

    config["train"][-1]["synth"]["fill"] = "random"
    cfg.write_text(yaml.safe_dump(config, sort_keys=False))
    extra = np.zeros((64, 128, 3), np.uint8)
    cv2.imwrite(str(tmp_path / "mono" / "images" / "img9.png"), extra)
    np.save(tmp_path / "mono" / "depth" / "img9.npy", np.ones((64, 128), np.float32))
    assert synth_keys(cfg) not in (base, changed_fill)


def test_an_unknown_synth_key_is_a_configuration_error(tmp_path, capsys):
    cfg = experiment_with_pseudo_source(tmp_path)
    config = yaml.safe_load(cfg.read_text())
    config["train"][-1]["synth"]["colour"] = "blue"
    cfg.write_text(yaml.safe_dump(config, sort_keys=False))
    assert main(["--config", str(cfg), "rank"]) == 2
    err = capsys.readouterr().err
    assert "train[1].synth.colour" in err or "synth.colour" in err
    assert "unknown key 'colour'" in err
    assert not (tmp_path / "results" / "runs").exists()
