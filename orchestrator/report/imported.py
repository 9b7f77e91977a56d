"""Read published or external results from a CSV file, all or nothing.

Columns: `name,kind,datasets,<benchmark>...` — kind is baseline, single, mix or method; datasets is
`+`-separated (one for single, at least one for mix, none for baseline and method); benchmark columns (ids such
as kitti12 or their short labels such as K12) hold the headline metric in percent; an empty cell or `-` is a
missing value. Blank lines and lines starting with `#` are skipped. Any malformed line rejects the whole file
with its line number, so a half-imported table can never end up in the store.
"""
from __future__ import annotations

import csv
import math
from pathlib import Path

from stereo.errors import FormatError

from orchestrator.report.model import BENCHMARK_LABELS

IMPORT_KINDS = ("baseline", "single", "mix", "method")
REQUIRED = ("name", "kind", "datasets")
MISSING_CELLS = ("", "-", "–", "—")


def _benchmark_ids(header: list[str], path: Path, benchmarks: list[str] | None,
                   labels: dict[str, str]) -> list[str]:
    """Map the benchmark columns to benchmark ids (ids or short labels, case-insensitive)."""
    aliases = {b.lower(): b for b in (benchmarks or BENCHMARK_LABELS)}
    for b, label in {**BENCHMARK_LABELS, **labels}.items():
        if benchmarks is None or b in benchmarks:
            aliases.setdefault(label.lower(), b)
    out = []
    for col in header[len(REQUIRED):]:
        b = aliases.get(col.strip().lower())
        if b is None:
            known = ", ".join(sorted(set(aliases.values())))
            raise FormatError(path, f"line 1: unknown benchmark column {col!r} (known: {known})")
        if b in out:
            raise FormatError(path, f"line 1: benchmark {b!r} appears twice")
        out.append(b)
    return out


def _value(text: str, path: Path, line: int, column: str) -> float | None:
    text = text.strip()
    if text in MISSING_CELLS:
        return None
    try:
        v = float(text)
    except ValueError:
        raise FormatError(path, f"line {line}: {column} is {text!r}, not a number") from None
    if not math.isfinite(v) or not 0 <= v <= 100:
        raise FormatError(path, f"line {line}: {column} = {text} is not a percentage between 0 and 100")
    return v


def _datasets(text: str, kind: str, path: Path, line: int, names: dict[str, str]) -> list[str]:
    parts = [p.strip() for p in text.split("+")] if text.strip() else []
    if any(not p for p in parts):
        raise FormatError(path, f"line {line}: empty dataset name in {text!r} (datasets are '+'-separated)")
    parts = [names.get(p.lower(), p) for p in parts]
    if kind == "single" and len(parts) != 1:
        raise FormatError(path, f"line {line}: a single row names exactly one dataset, got {len(parts)}")
    if kind == "mix" and not parts:
        raise FormatError(path, f"line {line}: a mix row names its datasets ('+'-separated)")
    if kind in ("baseline", "method") and parts:
        raise FormatError(path, f"line {line}: a {kind} row has no datasets (got {text!r})")
    if len(set(parts)) != len(parts):
        raise FormatError(path, f"line {line}: a dataset is named twice in {text!r}")
    return parts


def read_results_csv(path, *, source: str | None = None, benchmarks: list[str] | None = None,
                     labels: dict[str, str] | None = None, dataset_names: dict[str, str] | None = None) -> list[dict]:
    """Rows for `Store.add_imported`: {name, kind, datasets, metrics, source}. Raises `FormatError` naming the
    file and line of the first problem; nothing is returned (so nothing is imported) unless every line is valid.

    benchmarks: the experiment's benchmark ids (None: the paper's four); labels: {benchmark id: short label};
    dataset_names: {label or name, lower case: dataset name}, so `FSD` and `FoundationStereo` are one dataset.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise FormatError(path, "file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise FormatError(path, f"cannot read: {exc}") from None
    lines = [(i + 1, ln) for i, ln in enumerate(text.splitlines()) if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise FormatError(path, "empty file (expected a header name,kind,datasets,<benchmarks>)")
    reader = csv.reader([ln for _, ln in lines])
    header = [h.strip() for h in next(reader)]
    if [h.lower() for h in header[:len(REQUIRED)]] != list(REQUIRED) or len(header) <= len(REQUIRED):
        raise FormatError(path, f"line {lines[0][0]}: header must be name,kind,datasets,<benchmark>... "
                                f"(got {','.join(header)})")
    bench = _benchmark_ids(header, path, benchmarks, labels or {})
    names = dataset_names or {}
    source = source if source is not None else path.stem
    rows, seen = [], {}
    for (line, _), cells in zip(lines[1:], reader):
        if len(cells) != len(header):
            raise FormatError(path, f"line {line}: {len(cells)} fields, the header has {len(header)}")
        name, kind = cells[0].strip(), cells[1].strip().lower()
        if not name:
            raise FormatError(path, f"line {line}: empty name")
        if kind not in IMPORT_KINDS:
            raise FormatError(path, f"line {line}: kind {cells[1]!r} is not one of {', '.join(IMPORT_KINDS)}")
        datasets = _datasets(cells[2], kind, path, line, names)
        metrics = {b: _value(v, path, line, h) for b, v, h in zip(bench, cells[3:], header[3:])}
        if all(v is None for v in metrics.values()):
            raise FormatError(path, f"line {line}: no benchmark value")
        identity = (name, kind, tuple(datasets))
        if identity in seen:
            raise FormatError(path, f"line {line}: repeats line {seen[identity]} ({name}, {kind})")
        seen[identity] = line
        rows.append({"name": name, "kind": kind, "datasets": datasets, "source": source,
                     "metrics": {b: v for b, v in metrics.items() if v is not None}})
    if not rows:
        raise FormatError(path, "no result rows under the header")
    return rows
