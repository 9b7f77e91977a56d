"""`orchestrate datasets list | check | stats` on fixtures and on the real samples."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from native_writers import write_dynamicreplica, write_dynamicreplica_png100, write_kitti15, write_sceneflow
from orchestrator.cli import main
from stereo.datasets import list_formats


def cli(capsys, *argv):
    rc = main(["datasets", *argv])
    out, err = capsys.readouterr()
    return rc, out, err


def test_list_shows_every_format_with_a_description(capsys):
    rc, out, _ = cli(capsys, "list")
    assert rc == 0
    lines = out.strip().splitlines()
    assert len(lines) == len(list_formats())
    for fid in ("sceneflow", "kitti12", "kitti15", "middlebury", "eth3d", "list", "spring", "dynamicreplica"):
        assert any(line.split()[0] == fid and len(line.split()) > 3 for line in lines)
    rc, out, _ = cli(capsys, "list", "--json")
    assert json.loads(out)["formats"] == list_formats()


def test_check_fixture_reads_every_sample(tmp_path, capsys):
    write_sceneflow(tmp_path)
    rc, out, _ = cli(capsys, "check", "--format", "sceneflow", "--root", str(tmp_path), "--json")
    report = json.loads(out)
    assert rc == 0 and report["ok"] and report["samples"] == report["read"] == 2
    rc, out, _ = cli(capsys, "check", "--format", "sceneflow", "--root", str(tmp_path), "--pass", "final")
    assert rc == 0 and "2 samples, 2 read: ok" in out


def test_check_reports_a_missing_file_and_exits_2(tmp_path, capsys):
    write_kitti15(tmp_path)
    (tmp_path / "training" / "image_3" / "000046_10.png").unlink()
    rc, out, err = cli(capsys, "check", "--format", "kitti15", "--root", str(tmp_path), "--subset")
    assert rc == 2
    assert f"missing: {tmp_path / 'training' / 'image_3' / '000046_10.png'} (sample 000046_10)" in out
    assert "Traceback" not in err


def test_check_real_samples(shared_data, capsys):
    for argv in (["--format", "kitti15", "--root", str(shared_data / "KITTI2015")],
                 ["--format", "middlebury", "--resolution", "Q", "--root", str(shared_data / "MiddEval3")],
                 ["--format", "sceneflow", "--root", str(shared_data / "SceneFlow")]):
        rc, out, _ = cli(capsys, "check", *argv, "--subset", "--json")
        report = json.loads(out)
        assert rc == 0, report
        assert report["samples"] == report["read"] == 1 and report["missing"] == report["unreadable"] == []


def test_check_incomplete_benchmark_without_subset(shared_data, capsys):
    rc, out, err = cli(capsys, "check", "--format", "kitti15", "--root", str(shared_data / "KITTI2015"))
    assert rc == 2 and out == ""
    assert err.count("\n") == 1 and err.startswith("orchestrate: error: dataset 'kitti15': incomplete benchmark")


def test_stats_json_on_real_kitti15(shared_data, capsys):
    pytest.importorskip("stereo.datasets.stats")
    rc, out, _ = cli(capsys, "stats", "--format", "kitti15", "--root", str(shared_data / "KITTI2015"), "--subset",
                     "--json")
    assert rc == 0
    stats = json.loads(out)
    raw = cv2.imread(str(shared_data / "KITTI2015" / "training" / "disp_occ_0" / "000046_10.png"),
                     cv2.IMREAD_UNCHANGED)
    gt = raw[raw > 0].astype(np.float64) / 256.0
    assert stats["format"] == "kitti15" and stats["samples"] == 1
    assert stats["resolutions"] == {"1242x375": 1}
    assert stats["valid_pixels"] == stats["nocc_pixels"] == gt.size == 55068
    d = stats["disparity"]
    assert d["min"] == pytest.approx(gt.min(), abs=1e-4) and d["max"] == pytest.approx(gt.max(), abs=1e-4)
    assert d["mean"] == pytest.approx(gt.mean(), abs=1e-3) and d["median"] == pytest.approx(np.median(gt), abs=1e-2)
    assert sum(stats["histogram"]["counts"]) == gt.size
    assert len(stats["histogram"]["edges"]) == len(stats["histogram"]["counts"]) + 1


def test_stats_json_on_middlebury2003_list(shared_data, tmp_path, capsys):
    pytest.importorskip("stereo.datasets.stats")
    teddy = shared_data / "Middlebury2003" / "teddy"
    listed = tmp_path / "teddy.txt"
    listed.write_text(f"{teddy / 'im2.png'} {teddy / 'im6.png'} {teddy / 'disp2.png'}\n")
    rc, out, _ = cli(capsys, "stats", "--format", "list", "--root", str(listed), "--decoder", "png8",
                     "--scale", "4", "--json")
    raw = cv2.imread(str(teddy / "disp2.png"), cv2.IMREAD_UNCHANGED)
    gt = raw[raw > 0] / 4.0
    stats = json.loads(out)
    assert rc == 0 and stats["valid_pixels"] == gt.size
    assert stats["disparity"]["mean"] == pytest.approx(gt.mean(), abs=1e-3)
    assert stats["disparity"]["max"] == pytest.approx(gt.max())


def test_stats_readable_summary_on_fixture(tmp_path, capsys):
    pytest.importorskip("stereo.datasets.stats")
    expected = write_sceneflow(tmp_path)
    rc, out, _ = cli(capsys, "stats", "--format", "sceneflow", "--root", str(tmp_path))
    assert rc == 0
    values = np.concatenate([e.disp[e.valid] for e in expected]).astype(np.float64)
    assert "2 samples" in out and "16x12 (2)" in out
    assert f"pixels with GT: {values.size}" in out
    assert f"mean {values.mean():.3f}" in out and f"max {values.max():.3f}" in out


def test_param_option_picks_the_dynamicreplica_variant(tmp_path, capsys):
    write_dynamicreplica(tmp_path)
    write_dynamicreplica_png100(tmp_path)
    rc, out, _ = cli(capsys, "check", "--format", "dynamicreplica", "--root", str(tmp_path), "--json")
    assert rc == 0 and json.loads(out)["samples"] == 1  # annotations exist: the official layout
    rc, out, _ = cli(capsys, "check", "--format", "dynamicreplica", "--root", str(tmp_path), "--json",
                     "--param", "variant=png100")
    report = json.loads(out)  # both sequences have images; only seqB was converted to disparity PNGs
    assert rc == 2 and report["samples"] == 2 and report["read"] == 1
    assert [m["sample"] for m in report["missing"]] == ["seqA/seqA_left-0000"]
    assert report["missing"][0]["path"].endswith("seqA_left/disparities/seqA_left-0000.png")
    rc, _, err = cli(capsys, "check", "--format", "dynamicreplica", "--root", str(tmp_path),
                     "--param", "variant=exr")
    assert rc == 2 and "params.variant must be annotations or png100" in err


def test_configured_dataset_by_name(shared_data, tmp_path, capsys):
    config = tmp_path / "experiments.yaml"
    config.write_text(f"""experiment: t
model: {{name: corr2d-l}}
pretrain:
  dataset: {{name: SF, format: sceneflow, root: {shared_data / 'SceneFlow'}}}
train:
  - {{name: Teddy, format: list, root: {shared_data / 'Middlebury2003' / 'teddy' / 'list.txt'}}}
benchmarks:
  - {{name: KITTI2015, format: kitti15, root: {shared_data / 'KITTI2015'}, benchmark: kitti15, options: {{subset: true}}}}
schedule:
  pretrain: {{iters: 1, batch_size: 1, lr: 1.0e-3, crop: [64, 64], checkpoint_every: 1}}
  finetune: {{iters: 1, batch_size: 1, lr: 1.0e-3, crop: [64, 64], checkpoint_every: 1}}
  mix: {{iters: 1, batch_size: 1, lr: 1.0e-3, crop: [64, 64], checkpoint_every: 1}}
""")
    rc = main(["--config", str(config), "datasets", "check", "KITTI2015", "--json"])
    report = json.loads(capsys.readouterr().out)
    assert rc == 0 and report["dataset"] == "KITTI2015" and report["read"] == 1
    rc = main(["--config", str(config), "datasets", "check", "SF", "--param", "subsets=[Monkaa]"])
    assert rc == 2 and "no samples found" in capsys.readouterr().err
