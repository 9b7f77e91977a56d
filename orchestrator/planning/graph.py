"""The run graph's types: a node of work (`PlanNode`), a plan (`Plan`, nodes by key), a node's content key, and
the critical path that orders ready nodes. Below the planner (`plan`) and the segments, which build plans."""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from typing import Iterable

KINDS = ("synth", "pretrain", "finetune", "mix", "segment", "evaluate")
# How keys are derived, recorded on every stored node: "content-1" = dataset fingerprints by content (relative paths,
# sizes, content hashes). Nodes stored before it have none; orchestrator.planning.earlier re-derives their keys.
KEY_SCHEME = "content-1"
TRAINING_KINDS = ("pretrain", "finetune", "mix")
MODEL_ROLES = ("baseline", "single", "mix", "custom")


@dataclass
class PlanNode:
    """One unit of work. `spec` is everything the job needs (plain data); `deps` are keys that must be done
    first; role/label/datasets/k describe the row the node stands for in the experiment's tables."""

    key: str
    kind: str
    name: str
    spec: dict
    deps: list[str]
    role: str
    label: str
    datasets: list[str] = field(default_factory=list)
    k: int | None = None
    ranking_id: int | None = None
    cost: float = 1.0                  # estimated duration, relative (critical-path priority)
    gpus: int = 1                      # accelerators the node wants (trainings: the configured gpus)
    inputs: dict | None = field(default=None, repr=False, compare=False)   # what `key` hashes (content_key)

    def as_row(self) -> dict:
        return {"key": self.key, "kind": self.kind, "name": self.name, "spec": self.spec, "deps": self.deps,
                "role": self.role, "label": self.label, "datasets": self.datasets, "k": self.k,
                "ranking_id": self.ranking_id, "key_scheme": KEY_SCHEME}


@dataclass
class Plan:
    nodes: dict[str, PlanNode] = field(default_factory=dict)

    def add(self, node: PlanNode) -> PlanNode:
        existing = self.nodes.get(node.key)
        if existing is None:
            self.nodes[node.key] = node
            return node
        return existing

    def extend(self, other: "Plan") -> "Plan":
        for n in other.nodes.values():
            self.add(n)
        return self

    def __iter__(self):
        return iter(self.nodes.values())

    def __len__(self) -> int:
        return len(self.nodes)

    def select(self, pattern: str) -> list[PlanNode]:
        """Nodes matching a key prefix, a name, a kind or a row label (`--rerun`)."""
        return [n for n in self if n.key.startswith(pattern) or pattern in (n.name, n.kind, n.label)]

    def descendants(self, keys: Iterable[str]) -> set[str]:
        out = set(keys)
        changed = True
        while changed:
            changed = False
            for n in self:
                if n.key not in out and any(d in out for d in n.deps):
                    out.add(n.key)
                    changed = True
        return out


def content_key(inputs: dict) -> str:
    """The key of a node: sha256 of its inputs as canonical JSON (sorted keys), 20 hex digits."""
    text = json.dumps(inputs, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def critical_path(plan: Plan, cost=None) -> dict[str, float]:
    """For each node, the longest cost-weighted path from it to the end of the graph (its priority)."""
    cost = cost or (lambda n: n.cost)
    children: dict[str, list[str]] = {k: [] for k in plan.nodes}
    for n in plan:
        for d in n.deps:
            if d in children:
                children[d].append(n.key)
    out: dict[str, float] = {}

    def visit(key: str) -> float:
        if key not in out:
            out[key] = cost(plan.nodes[key]) + max((visit(c) for c in children[key]), default=0.0)
        return out[key]

    for key in plan.nodes:
        visit(key)
    return out
