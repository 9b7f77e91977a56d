"""Typed access to the loaded YAML data: every check raises a ConfigError at the key path and its line."""
from __future__ import annotations

import os
import shlex
from pathlib import Path
from typing import Iterable

from orchestrator.config.errors import ConfigError, fmt_path, line_of
from orchestrator.config.keys import Section


class Reader:
    """Walks the loaded data with the line map, raising ConfigError with locations."""

    def __init__(self, source: str, lines: dict, base_dir: Path):
        self.source, self.lines, self.base_dir = source, lines, base_dir

    def line(self, path: tuple) -> int | None:
        return line_of(self.lines, path)

    def fail(self, path: tuple, message: str):
        raise ConfigError(message, source=self.source, line=self.line(path), key=fmt_path(path))

    def mapping(self, value, path, allowed: Iterable[str], required: Iterable[str] = ()) -> dict:
        if value is None:
            value = {}
        if not isinstance(value, dict):
            self.fail(path, f"expected a mapping, got {type(value).__name__}")
        allowed = set(allowed)
        for key in value:
            if key not in allowed:
                self.fail(path + (key,), f"unknown key {key!r}; allowed here: {', '.join(sorted(allowed))}")
        for key in required:
            if value.get(key) is None:
                self.fail(path + (key,) if key in value else path, f"missing value for {key!r}")
        return value

    def section(self, value, path, section: Section) -> dict:
        """A mapping with the keys the section table allows and requires."""
        return self.mapping(value, path, section.allowed, section.required)

    def typed(self, value, path, types, what: str):
        if isinstance(value, bool) and bool not in (types if isinstance(types, tuple) else (types,)):
            self.fail(path, f"expected {what}, got {value!r}")
        if not isinstance(value, types):
            self.fail(path, f"expected {what}, got {type(value).__name__} {value!r}")
        return value

    def string(self, value, path):
        return self.typed(value, path, str, "a string")

    def integer(self, value, path, minimum: int | None = None):
        v = self.typed(value, path, int, "an integer")
        if minimum is not None and v < minimum:
            self.fail(path, f"must be at least {minimum}, got {v}")
        return v

    def number(self, value, path, positive: bool = False):
        v = float(self.typed(value, path, (int, float), "a number"))
        if positive and not v > 0:
            self.fail(path, f"must be positive, got {v}")
        return v

    def boolean(self, value, path):
        return self.typed(value, path, bool, "true or false")

    def path(self, value, path) -> Path:
        p = Path(os.path.expanduser(self.string(value, path)))
        return p if p.is_absolute() else (self.base_dir / p)

    def command(self, value, path) -> tuple[str, ...]:
        if isinstance(value, str):
            try:
                parts = shlex.split(value)
            except ValueError as exc:
                self.fail(path, f"cannot split the command: {exc}")
        elif isinstance(value, list) and all(isinstance(v, (str, int, float)) for v in value):
            parts = [str(v) for v in value]
        else:
            self.fail(path, "expected a command: a list of arguments or one string (split like a shell, never run "
                            "by one)")
        if not parts:
            self.fail(path, "empty command")
        return tuple(parts)
