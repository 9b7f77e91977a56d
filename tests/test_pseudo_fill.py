"""Hole filling: only hole pixels change; colour transfer; OpenCV inpainting; an external command and its failures."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from stereo.pseudo.fill import FillError, colour_transfer, fill_holes

EXAMPLE = Path(__file__).with_name("fill_command_example.py")


@pytest.fixture()
def scene():
    rng = np.random.default_rng(5)
    image = rng.integers(60, 190, (24, 40, 3), dtype=np.uint8)
    holes = np.zeros((24, 40), bool)
    holes[:, 34:] = True        # border band
    holes[8:16, 10:14] = True   # a disocclusion
    image[holes] = 0
    return image, holes


def test_random_fill_changes_only_hole_pixels_with_colour_matched_background(scene):
    image, holes = scene
    rng = np.random.default_rng(1)
    background = rng.normal(200, 15, (30, 50, 3)).clip(0, 255).astype(np.uint8)  # other size and colours
    out = fill_holes(image, holes, "random", background=background)
    np.testing.assert_array_equal(out[~holes], image[~holes])
    assert not np.array_equal(out[holes], image[holes])
    # the whole transferred background has the per-channel mean of the image's non-hole pixels
    matched = colour_transfer(background, image, ~holes)
    np.testing.assert_allclose(matched.reshape(-1, 3).mean(0), image[~holes].mean(0), atol=1.0)
    np.testing.assert_allclose(matched.reshape(-1, 3).std(0), image[~holes].std(0), rtol=0.05)


def test_colour_transfer_by_hand():
    source = np.array([[[0, 10, 20], [2, 30, 20]]], np.uint8)   # means 1, 20, 20; stds 1, 10, 0
    target = np.array([[[100, 50, 7], [110, 70, 9]]], np.uint8)  # means 105, 60, 8; stds 5, 10, 1
    out = colour_transfer(source, target)
    np.testing.assert_allclose(out[0, :, 0], [100, 110])
    np.testing.assert_allclose(out[0, :, 1], [50, 70])
    np.testing.assert_allclose(out[0, :, 2], [8, 8])  # a flat source channel takes the target mean


@pytest.mark.parametrize("method", ["telea", "ns"])
def test_inpainting_changes_only_holes_and_continues_a_flat_colour(method):
    image = np.full((20, 30, 3), (40, 120, 200), np.uint8)
    holes = np.zeros((20, 30), bool)
    holes[5:12, 8:15] = True
    image[holes] = 0
    out = fill_holes(image, holes, method)
    np.testing.assert_array_equal(out[~holes], image[~holes])
    assert np.abs(out[holes].astype(int) - (40, 120, 200)).max() <= 2


def test_none_leaves_the_holes_black(scene):
    image, holes = scene
    out = fill_holes(image, holes, "none")
    np.testing.assert_array_equal(out, image)
    assert (out[holes] == 0).all()


def test_command_fill_runs_the_program_and_takes_only_hole_pixels(scene):
    image, holes = scene
    out = fill_holes(image, holes, "command", command=[sys.executable, str(EXAMPLE)])
    np.testing.assert_array_equal(out[~holes], image[~holes])
    expected = np.round(image[~holes].mean(axis=0))
    assert np.abs(out[holes].astype(float) - expected).max() <= 1.0
    # placeholders put the paths where the program wants them
    out2 = fill_holes(image, holes, "command", command=[sys.executable, str(EXAMPLE), "{image}", "{mask}", "{output}"])
    np.testing.assert_array_equal(out, out2)


def test_failing_command_is_a_clear_error_with_its_stderr(scene):
    image, holes = scene
    with pytest.raises(FillError, match=r"exit status 3: fill_command_example: model weights not found"):
        fill_holes(image, holes, "command", command=[sys.executable, str(EXAMPLE), "--fail"], name="img7")
    with pytest.raises(FillError, match="wrote no output for image 'img7'"):
        fill_holes(image, holes, "command", name="img7",
                   command=[sys.executable, "-c", "import sys; print('oops', file=sys.stderr)"])
    with pytest.raises(FillError, match="fill command not found"):
        fill_holes(image, holes, "command", command=["/nonexistent/inpainter"])


def test_random_without_a_background_and_unknown_methods_are_errors(scene):
    image, holes = scene
    with pytest.raises(FillError, match="needs another image"):
        fill_holes(image, holes, "random")
    with pytest.raises(FillError, match="unknown fill method 'magic'"):
        fill_holes(image, holes, "magic")
