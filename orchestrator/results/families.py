"""Parametric learning-curve families that stress a budget strategy, generated deterministically from a seed.

Each family is a set of curve replicates (`CurveSet`s, the `export --curves` format once written) of `datasets`
training sets evaluated on four benchmarks at the fractions `FRACTIONS` of an `iters`-iteration fine-tune, with
per-image values (so the confidence rule can resample images). Dataset d's mean error at fraction x is a curve
that falls towards its final error F_d; replicates differ by training noise on F_d (`final_noise`), so the
rankings of two replicates do not agree perfectly (a noise ceiling below 1). The families:

- `smooth`: y = F_d + S (x^-1/2 - 1), one speed for all: the order at 10 % is the final order (the easy case).
- `late-crossing`: as smooth, but two slow starters (S four times larger) end first and third: they look worst
  early and cross everyone (what the reference calls expected in stereo: domain adaptation is slow).
- `plateau`: every curve sits on one shared plateau (differences far below the image noise) until a third of the
  schedule, then falls to its own F_d: early rungs see only noise.
- `noisy-early`: smooth, with extra noise on each early point (sd 0.3 at 10 %, shrinking to 0 at the end), as the
  OneCycle schedule's peak learning rate gives.
- `diverging`: smooth, but one dataset looks best up to a third of the schedule and then diverges, ending worst.

A point's headline value is the mean of its per-image values: y + the image's effect (shared by every dataset on
that benchmark: the paired differences the bootstrap sees) + the dataset's own per-image noise.
"""
from __future__ import annotations

import zlib
from typing import Sequence

import numpy as np

from orchestrator.results.curves import CurveSet, Standing
from stereo.errors import StereoError

FAMILIES = ("smooth", "late-crossing", "plateau", "noisy-early", "diverging")
FRACTIONS = (0.1, 0.2, 0.33, 0.5, 1.0)
BENCHMARKS = ("kitti12", "kitti15", "middlebury", "eth3d")


def _finals(rng: np.random.Generator, datasets: int) -> np.ndarray:
    """Final mean errors: evenly spaced 0.15 apart from 2.0, in a seeded order over the datasets."""
    return 2.0 + 0.15 * rng.permutation(datasets)


def _means(family: str, finals: np.ndarray, x: np.ndarray, rng: np.random.Generator, picks: np.ndarray) -> np.ndarray:
    """[dataset, point] mean errors of `family` at fractions `x` around the replicate's `finals`."""
    shape = x[None, :] ** -0.5 - 1.0                                  # 0 at the end, 2.16 at 10 %
    speed = np.full(len(finals), 0.3)
    if family == "late-crossing":
        order = np.argsort(finals)
        speed[order[[0, 2]]] = 1.2                                    # the best and the third start slowest
    y = finals[:, None] + speed[:, None] * shape
    if family == "plateau":
        x0, level = 0.33, float(np.max(finals)) + 0.8
        t = np.clip((x - x0) / (1 - x0), 0, 1)
        ramp = t * t * (3 - 2 * t)                                    # smoothstep: flat, then down to F_d
        y = level + (finals[:, None] - level) * ramp[None, :] + rng.normal(0, 0.02, y.shape) * (x < 1)[None, :]
    elif family == "noisy-early":
        y = y + rng.normal(0, 1, y.shape) * (0.3 * (1 - x) / 0.9)[None, :]
    elif family == "diverging":
        d = int(picks[0])
        others = np.delete(y, d, axis=0)
        early = x <= 0.33
        y[d, early] = others[:, early].min(axis=0) - 0.1                # the best until a third
        start, worst = float(y[d, early][-1]), float(np.max(finals)) + 0.5
        t = (x[~early] - 0.33) / (1 - 0.33)
        y[d, ~early] = start + (worst - start) * t                      # then up to the worst at the end
    return np.maximum(y, 0.05)


def family_curves(family: str, *, seed: int = 0, replicates: int = 3, datasets: int = 11, iters: int = 1000,
                  batch: int = 16, fractions: Sequence[float] = FRACTIONS, images: int = 20,
                  final_noise: float = 0.08, image_noise: float = 0.2) -> list[CurveSet]:
    """The replicates of `family` (see the module docstring), the same for the same arguments."""
    if family not in FAMILIES:
        raise StereoError(f"unknown curve family {family!r} (known: {', '.join(FAMILIES)})")
    if replicates < 1 or datasets < 2 or images < 2:
        raise StereoError("a curve family needs replicates >= 1, datasets >= 2 and images >= 2")
    base = np.random.default_rng([seed, zlib.crc32(family.encode())])
    finals0 = _finals(base, datasets)
    picks = base.permutation(datasets)
    image_effect = {b: base.normal(0, 0.5, images) for b in BENCHMARKS}
    names = [f"D{i + 1:02d}" for i in range(datasets)]
    points = sorted({min(iters, max(1, round(f * iters))) for f in fractions} | {iters})
    x = np.array(points, float) / iters
    out = []
    for r in range(replicates):
        rng = np.random.default_rng([seed, zlib.crc32(family.encode()), r + 1])
        finals = finals0 + rng.normal(0, final_noise, datasets)
        means = _means(family, finals, x, rng, picks)
        cs = CurveSet(experiment=f"family-{family}", model="parametric", replicate=r, iters=iters, batch=batch,
                      benchmarks=list(BENCHMARKS), metrics={b: "epe" for b in BENCHMARKS}, datasets=list(names))
        for i, d in enumerate(names):
            for j, n in enumerate(points):
                per_image, metrics = {}, {}
                for b in BENCHMARKS:
                    v = np.maximum(means[i, j] + image_effect[b] + rng.normal(0, image_noise, images), 0.0)
                    per_image[b], metrics[b] = v, float(np.mean(v))
                cs.points.setdefault(d, {})[n] = Standing(
                    dataset=d, label=d, node=f"{family}/{d}/r{r}@{n}", iteration=n, iters=iters, metrics=metrics,
                    per_image=per_image, images={b: [f"im{k:03d}" for k in range(images)] for b in BENCHMARKS})
        out.append(cs)
    return out
