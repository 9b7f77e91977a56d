"""`synthesize` / `orchestrate synth`: the pseudo layout, read back by the loader, resizing, resume, kill-and-rerun."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from orchestrator.cli import main
from stereo.datasets import build_dataset
from stereo.errors import FormatError
from stereo.io import read_image
from stereo.pseudo.synth import SynthError, output_size, synthesize
from stereo.pseudo.warp import forward_warp

REPO = Path(__file__).resolve().parents[1]


def _scene(rng, h, w, square=True):
    """A smooth textured image and an inverse depth map (a slanted plane, optionally a near square)."""
    image = cv2.GaussianBlur(rng.integers(0, 256, (h, w, 3), dtype=np.uint8), (0, 0), 2)
    depth = np.tile(np.linspace(1.0, 3.0, h, dtype=np.float32)[:, None], (1, w))
    if square:
        depth[h // 4:h // 2, w // 3:w // 2] = 6.0
    return image, depth


def _collection(root: Path, n: int, h: int, w: int, seed: int = 0, square=True, suffix=".png"):
    images, depths = root / "images", root / "depth"
    images.mkdir(parents=True)
    depths.mkdir(parents=True)
    rng = np.random.default_rng(seed)
    truth = {}
    for i in range(n):
        image, depth = _scene(rng, h, w, square)
        cv2.imwrite(str(images / f"img{i:03d}{suffix}"), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(depths / f"img{i:03d}.png"), np.round(depth * 100).astype(np.uint16))
        truth[f"img{i:03d}"] = (image, depth)
    return images, depths, truth


def test_output_size_follows_the_paper_and_an_explicit_target():
    assert output_size(1000, 400, None) == ((1000, 400), False)          # big enough: kept
    assert output_size(500, 300, None) == ((768, 461), False)            # ×1.536: width 768, height ≥ 384
    assert output_size(320, 240, None) == ((768, 576), False)            # ×2.4
    assert output_size(832, 352, (832, 352)) == ((832, 352), False)
    assert output_size(1000, 400, (832, 352)) == ((880, 352), True)      # cover 832×352, then crop
    assert output_size(400, 300, (832, 352)) == ((832, 624), True)


def test_synthesised_pairs_read_back_through_the_pseudo_loader(tmp_path):
    images, depths, truth = _collection(tmp_path, 3, 48, 96, square=False)
    manifest = synthesize(images, depths, tmp_path / "out", fill="random", seed=4, width=96, height=48)
    assert manifest["complete"] and manifest["count"] == 3
    on_disk = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert on_disk["images"] == manifest["images"] and on_disk["params"]["seed"] == 4
    ds = build_dataset("pseudo", tmp_path / "out")
    assert [ds.files[i].name for i in range(len(ds))] == ["img000", "img001", "img002"]
    for i in range(3):
        sample = ds[i]
        image, depth = truth[sample["name"]]
        record = manifest["images"][sample["name"]]
        s = record["s"]
        assert 50 <= s <= 192 * 1.15 and record["resized"] is False
        # left: the PNG bytes were copied; disparity: s·D/max(D) (a smooth plane: sharpening keeps it)
        assert (tmp_path / "out" / "left" / f"{sample['name']}.png").read_bytes() == \
            (images / f"{sample['name']}.png").read_bytes()
        np.testing.assert_array_equal(sample["left"], image)
        stored_depth = np.round(depth * 100) / 100
        np.testing.assert_allclose(sample["disp"], s * stored_depth / stored_depth.max(), rtol=1e-5)
        assert sample["valid"].all() and (sample["nocc"] == sample["valid"]).all()
        # right: the forward warp wherever it left no hole; holes/ marks the rest (here: the right border band)
        warped, holes = forward_warp(image, sample["disp"])
        hole_png = cv2.imread(str(tmp_path / "out" / "holes" / f"{sample['name']}.png"), cv2.IMREAD_GRAYSCALE)
        np.testing.assert_array_equal(hole_png == 255, holes)
        assert set(np.unique(hole_png)) <= {0, 255}
        np.testing.assert_array_equal(sample["right"][~holes], warped[~holes])
        assert holes[:, -int(s * stored_depth[:, -1].min() / stored_depth.max()):].all()
        assert record["hole_fraction"] == pytest.approx(holes.mean(), abs=1e-6)


def test_synth_resizes_small_images_crops_to_a_target_and_reencodes_jpeg(tmp_path):
    images, depths, truth = _collection(tmp_path, 2, 60, 80, suffix=".jpg")
    m = synthesize(images, depths, tmp_path / "paper", fill="telea")
    # 80×60 → ×9.6 (width 768, height 576)
    for name, rec in m["images"].items():
        assert rec["input_size"] == [80, 60] and rec["size"] == [768, 576] and rec["resized"]
    ds = build_dataset("pseudo", tmp_path / "paper")
    sample = ds[0]
    assert sample["left"].shape == (576, 768, 3) and sample["disp"].shape == (576, 768)
    m2 = synthesize(images, depths, tmp_path / "target", fill="none", width=64, height=40)
    sample = build_dataset("pseudo", tmp_path / "target")[1]
    assert sample["left"].shape == (40, 64, 3)
    # 80×60 covers 64×40 at scale 0.8 (64×48), then 4 rows are cropped at the top and the bottom
    jpeg = read_image(images / "img001.jpg")
    expected = cv2.resize(jpeg, (64, 48), interpolation=cv2.INTER_AREA)[4:44]
    np.testing.assert_array_equal(sample["left"], expected)
    assert m2["params"]["width"] == 64 and m2["images"]["img001"]["size"] == [64, 40]


def test_a_foreground_square_leaves_filled_disocclusions(tmp_path):
    images, depths, _ = _collection(tmp_path, 2, 64, 128)
    for fill in ("none", "random"):
        synthesize(images, depths, tmp_path / fill, fill=fill, seed=1, width=128, height=64)
    holes = cv2.imread(str(tmp_path / "none" / "holes" / "img000.png"), cv2.IMREAD_GRAYSCALE) == 255
    # inside the square's rows, a strip right of the square is a hole as well as the border band
    rows = slice(64 // 4 + 2, 64 // 2 - 2)
    assert holes[rows, :-40].any() and not holes[:8, :-40].any()
    black = read_image(tmp_path / "none" / "right" / "img000.png")
    filled = read_image(tmp_path / "random" / "right" / "img000.png")
    assert (black[holes] == 0).all()
    np.testing.assert_array_equal(filled[~holes], black[~holes])
    assert (filled[holes] != 0).any()
    # same seed, same scale s, whatever the fill
    a = json.loads((tmp_path / "none" / "manifest.json").read_text())["images"]
    b = json.loads((tmp_path / "random" / "manifest.json").read_text())["images"]
    assert {k: v["s"] for k, v in a.items()} == {k: v["s"] for k, v in b.items()}
    assert b["img000"]["background"] == "img001"


def test_missing_or_mis_sized_depth_is_a_clear_error_and_exit_status_2(tmp_path, capsys):
    images, depths, _ = _collection(tmp_path, 2, 32, 48)
    (depths / "img001.png").unlink()
    with pytest.raises(FormatError, match="no depth map for image 'img001'"):
        synthesize(images, depths, tmp_path / "out")
    with pytest.raises(SynthError, match="no depth map for image 'img001'"):  # raised in a pool worker
        synthesize(images, depths, tmp_path / "out_pool", workers=2)
    cv2.imwrite(str(depths / "img001.png"), np.ones((10, 10), np.uint16))
    code = main(["synth", "--images", str(images), "--depth", str(depths), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2 and "img001.png" in err and "depth map is 10x10, image 'img001' is 48x32" in err
    code = main(["synth", "--images", str(images), "--depth", str(tmp_path / "nope"), "--out", str(tmp_path / "o2")])
    assert code == 2 and "depth folder does not exist" in capsys.readouterr().err


def test_rerun_skips_finished_images_and_refuses_other_parameters(tmp_path):
    images, depths, _ = _collection(tmp_path, 3, 32, 48)
    out = tmp_path / "out"
    synthesize(images, depths, out, seed=2, width=48, height=32)
    stamp = {p.name: p.stat().st_mtime_ns for p in (out / "right").iterdir()}
    (out / "right" / "img001.png").unlink()
    m = synthesize(images, depths, out, seed=2, width=48, height=32)
    assert m["complete"] and m["count"] == 3
    after = {p.name: p.stat().st_mtime_ns for p in (out / "right").iterdir()}
    assert after["img000.png"] == stamp["img000.png"] and after["img002.png"] == stamp["img002.png"]
    with pytest.raises(SynthError, match="seed: 2 → 3"):
        synthesize(images, depths, out, seed=3, width=48, height=32)


def _snapshot(out: Path) -> dict:
    files = {p.relative_to(out).as_posix(): p.read_bytes() for p in out.rglob("*")
             if p.is_file() and p.name != "manifest.json"}
    return {"files": files, "images": json.loads((out / "manifest.json").read_text())["images"]}


def test_killed_synth_reruns_to_the_output_of_an_uninterrupted_run(tmp_path):
    images, depths, _ = _collection(tmp_path, 30, 176, 320)
    reference = tmp_path / "reference"
    synthesize(images, depths, reference, seed=9, workers=1, width=320, height=176)

    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "orchestrator", "synth", "--images", str(images), "--depth", str(depths),
           "--out", str(out), "--seed", "9", "--workers", "2", "--width", "320", "--height", "176"]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        count = 0
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                count = json.loads((out / "manifest.json").read_text())["count"]
            except (OSError, ValueError, KeyError):
                count = 0
            if count >= 3:
                break
            time.sleep(0.02)
        assert proc.poll() is None, f"synth ended before it could be killed: {proc.stderr.read().decode()[-500:]}"
        os.killpg(proc.pid, signal.SIGKILL)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        proc.stderr.close()
    partial = json.loads((out / "manifest.json").read_text())
    assert 3 <= partial["count"] < 30 and not partial["complete"]
    # what a killed run leaves is readable: every listed sample decodes
    assert len(build_dataset("pseudo", out)) == partial["count"]

    rerun = subprocess.run(cmd + ["--json"], cwd=REPO, env=env, capture_output=True, timeout=120)
    assert rerun.returncode == 0, rerun.stderr.decode()[-800:]
    summary = json.loads(rerun.stdout)
    assert summary["complete"] and summary["images"] == 30
    assert not [p for p in out.rglob(".*") if p.is_file()], "temporary files left behind"
    assert _snapshot(out) == _snapshot(reference)


def test_stale_temporaries_are_removed_and_never_read_as_samples(tmp_path):
    from stereo.pseudo import layout

    images, depths, _ = _collection(tmp_path, 2, 32, 48)
    out = tmp_path / "out"
    synthesize(images, depths, out, width=48, height=32, fill="none")
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    stale = out / "right" / f".img000.tmp-{int(dead.stdout)}.png"
    live = out / "left" / f".img001.tmp-{os.getppid()}.png"  # a running writer's file (the parent's pid)
    for p in (stale, live):
        p.write_bytes(b"half a PNG")
    assert len(build_dataset("pseudo", out)) == 2  # hidden temporaries are not samples
    assert layout.remove_stale_temporaries(out) == 1
    assert not stale.exists() and live.exists()


def test_cli_command_fill_and_json_summary(tmp_path, capsys):
    images, depths, _ = _collection(tmp_path, 2, 32, 48)
    example = Path(__file__).with_name("fill_command_example.py")
    code = main(["synth", "--images", str(images), "--depth", str(depths), "--out", str(tmp_path / "out"),
                 "--width", "48", "--height", "32", "--seed", "5", "--json",
                 "--fill", "command", "--fill-command", sys.executable, str(example)])
    out = capsys.readouterr().out
    assert code == 0
    summary = json.loads(out)  # exactly one object on stdout
    assert summary["complete"] and summary["images"] == 2
    assert summary["params"]["fill_command"] == [sys.executable, str(example)]
    right = read_image(tmp_path / "out" / "right" / "img000.png")
    holes = cv2.imread(str(tmp_path / "out" / "holes" / "img000.png"), cv2.IMREAD_GRAYSCALE) == 255
    assert holes.any() and len({tuple(p) for p in right[holes]}) == 1  # the example paints one mean colour


def test_collection_fingerprint_changes_with_the_inputs_only(tmp_path):
    from stereo.pseudo.synth import SYNTH_KEYS, collection_fingerprint

    images, depths, _ = _collection(tmp_path, 2, 16, 24)
    first = collection_fingerprint(images, depths)
    assert collection_fingerprint(images, depths) == first
    np.save(depths / "img000.npy", np.ones((16, 24), np.float32))
    assert collection_fingerprint(images, depths) != first
    assert {"images_dir", "depth_dir", "depth_kind", "fill", "seed", "width", "height"} <= set(SYNTH_KEYS)
    assert "out_dir" not in SYNTH_KEYS and "progress" not in SYNTH_KEYS
