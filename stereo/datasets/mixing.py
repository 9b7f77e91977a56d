"""Training mixes: several datasets seen as one, by plain concatenation (the paper) or by per-source shares.

A `MixedDataset` has the `StereoDataset` interface, so the trainer does not know it holds a mix: global index
i addresses the concatenation of the children (child k holds indices offsets[k] .. offsets[k+1]-1), `len` is
the number of distinct samples, and `epoch_order(seed, epoch)` lists the `len` global indices one epoch visits
(the trainer maps position p to epoch_order(seed, p // len)[p % len]): a permutation for `concat`,
share-driven draws for `weighted`.
"""
from __future__ import annotations

import bisect
import hashlib
from collections.abc import Mapping, Sequence

import numpy as np

from stereo.datasets.base import Sample, SampleFiles, Transform
from stereo.errors import DatasetError


class MixedDataset:
    """Several datasets behind one index space; `shares` None means plain concatenation.

    `ds[i]` and `ds[(i, seed)]` forward to the child holding global index i (with its local index); with a
    transform and a plain int key, the seed derives from (mix seed, global index) as `StereoDataset` does.
    """

    def __init__(self, datasets: Sequence, shares: Sequence[float] | Mapping[str, float] | None = None, *,
                 name: str | None = None, transform: Transform | None = None, seed: int = 0):
        self.datasets = list(datasets)
        if not self.datasets:
            raise DatasetError(name or "mix", "a mix needs at least one dataset")
        names = [d.name for d in self.datasets]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise DatasetError(name or "+".join(names), f"datasets named twice in one mix: {', '.join(dup)}")
        empty = [d.name for d in self.datasets if len(d) == 0]
        if empty:
            raise DatasetError(empty[0], "an empty dataset cannot be part of a mix")
        self.name = name or "+".join(names)
        self.offsets = np.concatenate([[0], np.cumsum([len(d) for d in self.datasets])]).astype(np.int64)
        self.shares = None if shares is None else _normalise_shares(self.name, names, shares)
        self.transform = transform
        self.seed = seed

    # -- the StereoDataset interface -------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self.offsets[-1])

    def locate(self, index: int) -> tuple[int, int]:
        """(child number, local index) of global `index` (negative counts from the end, as lists do)."""
        n = len(self)
        if index < 0:
            index += n
        if not 0 <= index < n:
            raise IndexError(f"index {index} out of range for mix {self.name!r} of {n} samples")
        k = bisect.bisect_right(self.offsets, index) - 1
        return k, int(index - self.offsets[k])

    def __getitem__(self, key) -> Sample:
        index, seed = key if isinstance(key, tuple) else (key, None)
        index = int(index)
        k, local = self.locate(index)
        child = self.datasets[k]
        if self.transform is None:
            return child[(local, seed)] if seed is not None else child[local]
        if seed is None:
            seed = int.from_bytes(hashlib.blake2b(f"{self.seed}:{index}".encode(), digest_size=8).digest(), "little")
        return child[(local, seed)]

    def with_transform(self, transform: Transform | None, seed: int = 0) -> MixedDataset:
        """The same mix with `transform` applied by every child (no rediscovery)."""
        children = [d.with_transform(transform, seed) for d in self.datasets]
        return MixedDataset(children, self.shares, name=self.name, transform=transform, seed=seed)

    def epoch_order(self, seed: int, epoch: int) -> np.ndarray:
        """Global indices visited in one epoch, fixed by (seed, epoch).

        concat: a uniform permutation of all samples. weighted: len(self) draws; source k gets
        share_k * len(self) of them, the fractional parts rounded at random so each source's mean count per
        epoch is exactly its expected count; inside a source, samples are drawn without replacement (whole
        permutations repeat when a source is drawn more often than it has samples); then all are shuffled.
        """
        rng = np.random.default_rng([seed, epoch])
        if self.shares is None:
            return rng.permutation(len(self))
        draws = self._draw_counts(rng)
        parts = []
        for k, (child, n) in enumerate(zip(self.datasets, draws)):
            size = len(child)
            rounds = -(-n // size) if n else 0
            local = np.concatenate([rng.permutation(size) for _ in range(rounds)])[:n] if rounds else \
                np.empty(0, np.int64)
            parts.append(local + self.offsets[k])
        order = np.concatenate(parts).astype(np.int64)
        return order[rng.permutation(len(order))]

    def _draw_counts(self, rng: np.random.Generator) -> np.ndarray:
        expected = np.asarray(self.shares) * len(self)
        counts = np.floor(expected).astype(np.int64)
        remainder = expected - counts
        missing = len(self) - int(counts.sum())
        if missing > 0:
            # Systematic sampling over the remainders: source k gets its extra draw with probability
            # remainder_k, and the total is exactly len(self).
            edges = np.cumsum(remainder)
            edges[-1] = np.inf  # rounding in the cumulative sum must not lose the last pick
            picks = rng.random() + np.arange(missing)
            counts += np.bincount(np.searchsorted(edges, picks, side="right"), minlength=len(counts))[:len(counts)]
        return counts

    def fingerprint(self, mode: str = "sample") -> str:
        """Hash of the children's fingerprints in order (and the shares when weighted): content only, like
        `StereoDataset.fingerprint`, so renaming a dataset in the configuration keeps the mix's key."""
        h = hashlib.sha256(b"weighted" if self.shares is not None else b"concat")
        for child in self.datasets:
            h.update(f"\0{child.fingerprint(mode)}".encode())
        if self.shares is not None:
            h.update(("\0" + ",".join(f"{s:.12g}" for s in self.shares)).encode())
        return h.hexdigest()[:16]

    # -- mix-specific ----------------------------------------------------------------------------------
    def counts(self) -> dict[str, int]:
        """{source name: number of samples it holds}, in mix order."""
        return {d.name: len(d) for d in self.datasets}

    def epoch_counts(self) -> dict[str, float]:
        """{source name: expected draws per epoch}: its share of len(self) (weighted), its size (concat)."""
        if self.shares is None:
            return {k: float(v) for k, v in self.counts().items()}
        return {d.name: float(s * len(self)) for d, s in zip(self.datasets, self.shares)}

    @property
    def files(self) -> list[SampleFiles]:
        """Every child's sample files, in global index order."""
        return [f for d in self.datasets for f in d.files]

    def __repr__(self) -> str:
        kind = "concat" if self.shares is None else "weighted"
        return f"MixedDataset({kind}, {self.name!r}, {self.counts()})"


def _normalise_shares(mix: str, names: list[str], shares) -> list[float]:
    if isinstance(shares, Mapping):
        unknown = sorted(set(shares) - set(names))
        if unknown:
            raise DatasetError(mix, f"shares name datasets not in the mix: {', '.join(unknown)}")
        missing = [n for n in names if n not in shares]
        if missing:
            raise DatasetError(mix, f"no share given for {', '.join(missing)}")
        shares = [shares[n] for n in names]
    values = [float(s) for s in shares]
    if len(values) != len(names):
        raise DatasetError(mix, f"{len(values)} shares for {len(names)} datasets")
    if any(not np.isfinite(v) or v < 0 for v in values) or sum(values) <= 0:
        raise DatasetError(mix, f"shares must be finite, non-negative and not all zero, got {values}")
    total = sum(values)
    return [v / total for v in values]


def concat(datasets: Sequence, *, name: str | None = None) -> MixedDataset:
    """The paper's mix: every sample of every dataset once per epoch, uniformly shuffled together.

    A mix given as a child is flattened into its datasets (MIX_k = MIX_{k-1} ∪ D_k keeps per-source counts).
    """
    flat = []
    for d in datasets:
        if isinstance(d, MixedDataset) and d.shares is None and d.transform is None:
            flat.extend(d.datasets)
        else:
            flat.append(d)
    return MixedDataset(flat, None, name=name)


def weighted(datasets: Sequence, shares: Sequence[float] | Mapping[str, float], *,
             name: str | None = None) -> MixedDataset:
    """Each source gets `shares[k]` (normalised to sum 1; a list in dataset order or {name: share}) of the
    samples drawn per epoch; an epoch draws as many samples as the mix holds, so its length matches a
    concatenation of the same datasets."""
    return MixedDataset(datasets, shares, name=name)
