"""Statistics shared by the ranking rules, the budget strategies and the report: the paired bootstrap over
benchmark images (replicate means, intervals, rank probabilities) and the agreement of two orders (Kendall's
tau). Below all three; plain numpy.

Published tables give one number per benchmark; the per-image metrics in the store say how much of a
difference is noise. Images are resampled per benchmark with one seeded generator, the same resample for every
row (a paired bootstrap: all runs were scored on the same images, so their differences are what is resampled).
Each replicate re-computes every row's benchmark means and their mean; the 2.5 / 97.5 percentiles give the
95 % interval, and re-ranking each replicate gives each row the probability of keeping its rank. Rows without
per-image metrics for a benchmark (imported, published numbers) keep their value in every replicate.

Seed replicates (`replicates: N`: each dataset's fine-tune trained N times with derived seeds) are a second
source of noise. A row that carries them (`replicates`: one row per training run, each with its own per-image
values on the same images) is valued by the mean over its runs, and each bootstrap replicate first draws the
row's runs with replacement (independently per row: the runs of two datasets are independent trainings), then
resamples the images within them (the same image resample for every run and row). `over_replicates=False`
keeps the runs fixed (images only). `noise_ceiling` is the agreement of the rankings that disjoint halves of the
runs give: what a second full experiment with other seeds would agree with.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Mapping, Protocol, Sequence

import numpy as np


class Scored(Protocol):
    """What the bootstrap reads of a row: its value per benchmark and, where measured, its per-image values
    (aligned across rows; NaN where an image was not scored). The report's `ResultRow` and the budget's
    `Standing` are both."""

    per_image: Mapping[str, np.ndarray]

    def value(self, benchmark: str) -> float | None: ...


def finite(value) -> float | None:
    """`value` as a float, or None when missing or not finite."""
    if value is None:
        return None
    value = float(value)
    return value if np.isfinite(value) else None


@dataclass
class Bootstrap:
    """Intervals and rank probabilities of rows given in rank order (index i = rank i + 1)."""

    n_boot: int
    level: float
    mean_interval: list[tuple[float, float] | None]
    benchmark_interval: list[dict[str, tuple[float, float]]]
    rank_probability: list[float]
    beats_next: list[float]  # share of replicates where row i's mean is below row i+1's
    baseline_interval: tuple[float, float] | None = None

    def separable_from_next(self, i: int) -> bool:
        """True when the data separate row i from row i+1 at the interval's level (last row: True)."""
        if i >= len(self.beats_next):
            return True
        return self.beats_next[i] >= 1 - (1 - self.level) / 2


def _replicates(rows: Sequence[Scored], benchmark: str, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Replicate means of one benchmark (rows × n_boot) and which rows were resampled (bool per row)."""
    out = np.empty((len(rows), counts.shape[0]))
    resampled = np.zeros(len(rows), bool)
    arrays = {i: np.asarray(r.per_image[benchmark], float) for i, r in enumerate(rows)
              if r.per_image.get(benchmark) is not None and len(r.per_image[benchmark])}
    if arrays:
        idx = sorted(arrays)
        m = np.stack([arrays[i] for i in idx])
        finite = np.isfinite(m)
        sums = np.where(finite, m, 0.0) @ counts.T
        weights = finite.astype(float) @ counts.T
        with np.errstate(invalid="ignore", divide="ignore"):
            out[idx] = sums / weights
        resampled[idx] = True
    for i, r in enumerate(rows):
        if not resampled[i]:
            out[i] = r.value(benchmark) if r.value(benchmark) is not None else np.nan
    return out, resampled


def _image_count(rows: Sequence[Scored], benchmark: str) -> int:
    lengths = {len(r.per_image[benchmark]) for r in rows if r.per_image.get(benchmark) is not None}
    lengths.discard(0)
    if len(lengths) > 1:
        raise ValueError(f"per-image metrics of {benchmark!r} are not aligned: lengths {sorted(lengths)}")
    return lengths.pop() if lengths else 0


def seed_replicates(row) -> list:
    """A row's training runs: its `replicates` (replicate 0 first) where it carries two or more, else the row."""
    runs = getattr(row, "replicates", None)
    return list(runs) if runs and len(runs) > 1 else [row]


def _run_weights(rows: Sequence[Scored], n_boot: int, seed: int, over_replicates: bool) -> list[np.ndarray]:
    """Per row, the weight of each of its runs in every bootstrap replicate (n_boot × runs, rows sum to 1): the
    runs drawn with replacement (each draw 1/runs), or all runs equally without `over_replicates`."""
    out = []
    for i, row in enumerate(rows):
        n = len(seed_replicates(row))
        if n == 1 or not over_replicates:
            out.append(np.full((n_boot, n), 1.0 / n))
            continue
        draws = np.random.default_rng([seed, 7919, i]).integers(0, n, size=(n_boot, n))
        weights = np.zeros((n_boot, n))
        np.add.at(weights, (np.arange(n_boot)[:, None], draws), 1.0 / n)
        out.append(weights)
    return out


def replicate_means(rows: Sequence[Scored], benchmarks: list[str], *, n_boot: int = 1000, seed: int = 0,
                    level: float = 0.95, over_replicates: bool = True
                    ) -> tuple[np.ndarray, np.ndarray, list[dict[str, tuple[float, float]]]]:
    """The paired bootstrap itself: each row's mean over `benchmarks` in every replicate (rows × n_boot), which
    rows were resampled on every benchmark (bool per row), and each row's per-benchmark interval at `level`.
    A row with seed replicates is the weighted mean of its runs (`_run_weights`) in every bootstrap replicate."""
    runs = [seed_replicates(r) for r in rows]
    flat = [run for rs in runs for run in rs]
    starts = np.cumsum([0] + [len(rs) for rs in runs])
    weights = _run_weights(rows, n_boot, seed, over_replicates)
    total = np.zeros((len(rows), n_boot))
    per_bench: list[dict[str, tuple[float, float]]] = [{} for _ in rows]
    complete = np.ones(len(rows), bool)
    lo_q, hi_q = 100 * (1 - level) / 2, 100 * (1 + level) / 2
    for j, b in enumerate(benchmarks):
        n = _image_count(flat, b)
        rng = np.random.default_rng([seed, j])
        counts = (rng.multinomial(n, np.full(n, 1.0 / n), size=n_boot).astype(float) if n
                  else np.zeros((n_boot, 0)))
        run_reps, run_resampled = _replicates(flat, b, counts)
        reps = np.empty((len(rows), n_boot))
        resampled = np.zeros(len(rows), bool)
        for i in range(len(rows)):
            part, w = run_reps[starts[i]:starts[i + 1]], weights[i].T
            reps[i] = np.where(w > 0, w * part, 0.0).sum(axis=0) if len(part) > 1 else part[0]
            resampled[i] = bool(run_resampled[starts[i]:starts[i + 1]].all())
        complete &= resampled
        for i in np.flatnonzero(resampled):
            lo, hi = np.nanpercentile(reps[i], [lo_q, hi_q])
            per_bench[i][b] = (float(lo), float(hi))
        total += reps
    total /= max(len(benchmarks), 1)
    return total, complete, per_bench


def bootstrap(rows: Sequence[Scored], benchmarks: list[str], *, n_boot: int = 1000, seed: int = 0,
              level: float = 0.95, baseline: Scored | None = None, over_replicates: bool = True) -> Bootstrap:
    """Bootstrap `rows` (in rank order) over their seed replicates (`over_replicates`) and per-image metrics;
    `baseline` gets an interval only."""
    everyone = list(rows) + ([baseline] if baseline is not None else [])
    total, complete, per_bench = replicate_means(everyone, benchmarks, n_boot=n_boot, seed=seed, level=level,
                                                 over_replicates=over_replicates)
    lo_q, hi_q = 100 * (1 - level) / 2, 100 * (1 + level) / 2
    intervals: list[tuple[float, float] | None] = []
    for i in range(len(everyone)):
        if complete[i] and np.isfinite(total[i]).any():
            lo, hi = np.nanpercentile(total[i], [lo_q, hi_q])
            intervals.append((float(lo), float(hi)))
        else:
            intervals.append(None)
    ranked = total[:len(rows)]
    if len(rows):
        order = np.argsort(np.where(np.isfinite(ranked), ranked, np.inf), axis=0, kind="stable")
        ranks = np.empty_like(order)
        np.put_along_axis(ranks, order, np.arange(len(rows))[:, None].repeat(n_boot, axis=1), axis=0)
        rank_probability = (ranks == np.arange(len(rows))[:, None]).mean(axis=1).tolist()
        beats_next = (ranked[:-1] < ranked[1:]).mean(axis=1).tolist()
    else:
        rank_probability, beats_next = [], []
    return Bootstrap(n_boot=n_boot, level=level, mean_interval=intervals[:len(rows)],
                     benchmark_interval=per_bench[:len(rows)], rank_probability=rank_probability,
                     beats_next=beats_next, baseline_interval=intervals[len(rows)] if baseline is not None else None)


def kendall_tau(order: Sequence[str], reference: Sequence[str]) -> float | None:
    """Kendall's tau between two orders of the same items (those in both; no ties): 1 identical, -1 reversed."""
    common = [x for x in order if x in set(reference)]
    pos = {x: i for i, x in enumerate(x for x in reference if x in set(common))}
    n = len(common)
    if n < 2:
        return None
    concordant = sum(1 if pos[common[i]] < pos[common[j]] else -1 for i in range(n) for j in range(i + 1, n))
    return concordant / (n * (n - 1) / 2)


def _half_order(means: Mapping[str, Sequence[float]], half: Sequence[int]) -> list[str]:
    """The datasets ranked by their mean over the runs `half` (ascending, ties by name: the paper's rule)."""
    return sorted(means, key=lambda d: (float(np.mean([means[d][r] for r in half])), d))


def balanced_splits(n: int, *, limit: int = 200, seed: int = 0) -> tuple[list[tuple[tuple[int, ...], ...]], str]:
    """Disjoint halves of `n` runs, n // 2 each (with odd n one run sits out), each unordered pair once: all of
    them ("all") where there are at most `limit`, else `limit` drawn at random with a seeded generator ("random")."""
    h = n // 2
    pairs = [(a, b) for a in itertools.combinations(range(n), h)
             for b in itertools.combinations([r for r in range(n) if r not in a], h) if a < b]
    if len(pairs) <= limit:
        return pairs, "all"
    pick = np.random.default_rng([seed, 104729]).choice(len(pairs), size=limit, replace=False)
    return [pairs[i] for i in sorted(pick)], "random"


def noise_ceiling(means: Mapping[str, Sequence[float | None]], *, top: int = 3, limit: int = 200,
                  seed: int = 0) -> dict | None:
    """How well two full rankings that differ only in their seeds agree: `means` {dataset: its mean error in
    each seed replicate, replicate 0 first}; the datasets ranked by their mean over each of two disjoint halves
    of the replicates (`balanced_splits`: with 2 replicates, replicate 0 against 1), and the two orders compared.
    Returns {"replicates", "half", "splits", "split_rule", "datasets", "kendall_tau" (mean over the splits),
    "kendall_tau_range" [min, max], "top_k", "top_k_agreement" (mean share of the top k in common),
    "top_k_identical" (share of splits with the same top k)}; None with fewer than 2 replicates or 2 datasets.
    Datasets without a finite mean in every replicate are left out (`left_out`)."""
    counts = {len(v) for v in means.values()}
    n = max(counts) if counts else 0
    usable = {d: [float(x) for x in v] for d, v in means.items()
              if len(v) == n and all(finite(x) is not None for x in v)}
    if n < 2 or len(usable) < 2:
        return None
    splits, rule = balanced_splits(n, limit=limit, seed=seed)
    k = min(top, len(usable))
    taus, shares, same = [], [], []
    for a, b in splits:
        first, second = _half_order(usable, a), _half_order(usable, b)
        taus.append(kendall_tau(first, second))
        common = len(set(first[:k]) & set(second[:k]))
        shares.append(common / k)
        same.append(common == k)
    return {"replicates": n, "half": n // 2, "splits": len(splits), "split_rule": rule, "datasets": len(usable),
            "left_out": sorted(set(means) - set(usable)), "kendall_tau": float(np.mean(taus)),
            "kendall_tau_range": [float(min(taus)), float(max(taus))], "top_k": k,
            "top_k_agreement": float(np.mean(shares)), "top_k_identical": float(np.mean(same))}
