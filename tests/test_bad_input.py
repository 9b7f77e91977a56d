"""Every bad input of issue 2: a StereoError subclass from the library naming the dataset and the file; exit 2
and clear lines (no traceback) from the command line."""
from __future__ import annotations

import numpy as np
import pytest

from native_writers import write_kitti15, write_middlebury, write_vkitti2
from orchestrator.cli import main
from stereo.datasets import build_dataset
from stereo.errors import DatasetError, FormatError


def cli(capsys, *argv):
    rc = main(["datasets", *argv])
    out, err = capsys.readouterr()
    assert "Traceback" not in out + err
    return rc, out, err


def one_error_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("orchestrate: error: "), err
    return lines[0]


def test_missing_root(tmp_path, capsys):
    with pytest.raises(DatasetError, match=f"dataset 'kitti15': root {tmp_path / 'nope'} does not exist"):
        build_dataset("kitti15", tmp_path / "nope")
    rc, out, err = cli(capsys, "check", "--format", "kitti15", "--root", str(tmp_path / "nope"))
    assert rc == 2 and str(tmp_path / "nope") in one_error_line(err)


def test_empty_dataset(tmp_path, capsys):
    (tmp_path / "training" / "image_2").mkdir(parents=True)
    with pytest.raises(DatasetError, match="dataset 'my-kitti': no samples found under"):
        build_dataset("kitti15", tmp_path, name="my-kitti", subset=True)
    rc, _, err = cli(capsys, "check", "--format", "kitti15", "--root", str(tmp_path), "--subset")
    assert rc == 2 and "no samples found" in one_error_line(err)


def _check_unreadable(capsys, fmt, root, path, *extra):
    rc, out, _ = cli(capsys, "check", "--format", fmt, "--root", str(root), *extra)
    assert rc == 2
    bad = [line for line in out.splitlines() if line.startswith("unreadable: ")]
    assert len(bad) == 1 and str(path) in bad[0]
    assert "1 unreadable samples" in out
    return bad[0]


def test_missing_file(tmp_path, capsys):
    write_kitti15(tmp_path)
    gt = tmp_path / "training" / "disp_occ_0" / "000046_10.png"
    gt.unlink()
    with pytest.raises(FormatError, match=f"{gt}: file not found .*format 'kitti15', sample '000046_10'"):
        build_dataset("kitti15", tmp_path, subset=True)[0]
    rc, out, _ = cli(capsys, "check", "--format", "kitti15", "--root", str(tmp_path), "--subset")
    assert rc == 2 and f"missing: {gt} (sample 000046_10)" in out


def test_truncated_png(tmp_path, capsys):
    write_kitti15(tmp_path)
    left = tmp_path / "training" / "image_2" / "000046_10.png"
    left.write_bytes(left.read_bytes()[:60])
    with pytest.raises(FormatError, match=f"{left}: cannot be decoded .*sample '000046_10'"):
        build_dataset("kitti15", tmp_path, subset=True)[0]
    _check_unreadable(capsys, "kitti15", tmp_path, left, "--subset")


def test_non_image_png(tmp_path, capsys):
    write_kitti15(tmp_path)
    gt = tmp_path / "training" / "disp_occ_0" / "000046_10.png"
    gt.write_text("<html>not found</html>\n")
    with pytest.raises(FormatError, match=f"{gt}: cannot be decoded"):
        build_dataset("kitti15", tmp_path, subset=True)[0]
    _check_unreadable(capsys, "kitti15", tmp_path, gt, "--subset")


def test_bad_pfm_header(tmp_path, capsys):
    write_middlebury(tmp_path)
    gt = tmp_path / "MiddEval3" / "trainingH" / "Motorcycle" / "disp0GT.pfm"
    gt.write_bytes(b"P7\n16 12\n-1.0\n" + b"\0" * (16 * 12 * 4))
    with pytest.raises(FormatError, match=f"{gt}: bad PFM header .*format 'middlebury', sample 'Motorcycle'"):
        build_dataset("middlebury", tmp_path, subset=True)[0]
    _check_unreadable(capsys, "middlebury", tmp_path, gt, "--subset")


def test_depth_of_the_wrong_size(tmp_path, capsys):
    write_vkitti2(tmp_path)
    depth = tmp_path / "Scene01" / "clone" / "frames" / "depth" / "Camera_0" / "depth_00000.png"
    import cv2
    cv2.imwrite(str(depth), np.full((8, 8), 1000, np.uint16))
    with pytest.raises(FormatError, match=f"{depth}: ground truth is 8x8 but the left image rgb_00000.jpg is 16x12"):
        build_dataset("vkitti2", tmp_path)[0]
    line = _check_unreadable(capsys, "vkitti2", tmp_path, depth)
    assert "sample 'Scene01/clone/00000'" in line


def test_bad_options(tmp_path, capsys):
    write_middlebury(tmp_path)
    rc, _, err = cli(capsys, "check", "--format", "nonsense", "--root", str(tmp_path))
    assert rc == 2 and "unknown dataset format" in one_error_line(err)
    rc, _, err = cli(capsys, "check", "--format", "list", "--root", str(tmp_path))
    assert rc == 2 and "needs a decoder" in one_error_line(err)
