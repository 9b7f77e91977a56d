"""Training augmentation: crop/pad geometry, jitter maths and symmetry, right-only erasing, determinism."""
from __future__ import annotations

import colorsys

import cv2
import numpy as np
import pytest

from stereo import transforms
from stereo.errors import StereoError
from stereo.transforms import (
    ColorJitter,
    Compose,
    RandomCrop,
    RandomErase,
    apply_jitter,
    build_train_transform,
    collate,
    rotate_hue,
)


def ramp_sample(h: int, w: int) -> dict:
    """A sample whose every pixel tells where it came from: disp = x + 1000*y (> 0), images encode x and y."""
    y, x = np.mgrid[0:h, 0:w]
    disp = (x + 1000 * y + 1).astype(np.float32)
    left = np.stack([x % 256, y % 256, (x // 256) + 16 * (y // 256)], axis=-1).astype(np.uint8)
    right = (255 - left).astype(np.uint8)
    valid = (x + y) % 3 != 0
    nocc = valid & (x % 2 == 0)
    return {"left": left, "right": right, "disp": np.where(valid, disp, 0).astype(np.float32),
            "valid": valid, "nocc": nocc, "name": "ramp", "source": "test", "index": 0}


def where_from(disp_value: float) -> tuple[int, int]:
    v = int(disp_value) - 1
    return v // 1000, v % 1000


def test_crop_picks_one_window_for_every_array():
    s = ramp_sample(60, 90)
    full_disp = (np.mgrid[0:60, 0:90][1] + 1000 * np.mgrid[0:60, 0:90][0] + 1).astype(np.float32)
    for seed in range(20):
        out = RandomCrop((20, 30))(s, np.random.default_rng(seed))
        assert out["left"].shape == (20, 30, 3) and out["disp"].shape == (20, 30)
        # Find the window from the left image's coordinate code, then check every array against it.
        y0, x0 = int(out["left"][0, 0, 1]), int(out["left"][0, 0, 0])
        win = (slice(y0, y0 + 20), slice(x0, x0 + 30))
        np.testing.assert_array_equal(out["left"], s["left"][win])
        np.testing.assert_array_equal(out["right"], s["right"][win])
        np.testing.assert_array_equal(out["valid"], s["valid"][win])
        np.testing.assert_array_equal(out["nocc"], s["nocc"][win])
        np.testing.assert_array_equal(out["disp"], np.where(s["valid"][win], full_disp[win], 0))
        assert out["name"] == "ramp" and out["source"] == "test"


def test_crop_offsets_cover_the_whole_range():
    s = ramp_sample(12, 15)
    seen = {(int(o["left"][0, 0, 1]), int(o["left"][0, 0, 0]))
            for o in (RandomCrop((10, 10))(s, np.random.default_rng(k)) for k in range(300))}
    assert seen == {(y, x) for y in range(3) for x in range(6)}


def test_crop_pads_smaller_images_with_invalid_ground_truth():
    s = ramp_sample(40, 50)
    for seed in range(10):
        out = RandomCrop((64, 80))(s, np.random.default_rng(seed))
        assert out["left"].shape == (64, 80, 3) and out["valid"].dtype == np.bool_
        assert out["disp"].dtype == np.float32
        # The original sits somewhere inside: locate it from the disparity of pixel (0, 0) of the original.
        ys, xs = np.nonzero(out["disp"] == 1001)  # original pixel (1, 0) is valid (1 + 0) % 3 != 0
        top, left = ys[0] - 1, xs[0]
        inside = (slice(top, top + 40), slice(left, left + 50))
        np.testing.assert_array_equal(out["disp"][inside], s["disp"])
        np.testing.assert_array_equal(out["valid"][inside], s["valid"])
        np.testing.assert_array_equal(out["nocc"][inside], s["nocc"])
        np.testing.assert_array_equal(out["left"][inside], s["left"])
        outside = np.ones((64, 80), bool)
        outside[inside] = False
        assert outside.sum() == 64 * 80 - 40 * 50
        assert not out["valid"][outside].any() and not out["nocc"][outside].any()
        assert (out["disp"][outside] == 0).all()
        # Images are edge-replicated: every padded pixel equals the nearest original pixel.
        yy, xx = np.mgrid[0:64, 0:80]
        nearest = s["right"][np.clip(yy - top, 0, 39), np.clip(xx - left, 0, 49)]
        np.testing.assert_array_equal(out["right"], nearest)


def test_crop_pads_one_axis_and_crops_the_other():
    s = ramp_sample(30, 100)
    out = RandomCrop((50, 40))(s, np.random.default_rng(3))
    assert out["disp"].shape == (50, 40)
    rows_with_gt = np.nonzero(out["valid"].any(axis=1))[0]
    assert len(rows_with_gt) == 30 and rows_with_gt[-1] - rows_with_gt[0] == 29
    assert out["valid"].any(axis=0).all()  # width was cropped: every column holds original pixels


def test_crop_size_must_be_positive():
    with pytest.raises(StereoError, match="crop size"):
        RandomCrop((0, 10))


def solid_pair(rgb_left, rgb_right, h=8, w=8) -> dict:
    s = ramp_sample(h, w)
    s["left"] = np.broadcast_to(np.array(rgb_left, np.uint8), (h, w, 3)).copy()
    s["right"] = np.broadcast_to(np.array(rgb_right, np.uint8), (h, w, 3)).copy()
    return s


def test_brightness_multiplies_and_saturates():
    img = np.random.default_rng(0).integers(0, 256, (6, 7, 3), dtype=np.uint8)
    params = {"order": [0], "brightness": 1.3, "contrast": 1.0, "saturation": 1.0, "hue": 0.0}
    (out,) = apply_jitter([img], params)
    expected = np.clip(np.round(img.astype(np.float64) * 1.3), 0, 255)
    assert np.abs(out.astype(int) - expected).max() <= 1  # OpenCV rounds half to even
    assert (out[img >= 197] == 255).all()


def test_contrast_zero_gives_the_pooled_mean_grey_on_both_images():
    left = np.full((4, 4, 3), (200, 100, 50), np.uint8)
    right = np.full((4, 4, 3), (20, 40, 60), np.uint8)
    params = {"order": [1], "brightness": 1.0, "contrast": 0.0, "saturation": 1.0, "hue": 0.0}
    out_l, out_r = apply_jitter([left, right], params)
    grey = lambda c: 0.2989 * c[0] + 0.587 * c[1] + 0.114 * c[2]
    pooled = (grey((200, 100, 50)) + grey((20, 40, 60))) / 2
    assert (out_l == round(pooled)).all() and (out_r == round(pooled)).all()


def test_saturation_zero_gives_grey():
    img = np.random.default_rng(1).integers(0, 256, (5, 5, 3), dtype=np.uint8)
    params = {"order": [2], "brightness": 1.0, "contrast": 1.0, "saturation": 0.0, "hue": 0.0}
    (out,) = apply_jitter([img], params)
    grey = img.astype(np.float64) @ np.array([0.2989, 0.587, 0.114])
    for c in range(3):
        assert np.abs(out[..., c] - grey).max() <= 0.51 + 1e-6


def test_hue_rotation_matches_colorsys():
    img = np.random.default_rng(2).integers(0, 256, (6, 6, 3), dtype=np.uint8)
    for shift in (0.1, -0.159, 0.45):
        params = {"order": [3], "brightness": 1.0, "contrast": 1.0, "saturation": 1.0, "hue": shift}
        (out,) = apply_jitter([img], params)
        for (r, g, b), got in zip(img.reshape(-1, 3) / 255.0, out.reshape(-1, 3)):
            h, s, v = colorsys.rgb_to_hsv(r, g, b)
            want = np.array(colorsys.hsv_to_rgb((h + shift) % 1.0, s, v)) * 255
            assert np.abs(got - want).max() <= 0.51 + 1e-3
    red = np.full((2, 2, 3), (255, 0, 0), np.uint8)
    (green,) = apply_jitter([red], {"order": [3], "brightness": 1, "contrast": 1, "saturation": 1, "hue": 1 / 3})
    assert (green == (0, 255, 0)).all()


def test_banded_hue_rotation_equals_the_whole_image_rotation():
    img = np.random.default_rng(6).integers(0, 256, (70, 9, 3), dtype=np.uint8)  # 70 rows: a partial last band
    want = np.array([[np.array(colorsys.hsv_to_rgb((h + 0.05) % 1.0, s, v)) * 255
                      for h, s, v in (colorsys.rgb_to_hsv(*(px / 255.0)) for px in row)] for row in img])
    out = rotate_hue(img, 0.05 * 360.0)
    assert np.abs(out - want).max() <= 0.51 + 1e-3
    inplace = img.copy()
    rotate_hue(inplace, 0.05 * 360.0, dst=inplace)
    np.testing.assert_array_equal(inplace, out)


def opencv_hue_round_trip(img, degrees, dst=None):
    """`rotate_hue` as it was written before the compiled kernel: OpenCV's float RGB->HSV, the shift added,
    float HSV->RGB, convertScaleAbs (the reference the kernel must reproduce bit for bit)."""
    f = cv2.cvtColor(img.astype(np.float32), cv2.COLOR_RGB2HSV)
    cv2.add(f, (float(degrees), 0.0, 0.0, 0.0), dst=f)
    out = cv2.convertScaleAbs(cv2.cvtColor(f, cv2.COLOR_HSV2RGB))
    if dst is None:
        return out
    dst[...] = out
    return dst


def test_compiled_hue_rotation_equals_opencvs_float_round_trip():
    """Bit-equal to OpenCV on every colour of a 64-level grid and on random images, for shifts up to the
    recipe's +-0.159 turns (negative ones included: their unwrapped hues), at widths from the scalar path's up,
    into new arrays, into a window of a larger image and in place."""
    cv2.setNumThreads(1)
    levels = np.arange(0, 256, 4, dtype=np.uint8)
    grid = np.stack(np.meshgrid(levels, levels, levels, indexing="ij"), axis=-1).reshape(-1, 3)
    grid = np.concatenate([grid, np.random.default_rng(0).integers(0, 256, (8 * 1242 - len(grid) % 1242, 3),
                                                                   dtype=np.uint8)])
    images = [grid.reshape(-1, 1242, 3)]
    rng = np.random.default_rng(1)
    images += [rng.integers(0, 256, (5, w, 3), dtype=np.uint8) for w in (1, 7, 15, 16, 17, 31, 64, 100, 641)]
    shifts = [0.0, 57.24, -57.24, 30.0, -30.0, 1e-4, -1e-4] + list(rng.uniform(-57.24, 57.24, 6))
    for img in images:
        h, w = img.shape[:2]
        for shift in shifts:
            want = opencv_hue_round_trip(img, shift)
            np.testing.assert_array_equal(rotate_hue(img, shift), want, err_msg=f"width {w}, shift {shift}")
            canvas = rng.integers(0, 256, (h + 3, w + 9, 3), dtype=np.uint8)
            window = canvas[1:1 + h, 4:4 + w]
            window[...] = img
            np.testing.assert_array_equal(rotate_hue(window, shift), want)
            before = canvas.copy()
            assert rotate_hue(window, shift, dst=window) is window
            np.testing.assert_array_equal(window, want)
            window[...] = img
            np.testing.assert_array_equal(canvas, before)  # nothing outside the window was written


def test_augmentation_with_the_compiled_hue_equals_it_with_opencvs_round_trip(monkeypatch):
    """The training transform's outputs for 120 seeds (every branch: orders, asymmetric, erase in and out of
    view, crop) are the same bits with `rotate_hue` replaced by OpenCV's round trip."""
    cv2.setNumThreads(1)
    rng = np.random.default_rng(2)
    smooth = cv2.resize(rng.random((12, 40, 3), dtype=np.float32), (1242, 375), interpolation=cv2.INTER_CUBIC)
    left = np.clip(smooth * 255 + rng.normal(0, 8, smooth.shape), 0, 255).astype(np.uint8)
    valid = rng.random((375, 1242)) < 0.3
    sample = {"left": left, "right": np.roll(left, -17, axis=1), "disp": np.where(valid, 17.0, 0).astype(np.float32),
              "valid": valid, "nocc": valid.copy(), "name": "t"}
    transform = build_train_transform()
    new = [transform(sample, np.random.default_rng(seed)) for seed in range(120)]
    monkeypatch.setattr(transforms, "rotate_hue", opencv_hue_round_trip)
    for seed, got in enumerate(new):
        want = transform(sample, np.random.default_rng(seed))
        for key in ("left", "right", "disp", "valid", "nocc"):
            np.testing.assert_array_equal(got[key], want[key], err_msg=f"seed {seed}, {key}")


def test_jitter_factors_stay_in_the_paper_ranges():
    jitter = ColorJitter()
    rng = np.random.default_rng(5)
    draws = [jitter.draw(rng) for _ in range(2000)]
    for key, lo, hi in (("brightness", 0.6, 1.4), ("contrast", 0.6, 1.4), ("saturation", 0.6, 1.4),
                        ("hue", -0.159, 0.159)):
        values = np.array([d[key] for d in draws])
        assert values.min() >= lo and values.max() <= hi
        assert values.min() < lo + 0.01 and values.max() > hi - 0.01
    orders = {tuple(d["order"]) for d in draws}
    assert len(orders) == 24  # all permutations of the four steps occur


def test_symmetric_jitter_treats_identical_images_identically():
    img = np.random.default_rng(3).integers(0, 256, (16, 16, 3), dtype=np.uint8)
    s = solid_pair((0, 0, 0), (0, 0, 0), 16, 16)
    s["left"], s["right"] = img, img.copy()
    sym, asym = ColorJitter(asymmetric_prob=0.0), ColorJitter(asymmetric_prob=1.0)
    differ_sym = differ_asym = 0
    for seed in range(60):
        out = sym(s, np.random.default_rng(seed))
        differ_sym += not np.array_equal(out["left"], out["right"])
        out = asym(s, np.random.default_rng(seed))
        differ_asym += not np.array_equal(out["left"], out["right"])
        assert not np.array_equal(out["left"], img) or not np.array_equal(out["right"], img)
    assert differ_sym == 0
    assert differ_asym == 60


def test_asymmetric_jitter_happens_with_the_configured_probability():
    img = np.random.default_rng(4).integers(0, 256, (8, 8, 3), dtype=np.uint8)
    s = solid_pair((0, 0, 0), (0, 0, 0))
    s["left"], s["right"] = img, img.copy()
    jitter = ColorJitter()  # the paper's 0.2
    n = 600
    differ = sum(not np.array_equal(o["left"], o["right"])
                 for o in (jitter(s, np.random.default_rng(k)) for k in range(n)))
    assert abs(differ / n - 0.2) < 0.05  # binomial sd 0.016


def test_jitter_does_not_modify_its_input():
    s = ramp_sample(10, 12)
    before = s["left"].copy(), s["right"].copy()
    ColorJitter()(s, np.random.default_rng(0))
    np.testing.assert_array_equal(s["left"], before[0])
    np.testing.assert_array_equal(s["right"], before[1])


def test_erasing_paints_right_boxes_with_the_mean_colour_only():
    rng0 = np.random.default_rng(9)
    s = ramp_sample(150, 200)
    s["right"] = rng0.integers(0, 256, (150, 200, 3), dtype=np.uint8)
    erase = RandomErase(prob=1.0)
    mean = np.round(s["right"].reshape(-1, 3).astype(np.float64).mean(axis=0)).astype(np.uint8)
    n_boxes = set()
    for seed in range(30):
        out = erase(s, np.random.default_rng(seed))
        boxes = erase.boxes(np.random.default_rng(seed), 150, 200)  # same seed: the same draw
        n_boxes.add(len(boxes))
        expected = s["right"].copy()
        for y0, x0, y1, x1 in boxes:
            assert 0 <= y0 < y1 <= 150 and 0 <= x0 < x1 <= 200
            assert y1 - y0 <= 99 and x1 - x0 <= 99
            expected[y0:y1, x0:x1] = mean
        np.testing.assert_array_equal(out["right"], expected)
        np.testing.assert_array_equal(out["left"], s["left"])
        np.testing.assert_array_equal(out["disp"], s["disp"])
        np.testing.assert_array_equal(out["valid"], s["valid"])
    assert n_boxes == {1, 2}


def test_erase_box_sizes_and_probability():
    erase = RandomErase()  # p 0.5, 1-2 boxes, 50..99 px
    rng = np.random.default_rng(0)
    sides, hits = [], 0
    for _ in range(1000):
        boxes = erase.boxes(rng, 10_000, 10_000)
        hits += bool(boxes)
        assert len(boxes) <= 2
        # Boxes clip at the border; the rare ones touching it do not show their drawn size.
        sides += [v for y0, x0, y1, x1 in boxes if y1 < 10_000 and x1 < 10_000 for v in (y1 - y0, x1 - x0)]
    assert abs(hits / 1000 - 0.5) < 0.06
    assert min(sides) == 50 and max(sides) == 99


def test_train_transform_is_reproducible_by_seed():
    s = ramp_sample(80, 120)
    s["left"] = np.random.default_rng(1).integers(0, 256, (80, 120, 3), dtype=np.uint8)
    s["right"] = np.random.default_rng(2).integers(0, 256, (80, 120, 3), dtype=np.uint8)
    t = build_train_transform(crop=(64, 96), erase_size=(10, 20))
    a, b, c = (t(s, np.random.default_rng(seed)) for seed in (7, 7, 8))
    for key in ("left", "right", "disp", "valid", "nocc"):
        np.testing.assert_array_equal(a[key], b[key])
    assert not np.array_equal(a["left"], c["left"])
    assert a["left"].shape == (64, 96, 3) and a["left"].dtype == np.uint8


def test_train_transform_defaults_follow_the_paper():
    t = build_train_transform()
    assert isinstance(t, Compose)
    jitter, erase, crop = t.transforms  # the released configs' order: jitter → erase → crop
    assert crop.size == (352, 640)
    assert jitter.brightness == jitter.contrast == jitter.saturation == (0.6, 1.4)
    assert jitter.hue == 0.159 and jitter.asymmetric_prob == 0.2
    assert erase.prob == 0.5 and erase.max_boxes == 2 and erase.size == (50, 99)
    s = ramp_sample(40, 60)
    out = build_train_transform(crop=None, jitter=False, erase_prob=0)(s, np.random.default_rng(0))
    np.testing.assert_array_equal(out["left"], s["left"])


def test_erasing_happens_on_the_full_image_before_the_crop():
    """Erase boxes are drawn on the full-resolution right image, so some fall outside the later crop; the
    output equals erasing the full image (fill: its full mean colour) and then cropping at the replayed offset."""
    h, w, ch, cw = 200, 400, 32, 48
    s = ramp_sample(h, w)
    s["right"] = np.random.default_rng(3).integers(0, 256, (h, w, 3), dtype=np.uint8)
    t = build_train_transform(crop=(ch, cw), jitter=False, erase_prob=1.0)
    mean = np.round(s["right"].reshape(-1, 3).astype(np.float64).mean(axis=0)).astype(np.uint8)
    outside = 0
    for seed in range(40):
        out = t(s, np.random.default_rng(seed))
        rng = np.random.default_rng(seed)                   # replay: erase draws first, then the crop offset
        boxes = RandomErase(prob=1.0).boxes(rng, h, w)
        y, x = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
        erased = s["right"].copy()
        for y0, x0, y1, x1 in boxes:
            erased[y0:y1, x0:x1] = mean
        np.testing.assert_array_equal(out["right"], erased[y:y + ch, x:x + cw])
        np.testing.assert_array_equal(out["left"], s["left"][y:y + ch, x:x + cw])
        hits = [b for b in boxes if b[0] < y + ch and b[2] > y and b[1] < x + cw and b[3] > x]
        if not hits:
            outside += 1
            np.testing.assert_array_equal(out["right"], s["right"][y:y + ch, x:x + cw])  # nothing erased in view
    assert outside >= 20  # most draws miss a 32x48 window of a 200x400 image (cropping first would never miss)


def test_augmented_samples_collate_into_a_batch():
    s = ramp_sample(30, 50)
    t = build_train_transform(crop=(32, 48), erase_size=(5, 9))
    batch = collate([t(s, np.random.default_rng(k)) for k in range(3)])
    assert tuple(batch["left"].shape) == (3, 3, 32, 48)
    assert tuple(batch["valid"].shape) == (3, 1, 32, 48)
    # Padded rows (the image is 30 rows high) carry no supervision: each crop keeps exactly the valid pixels
    # of one 48-column window of the original.
    window_counts = {int(s["valid"][:, x0:x0 + 48].sum()) for x0 in range(3)}
    for k in range(3):
        assert int(batch["valid"][k].sum()) in window_counts
        assert int(batch["valid"][k, 0].any(dim=1).sum()) == 30


def test_train_transform_leaves_the_decoded_sample_untouched():
    s = ramp_sample(50, 70)
    s["right"] = np.random.default_rng(0).integers(0, 256, (50, 70, 3), dtype=np.uint8)
    before = {k: s[k].copy() for k in ("left", "right", "disp", "valid", "nocc")}
    for jitter in (True, False):
        t = build_train_transform(crop=(32, 48), jitter=jitter, erase_prob=1.0, erase_size=(5, 9))
        for seed in range(5):
            t(s, np.random.default_rng(seed))
    for k, v in before.items():
        np.testing.assert_array_equal(s[k], v)


def test_crop_and_pad_on_the_real_kitti_sample(shared_data):
    from stereo.datasets import build_dataset

    ds = build_dataset("kitti15", shared_data / "KITTI2015", subset=True)
    full = ds[0]
    assert full["left"].shape == (375, 1242, 3)
    for size in ((352, 640), (384, 1248)):  # the paper's crop; larger than KITTI in both axes (padding)
        t = build_train_transform(crop=size, jitter=False, erase_prob=0)
        out = ds.with_transform(t)[(0, 11)]
        # Replay the crop's two draws (rows, then columns) with the same seed.
        rng = np.random.default_rng(11)
        dy, dx = (int(rng.integers(0, abs(a - b) + 1)) for a, b in ((375, size[0]), (1242, size[1])))
        assert out["disp"].shape == size and out["valid"].shape == size
        if size[0] <= 375:
            win = (slice(dy, dy + size[0]), slice(dx, dx + size[1]))
            for key in ("left", "right", "disp", "valid", "nocc"):
                np.testing.assert_array_equal(out[key], full[key][win])
        else:
            inside = (slice(dy, dy + 375), slice(dx, dx + 1242))
            for key in ("left", "right", "disp", "valid", "nocc"):
                np.testing.assert_array_equal(out[key][inside], full[key])
            assert int(out["valid"].sum()) == int(full["valid"].sum()) == 55068
            assert float(out["disp"].sum()) == pytest.approx(float(full["disp"].sum()))


def _step_by_step(transform: Compose, sample: dict, rng: np.random.Generator) -> dict:
    """The chain applied one step at a time (each step's own __call__, no fusion)."""
    for step in transform.transforms:
        sample = step(sample, rng)
    return sample


@pytest.mark.parametrize("size,crop", [((120, 300), (64, 128)),    # crop inside the image
                                       ((50, 200), (64, 96)),      # taller than the image: rows padded
                                       ((90, 70), (64, 96)),       # wider than the image: columns padded
                                       ((120, 300), (64, 40)),     # a window too narrow to fuse
                                       ((40, 60), (64, 96))])      # padded on both axes
def test_fused_chain_equals_the_steps_one_by_one(size, crop):
    """Compose runs jitter → erase → crop on the crop window only; outputs stay those of the unfused steps
    (contrast and the erase fill still see the whole image), bit for bit, whatever the draws."""
    h, w = size
    rng = np.random.default_rng(h * w)
    s = ramp_sample(h, w)
    s["left"] = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    s["right"] = np.clip(s["left"].astype(int) + rng.integers(-30, 31, (h, w, 3)), 0, 255).astype(np.uint8)
    s["super_pixel_label"] = np.arange(h * w, dtype=np.int32).reshape(h, w)
    for kwargs in ({}, {"asymmetric_prob": 1.0, "erase_prob": 1.0}, {"jitter": False, "erase_prob": 1.0},
                   {"erase_prob": 0.0}):
        t = build_train_transform(crop=crop, erase_size=(5, 40), **kwargs)
        for seed in range(25):
            fused = t(s, np.random.default_rng(seed))
            steps = _step_by_step(t, s, np.random.default_rng(seed))
            assert fused.keys() == steps.keys()
            for key in ("left", "right", "disp", "valid", "nocc", "super_pixel_label"):
                np.testing.assert_array_equal(fused[key], steps[key], err_msg=f"{kwargs} seed {seed} {key}")


def test_fused_chain_returns_fresh_images():
    s = ramp_sample(100, 200)
    t = build_train_transform(crop=(64, 128), jitter=False, erase_prob=1.0, erase_size=(5, 9))
    out = t(s, np.random.default_rng(0))
    for key in ("left", "right"):
        assert not np.shares_memory(out[key], s[key])
        out[key][...] = 0  # writing the output never reaches the decoded sample
    assert s["left"].any() and s["right"].any()
