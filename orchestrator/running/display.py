"""What a run shows on the terminal: progress bars on stderr (stdout stays machine-readable), the scheduler's
live display of running nodes, and the readers it shares with `status` and `logs` (a run's last log record,
durations)."""
from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path
from typing import Iterable

from tqdm import tqdm

from orchestrator.planning.graph import PlanNode


def progress(iterable: Iterable | None = None, total: int | None = None, desc: str = "", **kw) -> tqdm:
    """A progress bar with ETA on stderr (so stdout stays machine-readable); silent when stderr is not a tty
    unless forced by the caller."""
    kw.setdefault("file", sys.stderr)
    kw.setdefault("dynamic_ncols", True)
    kw.setdefault("mininterval", 0.5)
    kw.setdefault("disable", None)  # tqdm: disable on non-tty
    return tqdm(iterable, total=total, desc=desc, **kw)


class Display:
    """Live progress on stderr: an overall bar and one line per running node (iteration, loss, it/s, ETA from
    the run's log.jsonl); plain event lines when stderr is not a terminal."""

    def __init__(self, total: int, enabled: bool = True):
        self.enabled = enabled
        self.total = total
        self._bars: dict[str, object] = {}
        self._overall = None
        self._last = 0.0
        self.tty = enabled and sys.stderr.isatty()
        if self.tty:
            self._overall = progress(total=total, desc="nodes", unit="node", position=0, leave=True, disable=False)

    def event(self, text: str) -> None:
        if not self.enabled:
            return
        if self.tty:
            tqdm.write(text, file=sys.stderr)
        else:
            print(text, file=sys.stderr, flush=True)

    def update(self, done: int, running: dict[str, tuple[PlanNode, Path]], force: bool = False) -> None:
        if not self.tty:
            return
        now = time.monotonic()
        if not force and now - self._last < 0.5:
            return
        self._last = now
        self._overall.n = done
        self._overall.refresh()
        for key in [k for k in self._bars if k not in running]:
            self._bars.pop(key).close()
        for i, (key, (node, run_dir)) in enumerate(running.items()):
            bar = self._bars.get(key)
            total = int(node.spec.get("schedule", {}).get("iters", 0)) or None
            if bar is None:
                bar = self._bars[key] = progress(total=total, desc=node.name, position=i + 1, leave=False,
                                                 disable=False, bar_format="{desc} {bar:20} {n_fmt}/{total_fmt} "
                                                                           "{postfix}")
            rec = last_log_record(run_dir)
            if rec:
                bar.n = int(rec.get("iter", 0))
                parts = [f"loss {rec['loss']:.3f}" if isinstance(rec.get("loss"), (int, float)) else "",
                         f"{rec['it_s']:.2f} it/s" if isinstance(rec.get("it_s"), (int, float)) else "",
                         f"ETA {format_seconds(rec['eta_s'])}" if isinstance(rec.get("eta_s"), (int, float)) else ""]
                bar.set_postfix_str("  ".join(p for p in parts if p), refresh=False)
            bar.refresh()

    def close(self) -> None:
        for bar in self._bars.values():
            bar.close()
        self._bars.clear()
        if self._overall is not None:
            self._overall.close()


def format_seconds(s: float) -> str:
    s = int(max(0, s))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


def last_log_record(run_dir: Path) -> dict | None:
    """The last complete line of a run's log.jsonl (iter, loss, it_s, eta_s), or None."""
    path = Path(run_dir) / "log.jsonl"
    try:
        with open(path, "rb") as fh:
            fh.seek(0, os.SEEK_END)
            size = fh.tell()
            fh.seek(max(0, size - 4096))
            lines = fh.read().decode(errors="replace").splitlines()
    except OSError:
        return None
    for line in reversed(lines):
        try:
            return json.loads(line)
        except ValueError:
            continue
    return None
