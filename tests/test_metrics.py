"""Metrics against hand-computed cases and against an independent numpy formulation."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from stereo.metrics import ErrorCounts, aggregate, bad, d1, epe, error_counts, image_metrics


def _hand_case():
    # gt 0 = no GT (masked out); errors at the scored pixels: 3, 4, 0.5, 4, 1
    gt = np.array([[10.0, 100.0, 50.0], [20.0, 0.0, 5.0]], np.float32)
    pred = np.array([[13.0, 104.0, 50.5], [24.0, 99.0, 6.0]], np.float32)
    return pred, gt, gt > 0


def test_hand_computed_case_with_strict_thresholds_and_the_5_percent_term():
    pred, gt, mask = _hand_case()
    m = image_metrics(pred, gt, mask)
    assert m["valid_pixels"] == 5
    assert m["epe"] == pytest.approx(12.5 / 5)
    assert m["bad1"] == pytest.approx(60.0)   # 3, 4, 4 (1.0 is not > 1)
    assert m["bad2"] == pytest.approx(60.0)   # 3, 4, 4
    assert m["bad3"] == pytest.approx(40.0)   # 4, 4 (3.0 is not > 3)
    assert m["d1"] == pytest.approx(20.0)     # only 20 -> 24 (20 %); 100 -> 104 is 4 % < 5 %


def test_d1_needs_strictly_more_than_5_percent():
    gt = np.full((1, 3), 100.0, np.float32)
    pred = np.array([[105.0, 105.5, 95.0]], np.float32)   # 5 % exactly, 5.5 %, 5 % below
    ones = np.ones_like(gt, bool)
    assert error_counts(pred, gt, ones).d1 == 1
    assert d1(pred, gt, ones) == pytest.approx(100 / 3)


def test_mask_and_disparity_range_are_exclusive_bounds():
    gt = np.array([[0.0, 0.5, 191.9, 192.0, 250.0]], np.float32)
    pred = gt + 10
    mask = np.ones_like(gt, bool)
    assert error_counts(pred, gt, mask, 0.0, 192.0).pixels == 2       # 0 and 192 excluded
    assert error_counts(pred, gt, mask, None, None).pixels == 5
    mask[0, 1] = False
    assert error_counts(pred, gt, mask, 0.0, 192.0).pixels == 1


def test_image_without_scored_pixel_is_nan_and_left_out_of_the_mean():
    pred, gt, mask = _hand_case()
    empty = image_metrics(pred, gt, np.zeros_like(mask))
    assert empty["valid_pixels"] == 0 and all(math.isnan(empty[k]) for k in ("epe", "d1", "bad1", "bad2", "bad3"))
    full = error_counts(pred, gt, mask)
    agg = aggregate([full, error_counts(pred, gt, np.zeros_like(mask))], "per-image")
    assert agg.empty_images == 1 and agg.images == 2
    assert agg.metrics["bad1"] == pytest.approx(60.0)   # not (60 + 0) / 2
    none = aggregate([ErrorCounts()], "per-image")
    assert none.empty_images == 1 and math.isnan(none.metrics["d1"])


def test_pooled_and_per_image_averaging_differ():
    # image A: 1 scored pixel, wrong by 5 px; image B: 3 scored pixels, exact
    a = error_counts(np.array([[15.0]], np.float32), np.array([[10.0]], np.float32), np.array([[True]]))
    gt_b = np.array([[10.0, 20.0, 30.0]], np.float32)
    b = error_counts(gt_b.copy(), gt_b, np.ones_like(gt_b, bool))
    per_image = aggregate([a, b], "per-image").metrics
    pooled = aggregate([a, b], "pooled").metrics
    assert per_image["bad3"] == pytest.approx(50.0) and pooled["bad3"] == pytest.approx(25.0)
    assert per_image["epe"] == pytest.approx(2.5) and pooled["epe"] == pytest.approx(1.25)
    with pytest.raises(ValueError):
        aggregate([a], "median")


def test_non_finite_prediction_counts_as_an_error_above_every_threshold():
    gt = np.array([[10.0, 10.0, 10.0]], np.float32)
    pred = np.array([[np.nan, np.inf, 10.0]], np.float32)
    c = error_counts(pred, gt, np.ones_like(gt, bool))
    assert (c.pixels, c.bad1, c.bad2, c.bad3, c.d1) == (3, 2, 2, 2, 2)
    assert math.isinf(c.rates()["epe"])


def _reference(pred, gt, mask, lo, hi):
    """The metric definitions written directly in float64 numpy (the second method)."""
    scored = mask & (gt > lo) & (gt < hi)
    e = np.abs(pred.astype(np.float64) - gt.astype(np.float64))[scored]
    g = gt.astype(np.float64)[scored]
    return scored.sum(), e.sum(), ((e > 3) & (e / g > 0.05)).sum(), (e > 1).sum(), (e > 2).sum(), (e > 3).sum()


def test_random_images_match_an_independent_numpy_computation():
    rng = np.random.default_rng(7)
    for shape in [(37, 53), (375, 1242), (1, 1)]:
        gt = rng.uniform(-5, 250, shape).astype(np.float32)
        pred = (gt + rng.normal(0, 4, shape)).astype(np.float32)
        mask = rng.random(shape) < 0.6
        n, s, dd, b1, b2, b3 = _reference(pred, gt, mask, 0.0, 192.0)
        c = error_counts(pred, gt, mask, 0.0, 192.0)
        assert (c.pixels, c.d1, c.bad1, c.bad2, c.bad3) == (n, dd, b1, b2, b3)
        assert c.abs_error_sum == pytest.approx(s, rel=1e-5)


def test_cropped_views_and_torch_tensors_score_exactly_like_contiguous_arrays():
    rng = np.random.default_rng(3)
    gt = rng.uniform(0, 100, (50, 70)).astype(np.float32)
    padded = np.zeros((64, 96), np.float32)
    padded[14:, 5:75] = gt + rng.normal(0, 3, gt.shape).astype(np.float32)
    view = padded[14:, 5:75]
    assert not view.flags.c_contiguous
    mask = rng.random(gt.shape) < 0.5
    expected = error_counts(np.ascontiguousarray(view), gt, mask)
    assert error_counts(view, gt, mask) == expected                                   # bit for bit
    assert error_counts(torch.from_numpy(padded)[None, None, 14:, 5:75], torch.from_numpy(gt),
                        torch.from_numpy(mask)) == expected
    assert error_counts(padded[14::1, 5:75:1].T.T, gt, mask) == expected
    assert error_counts(np.asfortranarray(view), gt, mask) == expected


def test_single_metric_functions():
    pred, gt, mask = _hand_case()
    assert epe(pred, gt, mask) == pytest.approx(2.5)
    assert [bad(pred, gt, mask, t) for t in (1, 2, 3)] == pytest.approx([60.0, 60.0, 40.0])
    with pytest.raises(ValueError):
        bad(pred, gt, mask, 4)
    with pytest.raises(ValueError):
        error_counts(pred[:, :2], gt, mask)
