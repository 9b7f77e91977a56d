"""Forward warp: exact shifts, linear splatting, border band, z-order, and agreement with a plain-Python oracle."""
from __future__ import annotations

import numpy as np
import pytest

from stereo.errors import StereoError
from stereo.pseudo.warp import MIN_TAP_WEIGHT, forward_warp


def _ramp_image(h=6, w=20, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


@pytest.mark.parametrize("d", [0, 1, 3, 7])
def test_integer_disparity_is_an_exact_shift_with_a_d_wide_hole_band(d):
    img = _ramp_image()
    right, holes = forward_warp(img, np.full(img.shape[:2], d, np.float32))
    w = img.shape[1]
    # right(x) = left(x + d) for x < W - d; the last d columns are holes
    np.testing.assert_array_equal(right[:, :w - d], img[:, d:])
    expected_holes = np.zeros(img.shape[:2], bool)
    expected_holes[:, w - d:] = True
    np.testing.assert_array_equal(holes, expected_holes)
    assert (right[holes] == 0).all()


@pytest.mark.parametrize("d", [0.25, 2.5, 4.75])
def test_fractional_disparity_is_the_linear_interpolation(d):
    img = _ramp_image(seed=1)
    right, holes = forward_warp(img, np.full(img.shape[:2], d, np.float32))
    w = img.shape[1]
    k, f = int(np.floor(d)), d - np.floor(d)
    # target x samples the left image at x + d: (1 - f)·L[x + k] + f·L[x + k + 1], wherever both exist
    interior = w - k - 1
    expected = (1 - f) * img[:, k:k + interior].astype(float) + f * img[:, k + 1:k + 1 + interior]
    assert np.abs(right[:, :interior].astype(float) - expected).max() <= 0.5 + 1e-6
    # column W-k-1 only gets the tap of the last left pixel (normalised: its colour); columns >= W-k are holes
    np.testing.assert_array_equal(right[:, interior], img[:, w - 1])
    assert holes[:, w - k:].all() and not holes[:, :w - k].any()


def test_near_square_wins_and_leaves_a_disoccluded_strip_of_the_expected_width():
    h, w = 30, 60
    img = np.zeros((h, w, 3), np.uint8)
    img[..., 0] = 50                      # far plane: red 50
    img[10:20, 20:30] = (200, 10, 10)     # near square
    disp = np.full((h, w), 2.0, np.float32)
    disp[10:20, 20:30] = 8.0
    right, holes = forward_warp(img, disp)
    # the square (left cols 20..29) lands on cols 12..21 and covers the plane there
    assert (right[10:20, 12:22] == (200, 10, 10)).all()
    # right of the square: plane pixels of left cols 30.. land at 28..; cols 22..27 receive nothing
    assert holes[10:20, 22:28].all()
    assert not holes[10:20, :22].any() and not holes[10:20, 28:w - 2].any()
    assert (right[10:20, 28:w - 2, 0] == 50).all()
    # rows without the square: only the 2-column border band
    assert holes[:10, w - 2:].all() and not holes[:10, :w - 2].any()


def test_the_nearer_pixel_wins_whatever_the_order():
    # two left pixels reach target 0: x=1 with d=1 (far) and x=5 with d=5 (near); the near one must win
    img = np.zeros((1, 8, 3), np.uint8)
    img[0, 1] = (10, 10, 10)
    img[0, 5] = (250, 250, 250)
    disp = np.zeros((1, 8), np.float32)
    disp[0, 1], disp[0, 5] = 1.0, 5.0
    right, _ = forward_warp(img, disp)
    assert tuple(right[0, 0]) == (250, 250, 250)
    img2 = img.copy()
    img2[0, 1], img2[0, 5] = (250, 250, 250), (10, 10, 10)
    right2, _ = forward_warp(img2, disp)
    assert tuple(right2[0, 0]) == (10, 10, 10)


def test_off_image_and_non_finite_disparities_do_not_project():
    img = _ramp_image(1, 10)
    disp = np.zeros((1, 10), np.float32)
    disp[0, 2] = 5.0  # lands at -3: dropped
    disp[0, 7] = np.nan
    disp[0, 8] = -1.0
    right, holes = forward_warp(img, disp)
    assert holes[0, 2] and holes[0, 7] and holes[0, 8]
    assert holes.sum() == 3


def _oracle(image, disp, tol=1.0):
    """The documented rule written out pixel by pixel (slow, obvious)."""
    h, w, c = image.shape
    out = np.zeros((h, w, c), np.float64)
    holes = np.ones((h, w), bool)
    for y in range(h):
        taps = []  # (target, weight, disparity, x)
        for x in range(w):
            d = float(disp[y, x])
            if not np.isfinite(d) or d < 0:
                continue
            t = x - d
            lo = int(np.floor(t))
            for col, wt in ((lo, 1 - (t - lo)), (lo + 1, t - lo)):
                if 0 <= col < w and wt >= MIN_TAP_WEIGHT:
                    taps.append((col, wt, d, x))
        for col in range(w):
            mine = [tp for tp in taps if tp[0] == col]
            if not mine:
                continue
            zmax = max(tp[2] for tp in mine)
            keep = [tp for tp in mine if tp[2] >= zmax - tol]
            total = sum(tp[1] for tp in keep)
            out[y, col] = sum(tp[1] * image[y, tp[3]].astype(float) for tp in keep) / total
            holes[y, col] = False
    return out, holes


def test_agrees_with_a_pixel_by_pixel_oracle_on_random_scenes():
    rng = np.random.default_rng(7)
    for _ in range(5):
        img = rng.integers(0, 256, (4, 24, 3), dtype=np.uint8)
        disp = rng.uniform(0, 9, (4, 24)).astype(np.float32)
        integer = rng.random((4, 24)) < 0.3
        disp[integer] = np.round(disp[integer])  # exercise single-tap (integer) targets too
        right, holes = forward_warp(img, disp)
        expected, expected_holes = _oracle(img, disp)
        np.testing.assert_array_equal(holes, expected_holes)
        assert np.abs(right[~holes].astype(float) - expected[~holes]).max() <= 0.5 + 1e-4


def test_mismatched_sizes_are_a_clear_error():
    with pytest.raises(StereoError, match="disparity is 5x4, image is 6x4"):
        forward_warp(np.zeros((4, 6, 3), np.uint8), np.zeros((4, 5), np.float32))


@pytest.mark.shared_data
def test_warping_a_real_left_view_by_its_gt_reproduces_the_real_right_view(shared_data):
    from stereo.io import read_image, read_pfm

    root = shared_data / "SceneFlow" / "FlyingThings3D"
    left = read_image(root / "frames_cleanpass/TEST/A/0032/left/0006.png")
    right = read_image(root / "frames_cleanpass/TEST/A/0032/right/0006.png")
    disp = read_pfm(root / "disparity/TEST/A/0032/left/0006.pfm")
    warped, holes = forward_warp(left, disp)
    seen = ~holes
    error = np.abs(warped[seen].astype(float) - right[seen]).mean()
    baseline = np.abs(left[seen].astype(float) - right[seen]).mean()  # zero disparity
    assert error < 0.15 * baseline  # measured: 0.07
    assert 0.01 < holes.mean() < 0.3  # disocclusions and the border band, not a failed warp
