"""Dataset statistics against values computed independently with NumPy (and on the real samples)."""
from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from stereo.datasets import build_dataset
from stereo.datasets.base import DatasetOptions, Family, SampleFiles, StereoDataset
from stereo.datasets.mixing import concat
from stereo.datasets.stats import compute_stats, key_value, order_keys, spread_indices
from stereo.errors import DatasetError, FormatError
from stereo.transforms import build_train_transform


class ArrayFamily(Family):
    """Samples held in memory (files.extra['arrays']): disp, valid, nocc given by the test."""

    id = "arrays"
    description = "test family over in-memory arrays"

    def discover(self, root, options):
        raise AssertionError("not used")

    def decode(self, files: SampleFiles, options: DatasetOptions):
        disp, valid, nocc = files.extra["arrays"]
        img = np.zeros(disp.shape + (3,), np.uint8)
        return {"left": img, "right": img.copy(), "disp": disp.copy(), "valid": valid.copy(), "nocc": nocc.copy(),
                "name": files.name}


def array_dataset(arrays, name="arrays") -> StereoDataset:
    files = [SampleFiles(f"s{i:03d}", Path(f"/nonexistent/s{i}.png"), Path(f"/nonexistent/s{i}.png"),
                         extra={"arrays": a}) for i, a in enumerate(arrays)]
    return StereoDataset(ArrayFamily(), Path("/nonexistent"), files, DatasetOptions(), name=name)


def random_arrays(n=7, seed=0, negative=0.0):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        h, w = (int(v) for v in rng.choice([24, 40], 2))
        disp = rng.gamma(2.0, 12.0, (h, w)).astype(np.float32)
        if negative:
            disp[rng.random((h, w)) < negative] *= -1
        ties = rng.random((h, w)) < 0.1
        disp[ties] = np.round(disp[ties])  # ties, and values on bin edges
        valid = rng.random((h, w)) < 0.7
        nocc = valid & (rng.random((h, w)) < 0.6)
        out.append((np.where(valid, disp, 0).astype(np.float32), valid, nocc))
    return out


def numpy_stats(arrays):
    values = np.concatenate([d[v] for d, v, _ in arrays]).astype(np.float64)
    return values, {"min": values.min(), "max": values.max(), "mean": values.mean(), "median": np.median(values)}


def test_stats_match_numpy():
    arrays = random_arrays(negative=0.05)
    stats = compute_stats(array_dataset(arrays))
    values, want = numpy_stats(arrays)
    assert stats["format"] == "arrays" and stats["samples"] == 7
    assert stats["valid_pixels"] == values.size == sum(int(v.sum()) for _, v, _ in arrays)
    assert stats["nocc_pixels"] == sum(int(n.sum()) for _, _, n in arrays)
    sizes = [f"{d.shape[1]}x{d.shape[0]}" for d, _, _ in arrays]
    assert stats["resolutions"] == {s: sizes.count(s) for s in set(sizes)}
    d = stats["disparity"]
    assert d["min"] == want["min"] and d["max"] == want["max"] and d["median"] == want["median"]
    assert d["mean"] == pytest.approx(want["mean"], rel=1e-12)
    edges = np.arange(np.floor(values.min()), np.floor(values.max()) + 2)
    assert stats["histogram"]["edges"] == edges.tolist()
    assert stats["histogram"]["counts"] == np.histogram(values, edges)[0].tolist()
    assert sum(stats["histogram"]["counts"]) == values.size


def test_median_is_exact_whatever_the_reading_plan():
    arrays = random_arrays(n=9, seed=3)
    ds = array_dataset(arrays)
    plans = [compute_stats(ds, workers=1), compute_stats(ds, workers=3), compute_stats(ds, cache_values=0),
             compute_stats(ds, workers=2, cache_values=700)]
    assert all(p == plans[0] for p in plans[1:])
    assert plans[0]["disparity"]["median"] == np.median(numpy_stats(arrays)[0])


@pytest.mark.parametrize("values, median", [([5.0, 1.0, 3.0, 7.0], 4.0), ([2.0, 2.0, 2.0], 2.0),
                                            ([1.0, 1000.0], 500.5), ([-3.5, 0.25, 9.0], 0.25),
                                            ([1.0, np.nextafter(np.float32(1.0), np.float32(2.0))],
                                             (1.0 + float(np.nextafter(np.float32(1.0), np.float32(2.0)))) / 2)])
def test_median_of_tiny_sets(values, median):
    disp = np.array([values], np.float32)
    valid = np.ones_like(disp, bool)
    stats = compute_stats(array_dataset([(disp, valid, valid)]), cache_values=0)
    assert stats["disparity"]["median"] == median


def test_order_keys_sort_like_the_values():
    values = np.array([-1e30, -3.5, -1e-30, -0.0, 0.0, 1e-30, 0.5, 1.0, 2.0, 1e30], np.float32)
    keys = order_keys(values)
    assert np.all(np.diff(keys.astype(np.int64)) > 0)
    assert [key_value(int(k)) for k in keys] == values.tolist()


def test_limit_reads_an_evenly_spread_subset():
    assert spread_indices(10, 3) == [0, 3, 6]
    assert spread_indices(10, 10) == list(range(10)) == spread_indices(10, None) == spread_indices(10, 50)
    assert spread_indices(7, 7 - 1) == [0, 1, 2, 3, 4, 5]
    arrays = random_arrays(n=10, seed=5)
    stats = compute_stats(array_dataset(arrays), limit=3)
    chosen = [arrays[i] for i in (0, 3, 6)]
    values, want = numpy_stats(chosen)
    assert stats["samples"] == 3 and stats["valid_pixels"] == values.size
    assert stats["disparity"]["median"] == want["median"]
    with pytest.raises(DatasetError, match="limit"):
        compute_stats(array_dataset(arrays), limit=0)


def test_bin_width_and_explicit_edges():
    arrays = random_arrays(seed=8)
    values, _ = numpy_stats(arrays)
    ds = array_dataset(arrays)
    half = compute_stats(ds, bins=0.5)["histogram"]
    edges = np.arange(np.floor(values.min() * 2), np.floor(values.max() * 2) + 2) / 2
    assert half["edges"] == edges.tolist()
    assert half["counts"] == np.histogram(values, edges)[0].tolist()
    explicit = compute_stats(ds, bins=[0, 10, 20.5, 64])["histogram"]
    assert explicit["edges"] == [0, 10, 20.5, 64]
    assert explicit["counts"] == np.histogram(values, [0, 10, 20.5, 64])[0].tolist()
    for bad in (0, -1, [3], [0, 2, 1]):
        with pytest.raises(DatasetError, match="histogram"):
            compute_stats(ds, bins=bad)


def test_samples_without_ground_truth():
    disp = np.zeros((4, 5), np.float32)
    none = np.zeros((4, 5), bool)
    stats = compute_stats(array_dataset([(disp, none, none)] * 2))
    assert stats["samples"] == 2 and stats["resolutions"] == {"5x4": 2}
    assert stats["valid_pixels"] == 0 and stats["disparity"] == {"min": None, "max": None, "mean": None,
                                                                 "median": None}
    assert stats["histogram"] == {"edges": [], "counts": []}


def test_non_finite_valid_disparity_is_a_format_error_naming_the_sample():
    disp = np.ones((3, 3), np.float32)
    disp[1, 1] = np.nan
    valid = np.ones((3, 3), bool)
    with pytest.raises(FormatError, match="s001"):
        compute_stats(array_dataset([(np.ones((3, 3), np.float32), valid, valid), (disp, valid, valid)]), workers=2)


def test_progress_gets_a_sized_iterable_and_the_transform_is_ignored():
    arrays = random_arrays(n=5, seed=2)
    seen = []

    def progress(iterable):
        seen.append(len(iterable))
        yield from iterable

    ds = array_dataset(arrays).with_transform(build_train_transform(crop=(8, 8)), seed=1)
    stats = compute_stats(ds, progress=progress)
    assert seen[0] == 5
    assert stats["valid_pixels"] == numpy_stats(arrays)[0].size  # full-size GT, not crops


def test_stats_of_a_mix():
    a, b = random_arrays(n=3, seed=11), random_arrays(n=2, seed=12)
    stats = compute_stats(concat([array_dataset(a, "a"), array_dataset(b, "b")]))
    values, want = numpy_stats(a + b)
    assert stats["format"] == "mix" and stats["samples"] == 5
    assert stats["disparity"]["median"] == want["median"] and stats["valid_pixels"] == values.size


# --- real samples ----------------------------------------------------------------------------------------

def read_pfm_independently(path: Path) -> np.ndarray:
    with open(path, "rb") as f:
        kind = f.readline().strip()
        w, h = (int(v) for v in re.findall(rb"\d+", f.readline()))
        scale = float(f.readline().strip())
        data = np.frombuffer(f.read(), "<f4" if scale < 0 else ">f4", count=w * h * (3 if kind == b"PF" else 1))
    return np.flipud(data.reshape(h, w, -1)[..., 0])


def test_kitti15_real_sample(shared_data):
    root = shared_data / "KITTI2015"
    stats = compute_stats(build_dataset("kitti15", root, subset=True))
    raw = cv2.imread(str(root / "training" / "disp_occ_0" / "000046_10.png"), cv2.IMREAD_UNCHANGED)
    values = raw[raw > 0].astype(np.float64) / 256.0
    assert stats["samples"] == 1 and stats["resolutions"] == {"1242x375": 1}
    assert stats["valid_pixels"] == 55068 == values.size  # SOURCES.md
    assert stats["disparity"]["mean"] == pytest.approx(31.094, abs=5e-4)
    assert stats["disparity"]["mean"] == pytest.approx(values.mean(), rel=1e-12)
    assert stats["disparity"]["median"] == np.median(values)
    assert (stats["disparity"]["min"], stats["disparity"]["max"]) == (values.min(), values.max())
    assert stats["histogram"]["counts"] == np.histogram(values, stats["histogram"]["edges"])[0].tolist()


def test_middeval3_real_sample(shared_data):
    root = shared_data / "MiddEval3"
    stats = compute_stats(build_dataset("middlebury", root, resolution="Q", subset=True))
    scene = root / "trainingQ" / "Motorcycle"
    gt = read_pfm_independently(scene / "disp0GT.pfm").astype(np.float64)
    finite = np.isfinite(gt)
    mask = cv2.imread(str(scene / "mask0nocc.png"), cv2.IMREAD_GRAYSCALE)
    assert stats["resolutions"] == {"741x497": 1}
    assert stats["valid_pixels"] == int(finite.sum())
    assert stats["valid_pixels"] / (497 * 741) == pytest.approx(0.9791, abs=5e-5)  # SOURCES.md: 97.91 %
    assert stats["nocc_pixels"] == int((finite & (mask == 255)).sum())
    assert stats["disparity"]["mean"] == pytest.approx(36.432, abs=5e-4)
    assert stats["disparity"]["median"] == np.median(gt[finite])
