"""Where a configuration mistake is: the error type, key paths (`train[3].root`) and their YAML lines."""
from __future__ import annotations

from typing import Mapping

from stereo.errors import StereoError


class ConfigError(StereoError):
    """A configuration mistake, located by file, line and key path."""

    def __init__(self, message: str, *, source: str | None = None, line: int | None = None, key: str | None = None):
        where = source or "configuration"
        if line is not None:
            where += f", line {line}"
        if key:
            where += f", key {key}"
        self.source, self.line, self.key = source, line, key
        super().__init__(f"{where}: {message}")


def fmt_path(path: tuple) -> str:
    s = ""
    for p in path:
        s += f"[{p}]" if isinstance(p, int) else (f".{p}" if s else str(p))
    return s or "(top level)"


def key_path(key: str, *more) -> tuple:
    """The key path tuple of a `fmt_path` string (`train[2]` -> ("train", 2)), with `more` appended."""
    out: list = []
    for part in key.replace("[", ".[").split("."):
        if part.startswith("["):
            out.append(int(part[1:-1]))
        elif part:
            out.append(part)
    return tuple(out) + more


def line_of(lines: Mapping, path: tuple) -> int | None:
    while path not in lines and path:
        path = path[:-1]
    return lines.get(path)
