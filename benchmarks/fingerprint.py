"""Planning the paper's configuration over a large tree: seconds and `stat` calls, cold and warm.

1. The quick demo corpus is rendered into a temporary folder (every dataset of experiments.yaml in its native
   layout, or the `list` layout where the format has no writer), then the samples of the pretraining and
   training sets are multiplied as empty files (a sample's files renamed by frame number) until the tree holds
   at least --files files.
2. experiments.yaml is loaded with each dataset pointed at its stand-in, and the full plan of `mix --up-to 11`
   (rank plan + MIX_1..MIX_11 plan) is built: cold (a freshly loaded configuration: every dataset discovered and
   fingerprinted once), warm (a second plan with the same loaded configuration, as `mix` builds after `rank`),
   and cold again with `fingerprint: content` on every dataset. `stat` calls are counted at the Python level
   (os.stat / os.lstat, which pathlib, os.path and the families go through); directory listings are not stats.

3. `--real N`: a dataset of N real-sized files instead (random bytes, 1-3 MB each, in `list` layout: left,
   right, disparity per sample), fingerprinted by content (`stereo.datasets.filehash`) in each mode: cold (an
   empty per-machine hash cache and the files evicted from the page cache with posix_fadvise, as after a copy
   to new storage), warm (the hash cache filled: one stat per file), and after `cp -r` (new inodes: hashed
   again, from the page cache); beside the previous release's mtime fingerprint (stat only). Figures per file
   are extrapolated to SceneFlow (308k files).

    python benchmarks/fingerprint.py [--files 300000] [--keep]
    python benchmarks/fingerprint.py --real 3000
"""
from __future__ import annotations

import argparse
import os
import re
import shutil
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import yaml  # noqa: E402

from orchestrator.config import load_config  # noqa: E402
from orchestrator.demo.corpus import build_demo_corpus  # noqa: E402
from orchestrator.planning.plan import Planner  # noqa: E402


class StatCounter:
    """Counts os.stat and os.lstat calls while active (the calls still go to the real functions)."""

    def __init__(self):
        self.calls = 0
        self._real = (os.stat, os.lstat)

    def __enter__(self):
        real_stat, real_lstat = self._real

        def stat(*a, **k):
            self.calls += 1
            return real_stat(*a, **k)

        def lstat(*a, **k):
            self.calls += 1
            return real_lstat(*a, **k)

        os.stat, os.lstat = stat, lstat
        return self

    def __exit__(self, *exc):
        os.stat, os.lstat = self._real


def multiply(spec: dict, copies: int) -> int:
    """Add `copies` renamed copies (empty files) of every sample of a dataset; returns the files added."""
    from stereo.datasets import build_dataset
    options = dict(spec.get("options") or {})
    ds = build_dataset(spec["format"], spec["root"], **options)
    added = 0
    for files in ds.files:
        digits = list(re.finditer(r"\d+", files.left.stem))
        if not digits:
            continue
        run = digits[-1]
        for c in range(1, copies + 1):
            new = str(int(run.group()) + c * 100000).zfill(len(run.group()))
            for path in files.paths():
                if run.group() not in path.name:
                    continue
                target = path.with_name(path.name.replace(run.group(), new, 1))
                if not target.exists():
                    target.touch()
                    added += 1
        if spec["format"] == "list":
            break  # the list layout names its files in a text file: nothing to discover
    return added


def count_files(root: Path) -> int:
    return sum(len(files) for _, _, files in os.walk(root))


def paper_config(base: Path, corpus: dict, *, content: bool) -> Path:
    """experiments.yaml with every dataset pointed at its stand-in (format and options of the stand-in)."""
    data = yaml.safe_load((REPO / "experiments.yaml").read_text())
    standins = [corpus["pretrain"], *corpus["train"], *corpus["benchmarks"]]
    entries = [data["pretrain"]["dataset"], *data["train"], *data["benchmarks"]]
    assert [e["label"] for e in entries] == [s["label"] for s in standins], "demo corpus and paper differ"
    for entry, standin in zip(entries, standins):
        entry.update(format=standin["format"], root=standin["root"], options=standin.get("options") or {})
        if content:
            entry["fingerprint"] = "content"
    data["results"] = str(base / "results")
    path = base / ("paper-content.yaml" if content else "paper.yaml")
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def plan_all(config) -> int:
    planner = Planner(config)
    plan, _, _ = planner.rank_plan()
    mixes, _ = planner.mix_plan([d.name for d in config.train], len(config.train), ranking_id=None)
    return len(plan.extend(mixes))


def measure(label: str, fn) -> tuple[float, int]:
    with StatCounter() as counter:
        start = time.perf_counter()
        nodes = fn()
        seconds = time.perf_counter() - start
    print(f"{label:<44} {seconds:8.2f} s {counter.calls:>10,} stat calls  ({nodes} nodes)")
    return seconds, counter.calls


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--files", type=int, default=300_000, help="files in the generated tree (at least)")
    parser.add_argument("--keep", action="store_true", help="keep the generated tree")
    parser.add_argument("--real", type=int, default=0, metavar="N",
                        help="instead: N real-sized files (1-3 MB) hashed by content, cold and warm")
    args = parser.parse_args()
    base = Path(tempfile.mkdtemp(prefix="fingerprint-bench-"))
    os.environ["STEREO_HASH_CACHE"] = str(base / "file-hashes.sqlite")   # this run's own, empty at first
    if args.real:
        try:
            return real_files(base, args.real)
        finally:
            shutil.rmtree(base, ignore_errors=True)
    try:
        corpus = build_demo_corpus(base / "corpus", quick=True)
        multipliable = [corpus["pretrain"], *(s for s in corpus["train"] if s["format"] != "list")]
        start = count_files(base / "corpus")
        per_sample_files = sum(len(list(_samples(s))) for s in multipliable) or 1
        copies = max(1, -(-(args.files - start) // per_sample_files))
        copies += copies // 10  # the instereo2k layout (one folder per sample) is not multiplied
        t0 = time.perf_counter()
        for spec in multipliable:
            multiply(spec, copies)
        total = count_files(base / "corpus")
        print(f"tree: {total:,} files ({len(multipliable)} datasets multiplied x{copies + 1}) in "
              f"{time.perf_counter() - t0:.0f} s under {base}")
        path = paper_config(base, corpus, content=False)
        import stereo.models  # noqa: F401  imports outside the measurement (torch, model registry)
        import stereo.train  # noqa: F401
        config = load_config(path)
        cold = measure("cold (fresh configuration)", lambda: plan_all(config))
        warm = measure("warm (same configuration, second plan)", lambda: plan_all(config))
        again = measure("cold again (configuration loaded anew)", lambda: plan_all(load_config(path)))
        content = load_config(paper_config(base, corpus, content=True))
        measure("cold, fingerprint: content", lambda: plan_all(content))
        print(f"warm / cold: {warm[0] / cold[0]:.3f} of the time, {warm[1]} stat calls; a new command pays "
              f"{again[0] / cold[0]:.2f}x the first")
    finally:
        if args.keep:
            print(f"kept {base}")
        else:
            shutil.rmtree(base, ignore_errors=True)


def evict(paths) -> None:
    """Drop the files' pages from the page cache (their next read comes from the disk)."""
    for path in paths:
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        finally:
            os.close(fd)


def real_files(base: Path, n: int) -> None:
    import numpy as np
    from orchestrator.planning.earlier import mtime_fingerprint
    from stereo.datasets import build_dataset
    from stereo.datasets.filehash import hash_cache
    root = base / "data"
    root.mkdir()
    rng = np.random.default_rng(0)
    samples, lines, total = -(-n // 3), [], 0
    t0 = time.perf_counter()
    for i in range(samples):
        names = [f"{i:06d}_l.png", f"{i:06d}_r.png", f"{i:06d}_d.pfm"]
        for name in names:
            size = int(rng.integers(1 << 20, 3 << 20))
            (root / name).write_bytes(rng.bytes(size))
            total += size
        lines.append(" ".join(names))
    (root / "list.txt").write_text("\n".join(lines) + "\n")
    files = [p for p in root.iterdir() if p.suffix in (".png", ".pfm")]
    print(f"tree: {len(files):,} files, {total / 2**30:.2f} GiB (1-3 MB each) written in "
          f"{time.perf_counter() - t0:.0f} s under {root}")
    ds = build_dataset("list", root / "list.txt", decoder="pfm")

    def timed(label: str, fn) -> float:
        files_seen = len(files)
        start = time.perf_counter()
        fn()
        seconds = time.perf_counter() - start
        print(f"{label:<46} {seconds:8.2f} s  {files_seen / seconds:9.0f} files/s  "
              f"SceneFlow (308k files): {seconds / files_seen * 308_000 / 60:7.1f} min")
        return seconds

    evict(files)
    timed("previous release: mtime fingerprint (stat)", lambda: mtime_fingerprint(ds, "stat"))
    results = {}
    for mode in ("sample", "full"):
        os.environ["STEREO_HASH_CACHE"] = str(base / f"hashes-{mode}.sqlite")
        evict(files)
        cold = timed(f"{mode}: cold (empty cache, files not in memory)",
                     lambda: results.setdefault(mode, ds.fingerprint(mode)))
        warm = timed(f"{mode}: warm (hash cache filled)", lambda: ds.fingerprint(mode))
        assert ds.fingerprint(mode) == results[mode]
        print(f"{'':<46} warm / cold: {warm / cold:.4f}")
    copy = base / "copy"
    shutil.copytree(root, copy, copy_function=shutil.copyfile)        # cp -r: new inodes and mtimes
    copied = build_dataset("list", copy / "list.txt", decoder="pfm")
    os.environ["STEREO_HASH_CACHE"] = str(base / "hashes-sample.sqlite")
    timed("sample: after cp -r (new inodes, in page cache)", lambda: copied.fingerprint("sample"))
    assert copied.fingerprint("sample") == results["sample"], "a copy must keep the fingerprint"
    evict(files)
    timed("content: every byte, every scan (no cache)", lambda: ds.fingerprint("content"))
    print(f"hash cache: {hash_cache().path} ({Path(hash_cache().path).stat().st_size / 1024:.0f} KiB for "
          f"{2 * len(files):,} entries)")


def _samples(spec: dict):
    from stereo.datasets import build_dataset
    for files in build_dataset(spec["format"], spec["root"], **dict(spec.get("options") or {})).files:
        yield from files.paths()


if __name__ == "__main__":
    main()
