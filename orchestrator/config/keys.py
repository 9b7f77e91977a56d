"""What each YAML section may hold, as data: its keys, which are required, what each means and its JSON type.

The validators take their allowed and required keys from these tables (an unknown key or a missing one is then
refused by the very list the schema shows), and `orchestrate config schema` turns them into a JSON Schema
(orchestrator.config.schema). Types and ranges are checked by the validators' own code, which words every
message with its line; the schema repeats them for editors, and a test holds the two to the same answers.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Mapping, Union

Lazy = Union[Any, Callable[[], Any]]   # a value, or a function giving it (registries are read when asked)


def _value(x: Lazy) -> Any:
    return x() if callable(x) else x


@dataclass(frozen=True)
class Key:
    """One key of a section. `nullable`: `key:` without a value means the default. `enum`: the allowed values
    (or a function giving {value: description}). `schema`: further JSON Schema keywords (minimum, items...)."""

    doc: str
    type: str | tuple[str, ...] | None = None
    required: bool = False
    nullable: bool = False
    enum: Lazy = None
    schema: Lazy = None
    section: Section | None = None        # the value is a mapping of its own
    items: Section | Key | None = None    # the value is a list of these

    def json_schema(self, defs: dict) -> dict:
        out: dict[str, Any] = {"description": self.doc}
        types = [self.type] if isinstance(self.type, str) else list(self.type or ())
        if self.section is not None:           # a mapping, or one of `type` (store: URL or a mapping)
            alternatives = [{"type": types[0] if len(types) == 1 else types}] if types else []
            alternatives += [self.section.reference(defs)] + ([{"type": "null"}] if self.nullable else [])
            if len(alternatives) == 1:
                out.update(alternatives[0], description=self.doc)
            else:
                out["anyOf"] = alternatives
            return {**out, **(_value(self.schema) or {})}
        if self.items is not None:
            types = types or ["array"]
            out["items"] = (self.items.reference(defs) if isinstance(self.items, Section)
                            else self.items.json_schema(defs))
        enum = _value(self.enum)
        if enum is not None:
            values = list(enum)
            if isinstance(enum, Mapping):      # registry entries: descriptions for editors (non-standard keyword)
                out["enumDescriptions"] = [str(enum[v]) for v in values]
            out["enum"] = values + ([None] if self.nullable else [])
        if types:
            if self.nullable and "null" not in types:
                types.append("null")
            out["type"] = types[0] if len(types) == 1 else types
        return {**out, **(_value(self.schema) or {})}


@dataclass(frozen=True)
class Section:
    """A mapping of the configuration: its keys (in the order the validator checks them) and rules between
    keys that a JSON Schema can state (each a schema fragment, or a function giving one). `name`: the
    section's entry under `$defs` when several places use it."""

    doc: str
    keys: Mapping[str, Key]
    rules: tuple[Lazy, ...] = ()
    name: str | None = None

    @property
    def allowed(self) -> tuple[str, ...]:
        return tuple(self.keys)

    @property
    def required(self) -> tuple[str, ...]:
        return tuple(k for k, key in self.keys.items() if key.required)

    def plus(self, keys: Mapping[str, Key], *, doc: str | None = None, name: str | None = None) -> Section:
        """The same section with more keys, e.g. a benchmark: a dataset with its benchmark keys."""
        return Section(doc or self.doc, {**self.keys, **keys}, self.rules, name)

    def json_schema(self, defs: dict) -> dict:
        out: dict[str, Any] = {"type": "object", "description": self.doc,
                               "properties": {k: key.json_schema(defs) for k, key in self.keys.items()},
                               "additionalProperties": False}
        if self.required:
            out["required"] = list(self.required)
        rules = [_value(r) for r in self.rules]
        if rules:
            out["allOf"] = rules
        return out

    def reference(self, defs: dict) -> dict:
        """`{"$ref": ...}` to this section under `$defs` (written there once), or the schema itself if unnamed."""
        if self.name is None:
            return self.json_schema(defs)
        if self.name not in defs:
            defs[self.name] = {}              # reserved first: a section may refer to itself
            defs[self.name] = self.json_schema(defs)
        return {"$ref": f"#/$defs/{self.name}"}
