"""Depth sources and depth → disparity: the scale rule, its 1 % tail, the metric variant, sharpening."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from stereo.errors import FormatError, StereoError
from stereo.io import write_pfm
from stereo.pseudo.depth import FolderDepth, TransformersDepth, read_depth
from stereo.pseudo.disparity import (ScaleRule, depth_to_disparity, disparity_from_inverse, disparity_from_metric,
                                     edge_mask, sharpen)


def test_scale_rule_range_and_one_percent_tail_over_many_seeds():
    rule = ScaleRule()
    draws = [rule.draw(np.random.default_rng(seed)) for seed in range(20000)]
    s = np.array([d[0] for d in draws])
    wide = np.array([d[1] for d in draws])
    assert ((s[~wide] >= 50) & (s[~wide] <= 192)).all()
    assert ((s[wide] >= 1.05 * 192) & (s[wide] <= 1.15 * 192)).all()
    # Binomial(20000, 0.01): mean 200, sd ≈ 14; 5 sd either side
    assert 130 <= wide.sum() <= 270
    # the usual branch is uniform: its quartiles sit at 85.5, 121, 156.5
    q = np.percentile(s[~wide], [25, 50, 75])
    np.testing.assert_allclose(q, [85.5, 121.0, 156.5], atol=3.0)


def test_inverse_depth_is_normalised_by_its_maximum_and_scaled_by_s():
    depth = np.array([[0.0, 1.0], [2.0, 4.0]], np.float32)
    disp, s = disparity_from_inverse(depth, np.random.default_rng(3))
    expected_s, _ = ScaleRule().draw(np.random.default_rng(3))
    assert s == pytest.approx(expected_s)
    np.testing.assert_allclose(disp, [[0, s / 4], [s / 2, s]], rtol=1e-6)


def test_negative_inverse_depth_is_shifted_to_zero_first():
    disp, s = disparity_from_inverse(np.array([[-1.0, 0.0, 1.0]], np.float32), np.random.default_rng(0))
    np.testing.assert_allclose(disp, [[0, s / 2, s]], rtol=1e-6)


def test_metric_depth_gives_s_at_the_nearest_point_and_inverse_proportion():
    z = np.array([[2.0, 4.0], [8.0, 0.0]], np.float32)  # 0: no depth
    disp, s = disparity_from_metric(z, np.random.default_rng(1))
    np.testing.assert_allclose(disp[0], [s, s / 2], rtol=1e-6)
    assert disp[1, 0] == pytest.approx(s / 4) and np.isnan(disp[1, 1])
    assert np.isnan(depth_to_disparity(z, "metric", np.random.default_rng(1))[0][1, 1])
    with pytest.raises(StereoError, match="depth kind"):
        depth_to_disparity(z, "log", np.random.default_rng(1))


def test_same_seed_same_disparity_other_seed_other_scale():
    depth = np.random.default_rng(0).random((8, 8)).astype(np.float32)
    a = disparity_from_inverse(depth, np.random.default_rng(11))
    b = disparity_from_inverse(depth, np.random.default_rng(11))
    c = disparity_from_inverse(depth, np.random.default_rng(12))
    np.testing.assert_array_equal(a[0], b[0])
    assert a[1] != c[1]


def test_sharpening_removes_the_flying_pixels_of_a_blurred_edge():
    # a step 20 → 80 px, blurred over a few columns: pixels more than 3 px off both surfaces are "flying"
    disp = np.full((20, 40), 20.0, np.float32)
    disp[:, 20:] = 80.0
    blurred = cv2.GaussianBlur(disp, (0, 0), 1.5)
    flying = (blurred > 23) & (blurred < 77)
    assert flying.sum() > 40
    edges = edge_mask(blurred)
    assert edges[flying].all()
    out = sharpen(blurred)
    # every removed pixel now carries a value of one side's surface; far-from-edge pixels are unchanged
    far_left, far_right = out[:, :14], out[:, 26:]
    np.testing.assert_allclose(far_left, 20.0, atol=1e-3)
    np.testing.assert_allclose(far_right, 80.0, atol=1e-3)
    assert ((out[edges] < 23) | (out[edges] > 77)).all()
    assert ((out < 23) | (out > 77)).all()  # no flying pixel is left anywhere
    # nearest valid value: each refill is the value of a kept pixel at the minimal distance (brute force)
    ys, xs = np.nonzero(~edges)
    for y, x in zip(*np.nonzero(edges)):
        dist = (ys - y) ** 2 + (xs - x) ** 2
        closest = blurred[ys[dist == dist.min()], xs[dist == dist.min()]]
        assert np.isclose(closest, out[y, x]).any()


def test_sharpening_keeps_continuous_slopes_up_to_the_threshold_and_refills_missing_depth():
    # a slope of 2.5 px/px (below 3) is a surface, not an edge; a jump of 10 px between two columns is an edge
    slope = np.tile(np.arange(50, dtype=np.float32) * 2.5, (10, 1))
    np.testing.assert_array_equal(sharpen(slope), slope)
    assert not edge_mask(slope).any()
    step = slope.copy()
    step[:, 25:] += 10.0
    edges = edge_mask(step)
    assert edges[:, 24:26].all() and edges.sum() == 20
    holey = slope.copy()
    holey[5, 20] = np.nan
    out = sharpen(holey)
    assert np.isfinite(out).all() and out[5, 20] in (slope[4, 20], slope[6, 20], slope[5, 19], slope[5, 21])


# --- depth files -----------------------------------------------------------------------------------------

def test_depth_files_of_each_type_are_read_and_scaled(tmp_path):
    depth = (np.arange(12, dtype=np.float32).reshape(3, 4) + 1) * 2.5
    np.save(tmp_path / "a.npy", depth)
    cv2.imwrite(str(tmp_path / "b.png"), np.round(depth * 100).astype(np.uint16))
    write_pfm(tmp_path / "c.pfm", depth)
    cv2.imwrite(str(tmp_path / "d.png"), np.round(depth * 256).astype(np.uint16))
    np.testing.assert_array_equal(read_depth(tmp_path / "a.npy"), depth)
    np.testing.assert_allclose(read_depth(tmp_path / "b.png"), depth, atol=1e-5)
    np.testing.assert_array_equal(read_depth(tmp_path / "c.pfm"), depth)
    np.testing.assert_allclose(read_depth(tmp_path / "d.png", png_scale=256), depth, atol=1e-5)
    with pytest.raises(FormatError, match="unknown depth file type"):
        read_depth(tmp_path / "e.exr")


def test_folder_depth_matches_by_name_and_rejects_missing_or_mis_sized_maps(tmp_path):
    (tmp_path / "sub").mkdir()
    np.save(tmp_path / "sub" / "x.npy", np.ones((3, 4), np.float32))
    source = FolderDepth(tmp_path)
    image = np.zeros((3, 4, 3), np.uint8)
    assert source("sub/x", image).shape == (3, 4)
    with pytest.raises(FormatError, match="depth map is 4x3, image 'sub/x' is 5x3"):
        source("sub/x", np.zeros((3, 5, 3), np.uint8))
    with pytest.raises(FormatError, match="no depth map for image 'y'"):
        source("y", image)
    with pytest.raises(FormatError, match="depth folder does not exist"):
        FolderDepth(tmp_path / "nope")


def test_transformers_depth_runs_a_local_random_weight_model(tmp_path):
    import importlib.util

    from conftest import require
    require(importlib.util.find_spec("transformers") is not None, "transformers (the `hf` extra)")
    import torch
    import transformers

    backbone = transformers.Dinov2Config(hidden_size=32, num_hidden_layers=4, num_attention_heads=2,
                                         intermediate_size=64, image_size=56, patch_size=14,
                                         out_features=["stage1", "stage2", "stage3", "stage4"],
                                         reshape_hidden_states=False)
    config = transformers.DepthAnythingConfig(backbone_config=backbone, reassemble_hidden_size=32,
                                              neck_hidden_sizes=[8, 16, 32, 32], fusion_hidden_size=16,
                                              head_hidden_size=8, patch_size=14)
    torch.manual_seed(0)
    model = transformers.DepthAnythingForDepthEstimation(config).eval()
    model.save_pretrained(tmp_path)
    processor = transformers.DPTImageProcessor(size={"height": 56, "width": 56}, keep_aspect_ratio=True,
                                               ensure_multiple_of=14)
    processor.save_pretrained(tmp_path)

    image = np.random.default_rng(0).integers(0, 256, (40, 70, 3), dtype=np.uint8)
    depth = TransformersDepth(tmp_path, device="cpu")("img", image)
    assert depth.shape == (40, 70) and depth.dtype == np.float32 and np.isfinite(depth).all()
    # the same network run by hand on the processor's input, resized to the image, gives the same map
    with torch.no_grad():
        pred = model(**processor(images=image, return_tensors="pt")).predicted_depth
    ref = torch.nn.functional.interpolate(pred[:, None], size=(40, 70), mode="bicubic", align_corners=False)
    np.testing.assert_allclose(depth, ref[0, 0].numpy(), rtol=1e-4, atol=1e-6 * float(ref.abs().max()))
    (tmp_path / "empty").mkdir()
    with pytest.raises(FormatError, match="not a loadable transformers"):
        TransformersDepth(tmp_path / "empty", device="cpu")

    # the model as the depth source of a whole synthesis (no depth folder)
    from stereo.datasets import build_dataset
    from stereo.pseudo.synth import synthesize

    images = tmp_path / "images"
    images.mkdir()
    cv2.imwrite(str(images / "a.png"), image[..., ::-1])
    manifest = synthesize(images, None, tmp_path / "out", depth_model=tmp_path, fill="none", width=70, height=40)
    sample = build_dataset("pseudo", tmp_path / "out")[0]
    s = manifest["images"]["a"]["s"]
    shifted = depth - depth.min() if depth.min() < 0 else depth
    assert sample["disp"].max() <= s * (1 + 1e-5) and manifest["params"]["depth_model"] == str(tmp_path)
    expected = s * shifted / shifted.max()  # the model's map, scaled; edge pixels were refilled by sharpening
    kept = ~edge_mask(expected)
    assert kept.mean() > 0.3
    np.testing.assert_allclose(sample["disp"][kept], expected[kept], rtol=1e-4, atol=1e-4)
