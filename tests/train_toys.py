"""Test helpers for the model and trainer tests: a synthetic stereo family (exact GT by construction), a random
shift-and-gain augmentation that consumes its generator, and tiny plug-in models loaded by import path."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch
from torch import nn

from stereo.datasets.base import DatasetOptions, Family, SampleFiles, StereoDataset


class SyntheticFamily(Family):
    """Textured scenes: a background plane and a foreground box at constant disparities.

    The right image is a texture R; left(x) = R(x + margin − d(x)), so left pixel x matches right pixel x − d
    exactly and every pixel has GT (R is `margin` pixels wider on the left: no pixel leaves the view).
    """

    id = "synthetic-test"
    description = "synthetic textured planes (tests only)"

    def __init__(self, height: int, width: int, max_disp: int):
        self.h, self.w, self.max_disp = height, width, max_disp

    def discover(self, root, options):
        return []

    def decode(self, files: SampleFiles, options):
        rng = np.random.default_rng(int(files.name.split("_")[1]))
        h, w, m = self.h, self.w, self.max_disp
        noise = rng.integers(0, 256, (h, w + m, 3)).astype(np.uint8)
        right_wide = cv2.GaussianBlur(noise, (0, 0), 1.2)
        right_wide = cv2.normalize(right_wide, None, 0, 255, cv2.NORM_MINMAX)
        disp = np.full((h, w), rng.integers(2, m // 2), np.float32)
        y0, x0 = rng.integers(0, h // 2), rng.integers(0, w // 2)
        disp[y0:y0 + h // 3, x0:x0 + w // 3] = rng.integers(m // 2, m - 2)
        cols = (np.arange(w)[None, :] + m - disp.astype(np.int64))
        left = right_wide[np.arange(h)[:, None], cols]
        right = right_wide[:, m:]
        valid = np.ones((h, w), bool)
        return {"left": np.ascontiguousarray(left), "right": np.ascontiguousarray(right), "disp": disp,
                "valid": valid, "nocc": valid.copy(), "name": files.name}


def synthetic_dataset(n: int = 4, height: int = 64, width: int = 128, max_disp: int = 32) -> StereoDataset:
    family = SyntheticFamily(height, width, max_disp)
    files = [SampleFiles(name=f"scene_{i}", left=Path(f"scene_{i}_l.png"), right=Path(f"scene_{i}_r.png"))
             for i in range(n)]
    return StereoDataset(family, Path("."), files, DatasetOptions(), name="synthetic")


def shift_and_gain(sample, rng: np.random.Generator):
    """Augmentation for tests: a random vertical roll (same for both views and the GT) and brightness gain."""
    dy = int(rng.integers(0, sample["left"].shape[0]))
    gain = float(rng.uniform(0.8, 1.2))
    out = dict(sample)
    for key in ("left", "right"):
        out[key] = np.clip(np.roll(sample[key], dy, 0) * gain, 0, 255).astype(np.uint8)
    for key in ("disp", "valid", "nocc"):
        out[key] = np.roll(sample[key], dy, 0)
    return out


class TinyStereo(nn.Module):
    """A plug-in model honouring the contract: per-pixel soft-argmin over a learned correlation volume."""

    def __init__(self, max_disp: int = 16, channels: int = 8):
        super().__init__()
        self.max_disp = max_disp
        self.features = nn.Sequential(nn.Conv2d(3, channels, 3, padding=1), nn.ReLU(), nn.Conv2d(channels, channels, 3, padding=1))
        self.refine = nn.Conv2d(max_disp, max_disp, 3, padding=1)

    def forward(self, left, right):
        fl, fr = self.features(left), self.features(right)
        volume = []
        for d in range(self.max_disp):
            shifted = torch.nn.functional.pad(fr, (d, 0))[..., : fr.shape[-1]]
            volume.append((fl * shifted).mean(1))
        cost = self.refine(torch.stack(volume, 1))
        prob = cost.softmax(1)
        return (prob * torch.arange(self.max_disp, dtype=prob.dtype).view(1, -1, 1, 1)).sum(1, keepdim=True)


def tiny_stereo(max_disp: int = 16, channels: int = 8) -> TinyStereo:
    return TinyStereo(max_disp, channels)


class NanAfter(TinyStereo):
    """TinyStereo whose training output turns NaN from its `nan_from`-th training forward on (a buffer, so the
    count survives checkpoints)."""

    def __init__(self, nan_from: int = 3, **kw):
        super().__init__(**kw)
        self.nan_from = nan_from
        self.register_buffer("calls", torch.zeros((), dtype=torch.int64))

    def forward(self, left, right):
        out = super().forward(left, right)
        if self.training:
            self.calls += 1
            if int(self.calls) >= self.nan_from:
                out = out * float("nan")
        return out


class GroupedTiny(TinyStereo):
    """TinyStereo with its own optimizer groups (as NMRF has): features at `backbone_scale` × lr without weight
    decay, the rest at the configured values; `drop` leaves the refinement out (a broken model, for a test)."""

    def __init__(self, backbone_scale: float = 0.1, drop: bool = False, **kw):
        super().__init__(**kw)
        self.backbone_scale, self.drop = backbone_scale, drop

    def param_groups(self, lr: float, weight_decay: float):
        groups = [{"params": self.features.parameters(), "lr": lr * self.backbone_scale, "weight_decay": 0.0}]
        if not self.drop:
            groups.append({"params": self.refine.parameters(), "lr": lr, "weight_decay": weight_decay})
        return groups


def grouped_tiny(**kw) -> GroupedTiny:
    return GroupedTiny(**kw)


class DiagonalToy(nn.Module):
    """Mixes rows through a matrix whose diagonal is filled in place: torch.export keeps it as
    `prims.as_strided_scatter`, which has no ONNX function (an export that must fail naming the operator)."""

    def __init__(self):
        super().__init__()
        self.gain = nn.Parameter(torch.ones(1))

    def forward(self, left, right):
        diff = (left - right).mean(1, keepdim=True) * self.gain
        mix = torch.zeros(diff.shape[-2], diff.shape[-2], device=diff.device)
        mix.fill_diagonal_(1.0)
        return torch.einsum("ij,bcjw->bciw", mix, diff)


def diagonal_toy() -> DiagonalToy:
    return DiagonalToy()


def not_a_module():
    return "not a model"


import pytest  # noqa: E402


@pytest.fixture(autouse=True)
def one_torch_thread():
    """Tests run on shared, oversubscribed CPUs where intra-op thread pools spin and slow tiny ops down
    by 10x or more; one thread keeps them fast (and results do not depend on it)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
