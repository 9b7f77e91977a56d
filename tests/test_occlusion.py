"""Occlusion reaches NMRF's loss where upstream's data pipeline passes it (Sintel's occlusion maps, MiddEval3's and
ETH3D's non-occlusion masks) and nowhere else (KITTI's noc maps stay out, as upstream's NMRF never sees them)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from native_writers import FORMAT_WRITERS, H, W
from stereo.datasets import build_dataset
from stereo.datasets.mixing import concat
from stereo.models.nmrf.loss import initial_distribution_loss, loss_terms
from stereo.transforms import collate

PASSED = ("sintel", "middlebury", "eth3d")


def _dataset(fmt, tmp_path):
    writer, options = FORMAT_WRITERS[fmt]
    expected = writer(tmp_path / fmt)
    return build_dataset(fmt, tmp_path / fmt, **options), expected


@pytest.mark.parametrize("fmt", PASSED + ("kitti15", "sceneflow", "middlebury2014"))
def test_the_batch_carries_occlusion_only_where_upstream_passes_it(tmp_path, fmt):
    ds, expected = _dataset(fmt, tmp_path)
    by_name = {e.name: e for e in expected}
    sample = next(ds[i] for i in range(len(ds)) if ds[i]["name"] in by_name)
    batch = collate([sample])
    e = by_name[sample["name"]]
    if fmt in PASSED:
        occluded = e.valid & ~e.nocc
        assert occluded.any()
        np.testing.assert_array_equal(batch["occluded"][0, 0].numpy(), occluded)
    else:
        assert "occluded" not in batch
        if fmt == "kitti15":      # the dataset does know occlusion: it is kept out of the loss, as upstream does
            assert (e.valid & ~e.nocc).any()


def test_a_mix_marks_occlusion_per_sample(tmp_path):
    sintel, s_exp = _dataset("sintel", tmp_path)
    kitti, _ = _dataset("kitti15", tmp_path)
    mixed = concat([kitti, sintel])
    batch = collate([mixed[0], mixed[1]])
    assert not batch["occluded"][0].any()                                  # KITTI: none
    np.testing.assert_array_equal(batch["occluded"][1, 0].numpy(), s_exp[0].valid & ~s_exp[0].nocc)


def _output(B=1, h=16, w=32, D=40, N=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    cells = B * (h // 8) * (w // 8)
    return {"proposal": 3 + 10 * torch.rand(B, cells // B, N, generator=g),
            "prob": torch.softmax(torch.randn(cells, D, generator=g), -1),
            "disp_pred": 10 * torch.rand(B, h, w, generator=g),
            "disp": torch.zeros(B, h, w)}


def test_occluded_pixels_leave_the_initial_distribution_term():
    g = torch.Generator().manual_seed(1)
    disp = 5 + 100 * torch.rand(1, 1, 16, 32, generator=g)
    valid = torch.ones_like(disp, dtype=torch.bool)
    labels = (torch.arange(16 * 32).view(1, 1, 16, 32) // 37).to(torch.int32)
    occluded = torch.zeros_like(valid)
    occluded[..., 2:9, 3:20] = True
    output = _output()
    plain = loss_terms(output, disp, valid, labels)
    with_occ = loss_terms(output, disp, valid, labels, occluded=occluded)
    assert with_occ["init"] != plain["init"]
    assert all(torch.equal(with_occ[k], plain[k]) for k in plain if k != "init")   # only that term takes it
    # independently: an occluded pixel counts as a pixel without ground truth in that term
    none = torch.zeros(1, 16, 32, dtype=torch.bool)
    zeroed = torch.where(occluded[:, 0], torch.zeros_like(disp[:, 0]), disp[:, 0])
    assert torch.allclose(with_occ["init"], initial_distribution_loss(output["prob"], zeroed, none, none))


@pytest.mark.slow
def test_the_trainer_hands_it_to_nmrf(tmp_path):
    from stereo.models import create_model
    from stereo.superpixels import lsc_labels
    from stereo.train import compute_loss
    sintel, _ = _dataset("sintel", tmp_path)
    sample = sintel[0]
    big = {k: (np.ascontiguousarray(np.tile(v, (64 // H + 1, 128 // W + 1) + (1,) * (v.ndim - 2))[:64, :128])
               if isinstance(v, np.ndarray) else v) for k, v in sample.items()}
    big["super_pixel_label"] = lsc_labels(big["left"])
    batch = collate([big])
    assert batch["occluded"].any()
    torch.manual_seed(0)
    model = create_model("nmrf-swint").train()
    losses = []
    for b in (batch, {k: v for k, v in batch.items() if k != "occluded"}):
        torch.manual_seed(5)                       # the same stochastic depth both times
        with torch.no_grad():
            losses.append(float(compute_loss(model, model, b, "cpu", 192, torch.autocast("cpu", enabled=False),
                                             False)))
    torch.manual_seed(5)
    with torch.no_grad():
        output = model(batch["left"], batch["right"])
    direct = model.loss(output, batch["disp"], batch["valid"], batch["super_pixel_label"], batch["occluded"])
    assert losses[0] == pytest.approx(float(direct), rel=1e-6) and losses[0] != losses[1]
