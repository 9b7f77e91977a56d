"""The procedural stereo renderer: exact disparity, exact occlusion, requested statistics, seedable."""
from __future__ import annotations

import numpy as np
import pytest

from stereo.datasets.synthetic import (DisparityDistribution, Layer, SceneError, SceneParams, Texture, render_layers,
                                       render_scene)


def _texture(kind: str, seed: int, scale: float = 5.0, detail: float = 0.3) -> Texture:
    rng = np.random.default_rng(seed)
    return Texture(kind=kind, colors=rng.uniform(20, 235, (2, 3)), scale=scale, angle=0.7, phase=0.3,
                   lattice=rng.random((16, 16)), detail=detail)


def _warp_right_to_left(right: np.ndarray, disp: np.ndarray) -> np.ndarray:
    """left_hat[y, x] = right[y, x - d] with linear interpolation (border clamped)."""
    h, w = disp.shape
    x_r = np.clip(np.arange(w)[None, :] - disp, 0, w - 1)
    x0 = np.floor(x_r).astype(int)
    x1 = np.minimum(x0 + 1, w - 1)
    f = (x_r - x0)[..., None]
    rows = np.arange(h)[:, None]
    return right[rows, x0].astype(float) * (1 - f) + right[rows, x1].astype(float) * f


def test_integer_disparities_warp_exactly_on_non_occluded_pixels():
    layers = [Layer("full", (3.0, 0.0, 0.0), _texture("noise", 1)),
              Layer("rect", (9.0, 0.0, 0.0), _texture("checker", 2), cx=30, cy=20, hw=12, hh=9, angle=0.3),
              Layer("ellipse", (6.0, 0.0, 0.0), _texture("stripes", 3), cx=70, cy=30, hw=14, hh=10)]
    scene = render_layers(layers, 48, 96)
    d = scene.disparity.astype(int)
    assert set(np.unique(d)) == {3, 6, 9}
    ys, xs = np.nonzero(scene.nocc)
    np.testing.assert_array_equal(scene.right[ys, xs - d[ys, xs]], scene.left[ys, xs])
    # the check has teeth: on occluded pixels the right image shows another surface
    yo, xo = np.nonzero(scene.occluded & (np.arange(96)[None, :] - d >= 0))
    assert len(yo) > 20
    mismatch = np.any(scene.right[yo, xo - d[yo, xo]] != scene.left[yo, xo], axis=1)
    assert mismatch.mean() > 0.9


def test_two_plane_occlusion_mask_matches_hand_computation():
    # background at d = 4, a full-height foreground strip x in 40..59 at d = 12, image 48x96
    layers = [Layer("full", (4.0, 0.0, 0.0), _texture("noise", 4)),
              Layer("rect", (12.0, 0.0, 0.0), _texture("checker", 5), cx=49.5, cy=24, hw=10, hh=100)]
    scene = render_layers(layers, 48, 96)
    expected = np.zeros((48, 96), bool)
    expected[:, 0:4] = True      # background whose match x - 4 leaves the right image
    expected[:, 32:40] = True    # background hidden behind the strip, which moved 12 - 4 = 8 px further left
    np.testing.assert_array_equal(scene.occluded, expected)
    assert (scene.disparity[:, 40:60] == 12).all() and (scene.disparity[:, :40] == 4).all()
    assert (scene.right_layer[:, 28:48] == 1).all() and (scene.right_layer[:, :28] == 0).all()
    np.testing.assert_array_equal(scene.out_of_frame, expected & (np.arange(96)[None, :] < 4))


def test_slanted_planes_warp_within_interpolation_error():
    params = SceneParams(disparity=DisparityDistribution(1.0, 30.0, 8.0, 6.0), height=64, width=128, slant=1.0,
                         textures={"gradient": 1, "noise": 1}, texture_scale=8.0, detail=0.0, noise=0.0)
    scene = render_scene(params, 11)
    d = scene.disparity
    assert np.abs(d - np.round(d)).max() > 0.1  # fractional disparities are present
    warped = _warp_right_to_left(scene.right, d)
    h, w = d.shape
    x_r = np.arange(w)[None, :] - d
    x0 = np.clip(np.floor(x_r).astype(int), 0, w - 1)
    x1 = np.clip(x0 + 1, 0, w - 1)
    rows = np.arange(h)[:, None]
    same = (scene.right_layer[rows, x0] == scene.layer) & (scene.right_layer[rows, x1] == scene.layer)
    keep = scene.nocc & same
    assert keep.mean() > 0.5
    err = np.abs(warped - scene.left.astype(float)).mean(axis=2)[keep]
    baseline = np.abs(scene.right.astype(float) - scene.left.astype(float)).mean(axis=2)[keep]
    assert err.mean() < 1.5 and err.mean() < 0.1 * baseline.mean()


def test_distribution_has_exact_moments():
    dist = DisparityDistribution(1.0, 60.0, 10.0, 9.5)
    np.testing.assert_allclose(dist.quantile([0.0, 0.5, 1.0]), [1.0, 9.5, 60.0])
    p = (np.arange(200_000) + 0.5) / 200_000
    assert abs(dist.quantile(p).mean() - 10.0) < 1e-3
    assert np.all(np.diff(dist.quantile(p)) >= 0)
    heavy = DisparityDistribution(0.5, 96.0, 43.8, 33.75)  # needs a bulky upper half (beta < 1)
    assert abs(heavy.quantile(p).mean() - 43.8) < 1e-3
    with pytest.raises(SceneError, match="median"):
        DisparityDistribution(0.0, 10.0, 9.9, 1.0)
    with pytest.raises(SceneError, match="min < median < max"):
        DisparityDistribution(5.0, 10.0, 6.0, 4.0)


def test_rendered_statistics_follow_the_requested_distribution():
    dist = DisparityDistribution(0.75, 96.0, 15.675, 12.0)
    params = SceneParams(disparity=dist, height=96, width=192, style="indoor", noise=0.0)
    values = []
    for i in range(16):
        scene = render_scene(params, [7, i])
        values.append(scene.disparity[scene.valid])
    v = np.concatenate(values)
    assert abs(v.mean() - 15.675) / 15.675 < 0.05
    assert abs(np.median(v) - 12.0) / 12.0 < 0.12
    assert v.min() >= 0.75 and v.max() <= 96.0 and v.max() > 50


def test_sparse_lidar_like_ground_truth():
    params = SceneParams(disparity=DisparityDistribution(1.0, 58.0, 10.0, 9.5), height=96, width=320,
                         style="outdoor", gt_density=0.25, gt_top=0.35)
    scene = render_scene(params, 3)
    top = int(round(0.35 * 96))
    assert not scene.valid[:top].any()
    assert 0.18 < scene.valid.mean() <= 0.26
    sky = scene.disparity == 0
    assert sky[0].all() and not (scene.valid & sky).any()  # the sky has no GT


def test_scenes_are_seeded():
    params = SceneParams(disparity=DisparityDistribution(0.5, 15.5, 3.4, 2.5), height=32, width=64, noise=1.0,
                         photometric=0.1, grey=True)
    a, b, c = render_scene(params, 5), render_scene(params, 5), render_scene(params, 6)
    np.testing.assert_array_equal(a.left, b.left)
    np.testing.assert_array_equal(a.right, b.right)
    np.testing.assert_array_equal(a.disparity, b.disparity)
    assert not np.array_equal(a.left, c.left)
    assert (a.left[..., 0] == a.left[..., 1]).all()  # grey images


def test_bad_scene_parameters_are_refused():
    with pytest.raises(SceneError, match="slope"):
        render_layers([Layer("full", (1.0, 1.0, 0.0), _texture("noise", 0))], 16, 16)
    with pytest.raises(SceneError, match="no layer"):
        render_layers([Layer("rect", (1.0, 0.0, 0.0), _texture("noise", 0), cx=4, cy=4, hw=2, hh=2)], 16, 16)
    with pytest.raises(SceneError, match="style"):
        SceneParams(disparity=DisparityDistribution(1, 10, 4, 3), style="underwater")
