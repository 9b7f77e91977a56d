"""The JSON Schema of experiments.yaml (draft 2020-12), made from the section tables the validators use
(orchestrator.config.keys) and the registries of formats, models and protocols: `orchestrate config schema`.

Editors that speak the YAML language server complete keys and flag typos when a configuration starts with
`# yaml-language-server: $schema=PATH` (relative to the configuration). The schema states what a schema can
(keys, types, ranges, enums, required keys, either-or); the validator also checks what needs the whole
document or the disk (unique names, roots, file lists) and locates every mistake by line.
"""
from __future__ import annotations

import json
from pathlib import Path

from orchestrator.config.parse import TOP

SCHEMA_FILE = "experiments.schema.json"
DIALECT = "https://json-schema.org/draft/2020-12/schema"


def experiment_schema() -> dict:
    """The schema as data (the registries are read now: models, formats and protocols as installed)."""
    defs: dict = {}
    body = TOP.json_schema(defs)
    return {"$schema": DIALECT, "title": "orchestrate experiment configuration", **body, "$defs": defs}


def schema_text() -> str:
    return json.dumps(experiment_schema(), indent=2, ensure_ascii=False) + "\n"


def schema_comment(schema_path: str) -> str:
    """The first line of a configuration that names its schema for the YAML language server."""
    return f"# yaml-language-server: $schema={schema_path}\n"


def write_schema(path: Path) -> bool:
    """Write the schema to `path` unless it already holds it; True when written."""
    path = Path(path)
    text = schema_text()
    if path.is_file() and path.read_text(encoding="utf-8") == text:
        return False
    path.write_text(text, encoding="utf-8")
    return True
