"""Mixed datasets: index routing, per-source counts, epoch orders (uniform and share-driven), fingerprints."""
from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from stereo.datasets.base import DatasetOptions, Family, SampleFiles, StereoDataset
from stereo.datasets.mixing import MixedDataset, concat, weighted
from stereo.errors import DatasetError
from stereo.transforms import build_train_transform


class TinyFamily(Family):
    """Samples are files `NNN.bin` under the root whose single byte is the sample's grey level."""

    id = "tiny"
    description = "test family: one byte per sample"

    def discover(self, root: Path, options: DatasetOptions) -> list[SampleFiles]:
        return [SampleFiles(p.stem, p, p) for p in sorted(root.glob("*.bin"))]

    def decode(self, files: SampleFiles, options: DatasetOptions):
        level = files.left.read_bytes()[0]
        img = np.full((12, 16, 3), level, np.uint8)
        img[:, :, 1] = np.arange(16, dtype=np.uint8) * 10  # texture, so augmentation changes something
        disp = np.full((12, 16), 2.0, np.float32)
        valid = np.ones((12, 16), bool)
        return {"left": img, "right": img.copy(), "disp": disp, "valid": valid, "nocc": valid.copy(),
                "name": files.name}


def tiny_dataset(root: Path, name: str, n: int, level0: int = 0) -> StereoDataset:
    root.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        (root / f"{i:03d}.bin").write_bytes(bytes([(level0 + i) % 256]))
    family = TinyFamily()
    return StereoDataset(family, root, family.discover(root, DatasetOptions()), DatasetOptions(), name=name)


@pytest.fixture
def three(tmp_path):
    return (tiny_dataset(tmp_path / "a", "a", 3, 0), tiny_dataset(tmp_path / "b", "b", 10, 100),
            tiny_dataset(tmp_path / "c", "c", 50, 150))


def test_concat_routes_every_index_to_its_source(three):
    a, b, c = three
    mix = concat([a, b, c])
    assert len(mix) == 63 and mix.name == "a+b+c"
    assert mix.counts() == {"a": 3, "b": 10, "c": 50}
    expected = [("a", i) for i in range(3)] + [("b", i) for i in range(10)] + [("c", i) for i in range(50)]
    got = [(mix[i]["source"], mix[i]["index"]) for i in range(63)]
    assert got == expected
    assert mix[4]["left"][0, 0, 0] == 101 and mix[13]["left"][0, 0, 0] == 150  # the child's decoded data
    assert mix[-1]["source"] == "c" and mix[-1]["index"] == 49
    with pytest.raises(IndexError):
        mix[63]
    assert len(mix.files) == 63 and mix.files[3] == b.files[0]


def test_seeded_items_match_the_child_with_the_same_seed(three):
    a, b, c = three
    t = build_train_transform(crop=(8, 8), erase_size=(2, 4))
    mix = concat([a, b, c]).with_transform(t, seed=5)
    for global_index, child, local in ((0, a, 0), (7, b, 4), (62, c, 49)):
        want = child.with_transform(t)[(local, 1234)]
        got = mix[(global_index, 1234)]
        np.testing.assert_array_equal(got["left"], want["left"])
        np.testing.assert_array_equal(got["right"], want["right"])
        assert got["left"].shape == (8, 8, 3)
    np.testing.assert_array_equal(mix[3]["right"], mix[3]["right"])


def test_int_keys_seed_by_global_index(tmp_path):
    # Two sources with identical data: local index 0 of each must not be augmented alike.
    twin1, twin2 = tiny_dataset(tmp_path / "t1", "t1", 4, 7), tiny_dataset(tmp_path / "t2", "t2", 4, 7)
    np.testing.assert_array_equal(twin1[0]["left"], twin2[0]["left"])
    mix = concat([twin1, twin2]).with_transform(build_train_transform(crop=(8, 8), erase_prob=0), seed=5)
    first, second = mix[0], mix[4]
    assert (first["source"], second["source"]) == ("t1", "t2")
    assert not np.array_equal(first["left"], second["left"])
    np.testing.assert_array_equal(mix[4]["left"], second["left"])  # reproducible


def test_concat_epoch_order_is_a_seeded_permutation(three):
    mix = concat(list(three))
    o1, o2, o3 = mix.epoch_order(0, 0), mix.epoch_order(0, 0), mix.epoch_order(0, 1)
    assert sorted(o1.tolist()) == list(range(63))
    np.testing.assert_array_equal(o1, o2)
    assert not np.array_equal(o1, o3)
    assert mix.epoch_counts() == {"a": 3.0, "b": 10.0, "c": 50.0}


def test_concat_of_a_mix_flattens_into_its_sources(three, tmp_path):
    a, b, c = three
    mix = concat([concat([a, b]), c])
    assert mix.counts() == {"a": 3, "b": 10, "c": 50}
    assert mix.fingerprint() == concat([a, b, c]).fingerprint()


def source_counts(mix: MixedDataset, order: np.ndarray) -> Counter:
    return Counter(mix.locate(int(i))[0] for i in order)


def test_weighted_draws_follow_the_shares(three):
    mix = weighted(list(three), [0.5, 0.3, 0.2])
    assert len(mix) == 63  # distinct samples, and the number of draws per epoch
    expected = {"a": 31.5, "b": 18.9, "c": 12.6}
    assert mix.epoch_counts() == pytest.approx(expected)
    assert mix.counts() == {"a": 3, "b": 10, "c": 50}
    totals = np.zeros(3)
    epochs = 400
    for epoch in range(epochs):
        order = mix.epoch_order(7, epoch)
        assert len(order) == 63 and order.min() >= 0 and order.max() < 63
        per = source_counts(mix, order)
        for k, e in enumerate(expected.values()):
            assert np.floor(e) <= per[k] <= np.ceil(e)  # never off by more than the rounding
        totals += [per[0], per[1], per[2]]
        # Inside a source, draws run through whole permutations: no sample is drawn twice before all once.
        local = Counter(int(i) for i in order if mix.locate(int(i))[0] == 0)
        assert max(local.values()) - min(local.values()) <= 1 and len(local) == 3
        local_c = Counter(int(i) for i in order if mix.locate(int(i))[0] == 2)
        assert max(local_c.values()) == 1  # 12-13 of 50 samples, none twice
    means = totals / epochs
    np.testing.assert_allclose(means, list(expected.values()), atol=0.06)
    np.testing.assert_array_equal(mix.epoch_order(7, 3), mix.epoch_order(7, 3))
    assert not np.array_equal(mix.epoch_order(7, 3), mix.epoch_order(7, 4))


def test_weighted_shares_by_name_and_zero_shares(three):
    a, b, c = three
    mix = weighted([a, b, c], {"c": 1, "a": 1, "b": 2})
    assert mix.epoch_counts() == pytest.approx({"a": 15.75, "b": 31.5, "c": 15.75})
    counts = np.zeros(3)
    for epoch in range(200):
        per = source_counts(mix, mix.epoch_order(1, epoch))
        counts += [per[0], per[1], per[2]]
    np.testing.assert_allclose(counts / 200, [15.75, 31.5, 15.75], atol=0.1)
    # A zero share is allowed and never drawn.
    zero = weighted([a, b], [0, 1])
    assert source_counts(zero, zero.epoch_order(0, 0)) == Counter({1: 13})


def test_weighted_routing_and_transform(three):
    mix = weighted(list(three), [1, 1, 1]).with_transform(build_train_transform(crop=(8, 8), erase_prob=0), 3)
    assert mix.shares == pytest.approx([1 / 3] * 3)
    i = int(mix.epoch_order(0, 0)[0])
    k, local = mix.locate(i)
    s = mix[(i, 99)]
    assert (s["source"], s["index"]) == ("abc"[k], local) and s["left"].shape == (8, 8, 3)


@pytest.mark.parametrize("shares, message", [
    ([1, 2], "2 shares for 3 datasets"),
    ([1, -1, 1], "non-negative"),
    ([0, 0, 0], "not all zero"),
    ({"a": 1, "b": 1, "x": 1}, "not in the mix: x"),
    ({"a": 1, "b": 1}, "no share given for c"),
])
def test_bad_shares_name_the_problem(three, shares, message):
    with pytest.raises(DatasetError, match=message):
        weighted(list(three), shares)


def test_bad_mixes_are_rejected(three):
    a, b, _ = three
    with pytest.raises(DatasetError, match="named twice"):
        concat([a, b, a])
    with pytest.raises(DatasetError, match="at least one"):
        concat([])


def test_fingerprint_follows_children_order_and_weights(three, tmp_path):
    a, b, c = three
    base = concat([a, b, c]).fingerprint()
    assert concat([a, b, c]).fingerprint() == base
    assert concat([b, a, c]).fingerprint() != base
    assert weighted([a, b, c], [1, 1, 1]).fingerprint() != base
    assert weighted([a, b, c], [1, 1, 1]).fingerprint() != weighted([a, b, c], [1, 2, 1]).fingerprint()
    (tmp_path / "b" / "000.bin").write_bytes(b"\x01\x02")  # a child's data changes
    b2 = StereoDataset(b.family, b.root, b.family.discover(b.root, DatasetOptions()), DatasetOptions(), name="b")
    assert concat([a, b2, c]).fingerprint() != base


def test_fingerprint_ignores_dataset_names(three):
    a, b, c = three
    renamed = StereoDataset(b.family, b.root, b.files, b.options, name="b-renamed")
    assert concat([a, renamed, c]).fingerprint() == concat([a, b, c]).fingerprint()
    assert concat([a, renamed, c]).counts() == {"a": 3, "b-renamed": 10, "c": 50}
