"""NMRF's training pieces: the super-pixel mode downsampling (hand-computed blocks and upstream's output,
exactly), LSC labels cached outside the dataset and cropped with the sample, and a few real training steps."""
from __future__ import annotations

from contextlib import nullcontext

import numpy as np
import pytest
import torch

from conftest import require
from openstereo_reference import OUTPUTS
from stereo import superpixels
from stereo.datasets import build_dataset
from stereo.models import load_checkpoint
from stereo.models.nmrf.downsample import downsample_disp
from stereo.io import read_png16
from stereo.superpixels import AddSuperpixels
from stereo.train import TrainConfig, _build_model, compute_loss, train
from stereo.transforms import Compose, RandomCrop, collate

f32 = np.float32


def _hand_blocks():
    """Two 8×8 blocks side by side, pixels of each block in a scrambled order, with their expected modes."""
    # block 1: segments by label (values ≤ 0 do not count)
    seg = {
        0: [0.0] * 13 + [70.0, 71.0, 72.0],                       # 3 positive values, median 71
        1: [10.0 + 0.1 * k for k in range(12)],                   # 12 values, upper median 10.6
        2: [40.0 + k for k in range(12)],                         # 12 values (ties label 1), median 46
        5: [10.4, 10.6, 10.8, 11.0, 11.0, 11.2, 11.4, 11.6],      # median 11.0: |11.0 − 10.6| < 0.5 joins label 1
        7: [11.1, 11.2, 11.25, 11.3, 11.35, 11.4],                # median 11.3: near label 5, not near label 1
        9: [0.0] * 10,                                            # no positive value: no segment
    }
    # Label 1 wins the 12–12 tie (first in label order) and pools with label 5: 20 values, the 11th smallest is
    # 10.8. Then label 2 (46), label 7 (11.3: it was not joined, joining is tested against the taken segment
    # only) and label 0 (71).
    expected1 = [10.8, 46.0, 11.3, 71.0]
    # block 2: eight equal-sized, far-apart segments: the first four in label order, nothing else
    seg2 = {lab: [10.0 * (lab + 1)] * 8 for lab in range(8)}
    expected2 = [10.0, 20.0, 30.0, 40.0]
    blocks = []
    rng = np.random.default_rng(7)
    for s in (seg, seg2):
        labels = np.concatenate([[lab] * len(v) for lab, v in s.items()]).astype(np.int32)
        values = np.concatenate([np.asarray(v, f32) for v in s.values()])
        assert len(labels) == 64
        order = rng.permutation(64)
        blocks.append((values[order].reshape(8, 8), labels[order].reshape(8, 8)))
    disp = np.concatenate([b[0] for b in blocks], axis=1)
    labels = np.concatenate([b[1] for b in blocks], axis=1)
    return disp, labels, np.array([[expected1, expected2]], f32)


def test_downsample_hand_computed_blocks():
    disp, labels, expected = _hand_blocks()
    out = downsample_disp(torch.from_numpy(disp)[None], torch.from_numpy(labels)[None])
    assert out.shape == (1, 1, 2, 4)
    # exact: downsample only selects input values (medians), it computes nothing (README section 5)
    np.testing.assert_array_equal(out[0].numpy(), expected)


def test_downsample_pads_with_empty_blocks():
    disp, labels, expected = _hand_blocks()
    # a 9×17 map: the extra row/column are padded to whole blocks that hold one positive pixel each
    big_d = np.zeros((9, 17), f32)
    big_l = np.zeros((9, 17), np.int32)
    big_d[:8, :16], big_l[:8, :16] = disp, labels
    big_d[8, 16] = 5.0
    out = downsample_disp(torch.from_numpy(big_d)[None], torch.from_numpy(big_l)[None])[0].numpy()
    assert out.shape == (2, 3, 4)
    np.testing.assert_array_equal(out[0, :2], expected[0])
    np.testing.assert_array_equal(out[1, 2], [5.0, 0, 0, 0])
    assert not out[0, 2].any() and not out[1, :2].any()


def test_downsample_equals_upstream_exactly():
    require(OUTPUTS.is_dir(), f"OpenStereo reference outputs at {OUTPUTS}")
    disp = torch.from_numpy(np.load(OUTPUTS / "nmrf_downsample_disp.npy"))[None]
    labels = torch.from_numpy(np.load(OUTPUTS / "nmrf_downsample_labels.npy"))[None]
    out = downsample_disp(disp, labels)[0].numpy()
    ref = np.load(OUTPUTS / "nmrf_downsample_out.npy")
    np.testing.assert_array_equal(out, ref)     # exact, as README section 5 asks: selection, no arithmetic
    assert np.bincount((ref > 0).sum(-1).ravel(), minlength=5)[1:].tolist() == [1710, 270, 64, 4]


def _tree(root):
    return sorted((str(p), p.stat().st_size, p.stat().st_mtime_ns) for p in root.rglob("*"))


def test_superpixels_cached_once_outside_the_dataset_and_cropped(shared_data, tmp_path, monkeypatch):
    root = shared_data / "SceneFlow"
    before = _tree(root)
    ds = build_dataset("sceneflow", root)
    full = ds[0]
    crop = (600, 256)  # taller than the 540-row image: rows are padded, columns cropped
    transform = Compose([AddSuperpixels(tmp_path / "cache"), RandomCrop(crop)])
    sample = ds.with_transform(transform)[(0, 5)]
    cached = list((tmp_path / "cache").rglob("*.png"))
    assert len(cached) == 1 and _tree(root) == before

    # the cached labels are upstream's: its reference labels are the top-left 256×512 of this very frame
    labels = read_png16(cached[0]).astype(np.int32)
    assert labels.shape == (540, 960)
    require(OUTPUTS.is_dir(), f"OpenStereo reference outputs at {OUTPUTS}")
    # exact: integer labels; LSC at one OpenCV thread is deterministic (README section 5)
    np.testing.assert_array_equal(labels[:256, :512], np.load(OUTPUTS / "nmrf_downsample_labels.npy"))
    got = sample["super_pixel_label"]
    assert got.shape == crop and got.dtype == np.int32
    rows = np.flatnonzero(sample["valid"].any(axis=1))
    top = rows[0]
    assert len(rows) == 540 and (got[:top] == -1).all() and (got[top + 540:] == -1).all()
    inside = sample["left"][top:top + 540]
    x = next(x for x in range(960 - 256 + 1) if np.array_equal(full["left"][:, x:x + 256], inside))
    np.testing.assert_array_equal(got[top:top + 540], labels[:, x:x + 256])

    # a second use reads the cache: LSC is not run again
    def refuse(_):
        raise AssertionError("LSC recomputed although cached")
    monkeypatch.setattr(superpixels, "lsc_labels", refuse)
    again = ds.with_transform(Compose([AddSuperpixels(tmp_path / "cache"), RandomCrop(crop)]))[(0, 5)]
    np.testing.assert_array_equal(again["super_pixel_label"], got)
    assert _tree(root) == before


@pytest.mark.slow
def test_a_few_training_steps_lower_the_loss(shared_data, tmp_path):
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        root = shared_data / "SceneFlow"
        before = _tree(root)
        ds = build_dataset("sceneflow", root)
        config = TrainConfig(model="nmrf-swint", iters=4, batch_size=1, crop=(128, 256), workers=0,
                             checkpoint_every=0, log_every=1)
        run = tmp_path / "runs" / "nmrf"
        result = train(config, ds, run, transform=RandomCrop((128, 256)))
        cache = tmp_path / "runs" / "superpixel-cache"
        assert len(list(cache.rglob("*.png"))) == 1 and _tree(root) == before

        ckpt = load_checkpoint(result.checkpoint)
        groups = ckpt["optimizer"]["param_groups"]
        assert [g["name"] for g in groups] == ["other", "offsets", "norm", "backbone", "backbone_tables", "tables"]
        assert [g["weight_decay"] for g in groups] == [1e-5, 1e-5, 1e-5, 1e-5, 0.0, 0.0]
        assert sum(len(g["params"]) for g in groups) == len(list(_build_model(config).parameters()))

        batch = collate([ds.with_transform(Compose([AddSuperpixels(cache), RandomCrop((128, 256))]))[(0, 123)]])
        start, trained = _build_model(config), _build_model(config)
        trained.load_state_dict(ckpt["model_state"])
        losses = []
        for model in (start, trained):
            model.train()
            torch.manual_seed(0)  # the same stochastic-depth draws for both
            with torch.no_grad():
                losses.append(float(compute_loss(model, model, batch, "cpu", 192, nullcontext(), False)))
    finally:
        torch.set_num_threads(threads)
    # a behaviour bound, not a float comparison: four steps on one crop must cut its loss by at least 10 %
    assert np.isfinite(losses).all() and losses[1] < 0.9 * losses[0], losses


def test_proposal_loss_by_hand():
    from stereo.models.nmrf.loss import proposal_loss
    proposals = torch.tensor([[10.0, 20.0, 30.0, 40.0], [20.0, 50.0, 60.0, 70.0]])
    modes = torch.tensor([[21.0, 0.0, 9.5, 100.0],    # one-to-one: 9.5→10, 21→20, 100→40 (30 is left over)
                          [21.0, 25.0, 0.0, 0.0]])    # 25 is within 8 px of the closer mode 21: dropped
    # smooth L1: 0.5·0.5² + 0.5·1² + (60 − 0.5) in row 1, 0.5·1² in row 2; four supervised modes
    expected = (0.125 + 0.5 + 59.5 + 0.5) / 4
    # rel 1e-6: a float32 mean of four dyadic terms is exact or within one rounding of float64's
    assert float(proposal_loss(proposals, modes, max_disp=192)) == pytest.approx(expected, rel=1e-6)
    # modes at or beyond 192 are not supervised (the 100 above is; 250 is not)
    modes[0, 3] = 250.0
    assert float(proposal_loss(proposals, modes, max_disp=192)) == pytest.approx((0.125 + 0.5 + 0.5) / 3, rel=1e-6)
