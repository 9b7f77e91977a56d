"""Reading a configuration file: bytes → UTF-8 text → YAML with the line of every key (duplicate keys refused),
`--set KEY.PATH=VALUE` overrides, then validation (orchestrator.config.parse) and the command-line options that
replace configured values (--results, --store / $STEREO_STORE_URL, --executor)."""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Iterable

import yaml

from orchestrator.config.errors import ConfigError, fmt_path
from orchestrator.config.model import ExperimentConfig
from orchestrator.config.parse import parse_config
from orchestrator.config.store_url import command_line_store
from orchestrator.secrets import register_text

DEFAULT_CONFIG = "experiments.yaml"
DEMO_CONFIG = "demo.yaml"


def line_map(node, path: tuple = (), out: dict | None = None) -> dict:
    """Map each key path (tuple of keys / indices) to its 1-based line in the YAML text."""
    out = {} if out is None else out
    out.setdefault(path, node.start_mark.line + 1)
    if isinstance(node, yaml.MappingNode):
        for key_node, value_node in node.value:
            key = key_node.value
            out[path + (key,)] = key_node.start_mark.line + 1
            line_map(value_node, path + (key,), out)
            out[path + (key,)] = key_node.start_mark.line + 1
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            line_map(item, path + (i,), out)
    return out


def reject_duplicate_keys(node, path: tuple, source: str) -> None:
    """YAML lets a later key silently replace an earlier one (`iters:` twice): refuse, naming both lines."""
    if isinstance(node, yaml.MappingNode):
        seen: dict = {}
        for key_node, value_node in node.value:
            key = key_node.value
            if key in seen:
                raise ConfigError(f"key {key!r} is given twice, on lines {seen[key]} and "
                                  f"{key_node.start_mark.line + 1} (YAML would silently keep the last)",
                                  source=source, line=key_node.start_mark.line + 1, key=fmt_path(path + (key,)))
            seen[key] = key_node.start_mark.line + 1
            reject_duplicate_keys(value_node, path + (key,), source)
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            reject_duplicate_keys(item, path + (i,), source)


def apply_override(data: dict, assignment: str) -> None:
    """Apply one `key.path=value` (value parsed as YAML) to the loaded data, in place.

    List items are addressed by index or by their `name`/`label` (`train.FSD.root=/data/fsd`)."""
    if "=" not in assignment:
        raise ConfigError(f"--set {assignment!r}: expected KEY.PATH=VALUE")
    key, text = assignment.split("=", 1)
    parts = [p for p in key.strip().split(".") if p]
    if not parts:
        raise ConfigError(f"--set {assignment!r}: empty key")
    register_text(text)   # a password in a value that does not parse still reaches the error message in pieces
    try:
        value = yaml.safe_load(text) if text.strip() else None
    except yaml.YAMLError as exc:
        raise ConfigError(f"--set {key}: cannot parse value {text!r}: {exc}") from None
    node: Any = data
    for i, part in enumerate(parts):
        last = i == len(parts) - 1
        if isinstance(node, list):
            idx = None
            if part.lstrip("-").isdigit():
                idx = int(part)
            else:
                for j, item in enumerate(node):
                    if isinstance(item, dict) and part in (item.get("name"), item.get("label")):
                        idx = j
            if idx is None or not -len(node) <= idx < len(node):
                raise ConfigError(f"--set {key}: no list item {part!r} under {'.'.join(parts[:i]) or 'top level'}")
            if last:
                node[idx] = value
            else:
                node = node[idx]
        elif isinstance(node, dict):
            if last:
                node[part] = value
            else:
                if node.get(part) is None:
                    node[part] = {}
                node = node[part]
        else:
            raise ConfigError(f"--set {key}: {'.'.join(parts[:i])} is not a mapping or list")


# ---------------------------------------------------------------------------------------------- loading

def load_config(path, overrides: Iterable[str] = (), *, results_dir=None, store_url=None,
                executor: str | None = None) -> ExperimentConfig:
    """Read, override and validate a configuration file; relative roots are relative to the file's folder."""
    path = Path(path)
    try:
        raw_bytes = path.read_bytes()
    except FileNotFoundError:
        raise ConfigError(f"configuration file {path} not found (give --config FILE)") from None
    except OSError as exc:
        raise ConfigError(f"cannot read {path}: {exc}") from None
    try:
        text = raw_bytes.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw_bytes[:exc.start].count(b"\n") + 1
        raise ConfigError(f"not UTF-8 text (byte {raw_bytes[exc.start]:#04x} at offset {exc.start}); save the file "
                          f"as UTF-8", source=str(path), line=line) from None
    try:
        node = yaml.compose(text, Loader=yaml.SafeLoader)
        data = yaml.safe_load(text)
    except yaml.MarkedYAMLError as exc:
        line = exc.problem_mark.line + 1 if exc.problem_mark else None
        raise ConfigError(f"not valid YAML: {exc.problem}", source=str(path), line=line) from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"not valid YAML: {exc}", source=str(path)) from None
    if node is not None:
        reject_duplicate_keys(node, (), str(path))
    lines = line_map(node) if node is not None else {}
    overrides = list(overrides)
    if overrides and isinstance(data, dict):
        for assignment in overrides:
            apply_override(data, assignment)
    if executor and isinstance(data, dict):
        data.setdefault("executor", {})
        if data["executor"] is None:
            data["executor"] = {}
        data["executor"]["kind"] = executor
    config = parse_config(data, source=str(path), lines=lines, base_dir=path.resolve().parent, path=path)
    changes: dict[str, Any] = {"lines": lines}
    if results_dir is not None:
        changes["results_dir"] = Path(results_dir)
    store_url = command_line_store(store_url)
    if store_url is not None:
        changes["store_url"] = store_url
    return dataclasses.replace(config, **changes)


def config_path_from_args(args) -> Path:
    """--config, else RESULTS/demo.yaml when it exists, else experiments.yaml in the working folder."""
    if getattr(args, "config", None):
        return Path(args.config)
    results = getattr(args, "results", None)
    if results and (Path(results) / DEMO_CONFIG).exists():
        return Path(results) / DEMO_CONFIG
    return Path(DEFAULT_CONFIG)


def load_config_from_args(args) -> ExperimentConfig:
    """The configuration the global options name (--config, --results, --store, --executor, --set)."""
    path = config_path_from_args(args)
    results = getattr(args, "results", None)
    config = load_config(path, getattr(args, "overrides", None) or (), results_dir=results,
                         store_url=getattr(args, "store", None), executor=getattr(args, "executor", None))
    if results is None and config.results_dir == Path("results") and path.name == DEMO_CONFIG:
        config = dataclasses.replace(config, results_dir=path.parent)
    return config
