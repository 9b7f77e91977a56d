"""Dataset statistics for the paper's dataset table and its disparity-distribution figure.

`compute_stats` reads samples in parallel threads (OpenCV decoding and NumPy release the GIL, and nothing has
to be pickled), reduces each sample to a small summary, and merges the summaries. Everything is exact:

* min, max, pixel counts and the histogram come straight from the summaries; the mean is the sum over all
  valid pixels (float64 per sample, summed with `math.fsum`) divided by their number (pooled over pixels).
* The median is exact (NumPy's definition: the mean of the two middle values for an even count). Each float32
  disparity maps to a 32-bit key that sorts like the value; pass one counts keys in 2^20 buckets (their top
  20 bits), which locates the bucket(s) holding the middle rank(s); pass two counts the low 12 bits of the
  keys inside those buckets, which pins the exact value. Pass two reuses values kept from pass one while they
  fit in `cache_values` (64 MiB by default), so small datasets are read once; larger ones re-read only the
  samples whose range reaches the median bucket.
"""
from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait
from dataclasses import dataclass

import numpy as np

from stereo.errors import DatasetError, FormatError

KEY_BITS_LOW = 12                       # bits of a key resolved in pass two
N_BUCKETS = 1 << (32 - KEY_BITS_LOW)    # pass-one buckets
SIGN = np.uint32(0x80000000)


def compute_stats(dataset, limit: int | None = None, workers: int = 2, bins=None,
                  progress: Callable[[Iterable], Iterable] | None = None,
                  cache_values: int = 1 << 24) -> dict:
    """Statistics of a dataset's ground truth, in the JSON shape of `orchestrate datasets stats --json`:

    {"format", "samples", "resolutions": {"WxH": count}, "valid_pixels", "nocc_pixels",
     "disparity": {"min", "max", "mean", "median"}, "histogram": {"edges", "counts"}}

    Disparity figures are over all valid GT pixels of the samples read (None when there are none).
    limit: read N samples spread evenly over the dataset (indices floor(i * len / N)), not the first N, so a
    dataset sorted by scene is represented by all its scenes. None reads every sample.
    workers: reading threads (<= 1: in the calling thread).
    bins: None for 1-px bins, a number for that bin width in px (bins [k*w, (k+1)*w) spanning the data), or a
    sequence of edges (counted as `np.histogram` does; values outside are left out).
    progress: wraps an iterable of finished samples (it has `len`), e.g. `orchestrator.cli.common.progress`.
    The dataset's transform, if any, is not applied: statistics describe the data on disk.
    """
    raw = dataset.with_transform(None) if getattr(dataset, "transform", None) is not None else dataset
    name = getattr(dataset, "name", "dataset")
    indices = spread_indices(len(raw), limit, name)
    width, edges = _parse_bins(bins, name)
    wrap = progress or (lambda it: it)

    acc = _Accumulator(width, edges)
    cache: dict[int, np.ndarray] = {}
    cached = 0
    ranges: dict[int, tuple[int, int]] = {}
    for pos, summary, values in wrap(_Sized(_parallel(lambda i: _summarise(raw, i, width, edges),
                                                      indices, workers), len(indices))):
        acc.add(pos, summary)
        if summary.valid:
            ranges[pos] = (summary.bucket_lo, summary.bucket_lo + len(summary.buckets) - 1)
            if cached + values.size <= cache_values:
                cache[pos] = values
                cached += values.size

    median = None
    if acc.valid:
        targets = _median_buckets(acc.buckets, acc.valid)
        lo_t, hi_t = min(targets), max(targets)
        refine = {b: np.zeros(1 << KEY_BITS_LOW, np.int64) for b in targets}
        for values in cache.values():
            _count_low_bits(values, refine)
        reread = [indices[p] for p, (lo, hi) in ranges.items() if p not in cache and lo <= hi_t and hi >= lo_t]
        if reread:
            for _, values in wrap(_Sized(_parallel(lambda i: _valid_values(raw, i), reread, workers), len(reread))):
                _count_low_bits(values, refine)
        median = _exact_median(acc.buckets, acc.valid, refine)

    fmt = getattr(getattr(dataset, "family", None), "id", None) or "mix"
    return acc.result(fmt, len(indices), median)


def spread_indices(n: int, limit: int | None, name: str = "dataset") -> list[int]:
    """`limit` indices spread evenly over range(n) (floor(i * n / limit)); all of them when limit is None."""
    if limit is None or limit >= n:
        return list(range(n))
    if limit <= 0:
        raise DatasetError(name, f"limit must be a positive number of samples, got {limit}")
    return [(i * n) // limit for i in range(limit)]


def _parse_bins(bins, name: str) -> tuple[float | None, np.ndarray | None]:
    if bins is None:
        return 1.0, None
    if np.isscalar(bins):
        width = float(bins)
        if not (math.isfinite(width) and width > 0):
            raise DatasetError(name, f"histogram bin width must be positive, got {bins}")
        return width, None
    edges = np.asarray(bins, dtype=np.float64)
    if edges.ndim != 1 or len(edges) < 2 or not np.all(np.diff(edges) > 0) or not np.isfinite(edges).all():
        raise DatasetError(name, "histogram edges must be at least two finite, strictly increasing values")
    return None, edges


@dataclass
class _Summary:
    """What one sample contributes; small (its histograms span only its own value range)."""

    size: str
    valid: int
    nocc: int
    lo: float = math.inf
    hi: float = -math.inf
    total: float = 0.0
    bucket_lo: int = 0
    buckets: np.ndarray | None = None
    bin_lo: int = 0
    hist: np.ndarray | None = None


def _valid_values(dataset, index: int) -> np.ndarray:
    sample = dataset[index]
    values = sample["disp"][sample["valid"]]
    if values.size and not np.isfinite(values).all():
        raise FormatError(f"dataset {getattr(dataset, 'name', '?')!r}, sample {sample['name']!r}",
                          "non-finite disparity at pixels marked valid (decoder bug or corrupt file)")
    return values.astype(np.float32, copy=False)


def _summarise(dataset, index: int, width: float | None, edges: np.ndarray | None):
    sample = dataset[index]
    h, w = sample["disp"].shape
    values = sample["disp"][sample["valid"]]
    if values.size and not np.isfinite(values).all():
        raise FormatError(f"dataset {getattr(dataset, 'name', '?')!r}, sample {sample['name']!r}",
                          "non-finite disparity at pixels marked valid (decoder bug or corrupt file)")
    values = values.astype(np.float32, copy=False)
    s = _Summary(size=f"{w}x{h}", valid=int(values.size), nocc=int(np.count_nonzero(sample["nocc"])))
    if values.size:
        s.lo, s.hi = float(values.min()), float(values.max())
        s.total = float(values.sum(dtype=np.float64))
        buckets = (order_keys(values) >> KEY_BITS_LOW).astype(np.int64)
        s.bucket_lo = int(buckets.min())
        s.buckets = np.bincount(buckets - s.bucket_lo)
        if edges is None:
            bins = np.floor(values / np.float64(width)).astype(np.int64)
            s.bin_lo = int(bins.min())
            s.hist = np.bincount(bins - s.bin_lo)
        else:
            s.hist = np.histogram(values, edges)[0]
    return s, values


class _Accumulator:
    """Merges sample summaries; sums are kept per position so the result does not depend on thread timing."""

    def __init__(self, width: float | None, edges: np.ndarray | None):
        self.width, self.edges = width, edges
        self.sizes: Counter = Counter()
        self.valid = self.nocc = 0
        self.lo, self.hi = math.inf, -math.inf
        self.totals: dict[int, float] = {}
        self.buckets = np.zeros(N_BUCKETS, np.int64)
        self.hist = np.zeros(0 if edges is None else len(edges) - 1, np.int64)
        self.bin_lo = 0

    def add(self, pos: int, s: _Summary) -> None:
        self.sizes[s.size] += 1
        self.nocc += s.nocc
        if not s.valid:
            return
        self.valid += s.valid
        self.lo, self.hi = min(self.lo, s.lo), max(self.hi, s.hi)
        self.totals[pos] = s.total
        self.buckets[s.bucket_lo:s.bucket_lo + len(s.buckets)] += s.buckets
        if self.edges is not None:
            self.hist += s.hist
            return
        if not len(self.hist):
            self.hist, self.bin_lo = s.hist.astype(np.int64), s.bin_lo
            return
        lo = min(self.bin_lo, s.bin_lo)
        hi = max(self.bin_lo + len(self.hist), s.bin_lo + len(s.hist))
        if (lo, hi) != (self.bin_lo, self.bin_lo + len(self.hist)):
            grown = np.zeros(hi - lo, np.int64)
            grown[self.bin_lo - lo:self.bin_lo - lo + len(self.hist)] = self.hist
            self.hist, self.bin_lo = grown, lo
        self.hist[s.bin_lo - self.bin_lo:s.bin_lo - self.bin_lo + len(s.hist)] += s.hist

    def result(self, fmt: str, samples: int, median: float | None) -> dict:
        if self.edges is not None:
            edges = self.edges.tolist()
        elif len(self.hist):
            edges = ((self.bin_lo + np.arange(len(self.hist) + 1)) * self.width).tolist()
        else:
            edges = []
        has = self.valid > 0
        return {
            "format": fmt,
            "samples": samples,
            "resolutions": dict(sorted(self.sizes.items(), key=lambda kv: (-kv[1], kv[0]))),
            "valid_pixels": int(self.valid),
            "nocc_pixels": int(self.nocc),
            "disparity": {"min": self.lo if has else None, "max": self.hi if has else None,
                          "mean": math.fsum(self.totals[p] for p in sorted(self.totals)) / self.valid if has else None,
                          "median": median},
            "histogram": {"edges": edges, "counts": [int(c) for c in self.hist]},
        }


def order_keys(values: np.ndarray) -> np.ndarray:
    """uint32 keys that sort like the float32 values (negatives flipped, positives offset by the sign bit)."""
    bits = np.ascontiguousarray(values, dtype=np.float32).view(np.uint32)
    return np.where(bits & SIGN, ~bits, bits | SIGN)


def key_value(key: int) -> float:
    """The float32 value of an `order_keys` key."""
    key = np.uint32(key)
    bits = key & np.uint32(0x7FFFFFFF) if key & SIGN else ~key
    return float(np.array([bits], np.uint32).view(np.float32)[0])


def _median_buckets(buckets: np.ndarray, n: int) -> set[int]:
    cum = np.cumsum(buckets)
    return {int(np.searchsorted(cum, r, side="right")) for r in ((n - 1) // 2, n // 2)}


def _count_low_bits(values: np.ndarray, refine: dict[int, np.ndarray]) -> None:
    keys = order_keys(values)
    high = keys >> KEY_BITS_LOW
    for bucket, counts in refine.items():
        low = keys[high == bucket] & np.uint32((1 << KEY_BITS_LOW) - 1)
        counts += np.bincount(low.astype(np.int64), minlength=len(counts))


def _exact_median(buckets: np.ndarray, n: int, refine: dict[int, np.ndarray]) -> float:
    cum = np.cumsum(buckets)

    def value_at(rank: int) -> float:
        b = int(np.searchsorted(cum, rank, side="right"))
        within = rank - (int(cum[b - 1]) if b else 0)
        low = int(np.searchsorted(np.cumsum(refine[b]), within, side="right"))
        return key_value((b << KEY_BITS_LOW) | low)

    a, b = value_at((n - 1) // 2), value_at(n // 2)
    return a if a == b else (a + b) / 2.0


class _Sized:
    """An iterator with a length, so a progress bar knows its total."""

    def __init__(self, it: Iterator, n: int):
        self._it, self._n = it, n

    def __iter__(self):
        return self._it

    def __len__(self) -> int:
        return self._n


def _parallel(fn: Callable[[int], object], indices: Sequence[int], workers: int) -> Iterator[tuple[int, object]]:
    """Yield (position, fn(indices[position]) unpacked) in completion order, with few results in flight."""
    def unpack(pos, result):
        return (pos, *result) if isinstance(result, tuple) else (pos, result)

    if workers <= 1:
        for pos, i in enumerate(indices):
            yield unpack(pos, fn(i))
        return
    with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="stats") as pool:
        pending = {}
        todo = iter(enumerate(indices))
        try:
            for pos, i in todo:
                pending[pool.submit(fn, i)] = pos
                if len(pending) >= 2 * workers:
                    break
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    pos = pending.pop(fut)
                    yield unpack(pos, fut.result())
                    nxt = next(todo, None)
                    if nxt is not None:
                        pending[pool.submit(fn, nxt[1])] = nxt[0]
        finally:
            for fut in pending:
                fut.cancel()
