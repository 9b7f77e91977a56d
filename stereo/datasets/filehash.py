"""Content hashes of data files, cached per machine by stat (the way DVC's state cache works).

A dataset's identity is its files' relative paths, sizes and content hashes: copying or moving the data (`cp -r`,
`rsync` without `-t`, another machine) keeps every key, an edit changes only what depends on the edited file.
Reading every byte of a SceneFlow-sized tree (308k files, hundreds of GB) on every plan is not practical, so:

- A file's hash is remembered in a small SQLite file per machine, keyed by (device, inode) and valid while the
  file's (size, mtime_ns) are the ones it was taken with. The stat decides only whether a remembered hash may be
  used, never what the identity is: a copy has new inodes, is hashed once, and gets the same hashes.
  Where: `$STEREO_HASH_CACHE` (a file path; `off` for no cache), else `$XDG_CACHE_HOME/stereo-anything/
  file-hashes.sqlite` (default `~/.cache/...`). Per machine on purpose: inodes mean nothing elsewhere, and a
  results folder or store that is copied must not carry it. Deleting it costs one cold scan.
- Modes (`fingerprint:` of a dataset): `sample` (default) hashes the size and three 64 KiB blocks (start,
  middle, end; the whole file when it is at most 192 KiB), so a cold scan reads at most 192 KiB per file;
  `full` hashes every byte, cached the same way; `content` hashes every byte on every scan, trusting no stat (file
  systems that do not keep modification times). What `sample` cannot see: a same-size edit of a large file that
  touches none of the three blocks, made while keeping its mtime; use `full` where that matters.
  `stat` is the old name of the default and means `sample`.
"""
from __future__ import annotations

import hashlib
import os
import sqlite3
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

MODES = ("sample", "full", "content")
ALIASES = {"stat": "sample"}       # the default's name before fingerprints were by content
BLOCK = 64 * 1024                  # bytes per sampled block
SAMPLED = 3                        # blocks read in `sample` mode (start, middle, end)


def canonical_mode(mode: str) -> str:
    return ALIASES.get(mode, mode)


def hash_file(path, mode: str = "sample", size: int | None = None) -> str:
    """The content hash of one file (blake2b, 32 hex digits): every byte (`full`, `content`), or the size and
    three blocks (`sample`; every byte for files of at most SAMPLED * BLOCK bytes)."""
    mode = canonical_mode(mode)
    h = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as fh:
        if size is None:
            size = os.fstat(fh.fileno()).st_size
        if mode != "sample" or size <= SAMPLED * BLOCK:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
            return h.hexdigest()
        h.update(f"sample:{size}:".encode())
        for offset in (0, (size - BLOCK) // 2, size - BLOCK):
            fh.seek(offset)
            h.update(fh.read(BLOCK))
    return h.hexdigest()


def cache_path() -> Path | None:
    """Where this machine's hash cache lives (None: `STEREO_HASH_CACHE=off`)."""
    env = os.environ.get("STEREO_HASH_CACHE")
    if env:
        return None if env.lower() in ("off", "0", "none") else Path(env)
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "stereo-anything" / "file-hashes.sqlite"


class HashCache:
    """Remembered hashes in one SQLite file: rows (device, inode, mode) -> (size, mtime_ns, hash, path), looked up
    in batches and written in one transaction per call. An unusable cache file (read-only home, corrupt) leaves
    hashing correct, only uncached."""

    def __init__(self, path: Path | None):
        self.path = path
        self.hits = self.misses = 0

    def _connect(self) -> sqlite3.Connection:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        con = sqlite3.connect(self.path, timeout=60)
        con.execute("PRAGMA journal_mode=WAL")
        con.execute("CREATE TABLE IF NOT EXISTS hashes (dev INTEGER, ino INTEGER, mode TEXT, size INTEGER, "
                    "mtime_ns INTEGER, hash TEXT, path TEXT, PRIMARY KEY (dev, ino, mode))")
        return con

    def _lookup(self, con, stats: list[os.stat_result], mode: str) -> dict[tuple[int, int], tuple[int, int, str]]:
        found: dict[tuple[int, int], tuple[int, int, str]] = {}
        by_dev: dict[int, list[int]] = {}
        for st in stats:
            by_dev.setdefault(st.st_dev, []).append(st.st_ino)
        for dev, inodes in by_dev.items():
            for i in range(0, len(inodes), 900):
                chunk = inodes[i:i + 900]
                found.update({(dev, ino): (size, mtime, h) for ino, size, mtime, h in con.execute(
                    f"SELECT ino, size, mtime_ns, hash FROM hashes WHERE mode = ? AND dev = ? AND ino IN "
                    f"({','.join('?' * len(chunk))})", [mode, dev, *chunk])})
        return found

    def hashes(self, files: list[tuple[Path, os.stat_result]], mode: str, workers: int = 8) -> list[str]:
        """The content hash of each (path, stat) pair, from the cache where its size and mtime are unchanged; the
        others are read (in `workers` threads: cold scans wait on the disk) and remembered."""
        mode = canonical_mode(mode)
        con = None
        found: dict = {}
        if mode != "content" and self.path is not None and files:
            try:
                con = self._connect()
                found = self._lookup(con, [st for _, st in files], mode)
            except (sqlite3.Error, OSError):
                con, self.path = None, None
        out: list[str | None] = []
        todo: list[int] = []
        for i, (path, st) in enumerate(files):
            hit = found.get((st.st_dev, st.st_ino))
            if hit is not None and hit[0] == st.st_size and hit[1] == st.st_mtime_ns:
                out.append(hit[2])
            else:
                out.append(None)
                todo.append(i)
        self.hits += len(files) - len(todo)
        self.misses += len(todo)
        if todo:
            def one(i: int) -> str:
                path, st = files[i]
                try:
                    return hash_file(path, mode, st.st_size)
                except OSError as exc:   # unreadable: part of the identity, never remembered
                    return f"unreadable:{exc.errno}"
            with ThreadPoolExecutor(max(1, min(workers, len(todo)))) as pool:
                for i, value in zip(todo, pool.map(one, todo)):
                    out[i] = value
        if con is not None:
            try:
                with con:
                    con.executemany("INSERT OR REPLACE INTO hashes VALUES (?, ?, ?, ?, ?, ?, ?)", [
                        (files[i][1].st_dev, files[i][1].st_ino, mode, files[i][1].st_size,
                         files[i][1].st_mtime_ns, out[i], str(files[i][0]))
                        for i in todo if not out[i].startswith("unreadable")])
            except sqlite3.Error:
                self.path = None
            finally:
                con.close()
        return out  # type: ignore[return-value]


def hash_cache() -> HashCache:
    """The machine's hash cache (see the module docstring for where it lives)."""
    return HashCache(cache_path())
