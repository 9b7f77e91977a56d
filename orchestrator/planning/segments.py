"""Intermediate evaluations: a training paused at fractions of its schedule, each pause evaluated.

A fine-tune or mix evaluated at fractions f_1 < ... < 1 of its `iters` (`evaluation: {at: [...]}`, or the rungs
of `rank --budget halving`) runs as a chain of segment nodes: segment n continues the previous segment's
checkpoint up to iteration n (`TrainConfig.stop_at`; the OneCycle schedule is over the full `iters`) and keeps
`iter_<n>.pt`; the model node itself is the last link. An evaluation of segment n is ready as soon as it is done
and runs while the next segment trains, so it costs the training nothing but its own compute. Resume is exact,
so the chain's final weights are an uninterrupted run's, and the model node's key is the one it has without
any intermediate evaluation: stopping a training early, or continuing it later, never changes a key.
Keys: a segment is (model key, iteration); its evaluation is (model key, iteration, benchmark, ...).
Each link is its own node with its own run folder; on the local executor the process is reused: a segment's job
parks after its result and is handed the next link (`running.executors.base`, `running.jobs`), so a chain
trains in one process, one warm start, and its weights are those of the chain of fresh processes.
"""
from __future__ import annotations

from typing import Iterable, Sequence

from orchestrator.planning.graph import Plan, PlanNode, content_key

SEGMENT = "segment"
SEGMENTED_KINDS = ("finetune", "mix")


def segment_iterations(fractions: Iterable[float], iters: int) -> list[int]:
    """The iterations (1..iters-1, ascending) at which a training of `iters` pauses for `fractions`."""
    return sorted({min(iters, max(1, round(float(f) * iters))) for f in fractions} - {iters})


def segment_inputs(model_key: str, iteration: int) -> dict:
    return {"kind": SEGMENT, "model": model_key, "iteration": int(iteration)}


def segment_key(model_key: str, iteration: int) -> str:
    return content_key(segment_inputs(model_key, iteration))


def _segment(model: PlanNode, iteration: int, previous: PlanNode | None, start: int) -> PlanNode:
    batch = int(model.spec["schedule"].get("batch_size", 1))
    spec = dict(model.spec, kind=SEGMENT, stop_at=iteration, segment_of=model.key,
                resume=previous.key if previous else None)
    deps = list(model.deps) + ([previous.key] if previous else [])
    return PlanNode(key=segment_key(model.key, iteration), inputs=segment_inputs(model.key, iteration), kind=SEGMENT,
                    name=f"{model.name}@{iteration}", spec=spec, deps=deps, role=SEGMENT,
                    label=f"{model.label}@{iteration}", datasets=list(model.datasets), k=model.k,
                    cost=float(iteration - start) * batch, gpus=model.gpus)


def add_segments(planner, plan: Plan, model: PlanNode, fractions: Sequence[float]) -> list[PlanNode]:
    """Add `model`'s segments at `fractions` and their evaluations to `plan`; the model node then continues the
    last segment (its deps gain it; its key stays). Pretraining and external trainers are not segmented."""
    if model.kind not in SEGMENTED_KINDS or model.spec["model"].get("train_command") or not fractions:
        return []
    iters = int(model.spec["schedule"]["iters"])
    previous, start, out = None, 0, []
    for n in segment_iterations(fractions, iters):
        seg = plan.add(_segment(model, n, previous, start))
        for ev in planner.evaluations(model, at=seg):
            plan.add(ev)
        out.append(seg)
        previous, start = seg, n
    if previous is not None:
        if previous.key not in model.deps:
            model.deps.append(previous.key)
        model.spec["resume"] = previous.key
        batch = int(model.spec["schedule"].get("batch_size", 1))
        model.cost = float(iters - start) * batch
    return out


def segments_of(plan: Plan, model_key: str) -> list[PlanNode]:
    """The segments of a model node in `plan`, by iteration."""
    return sorted((n for n in plan if n.kind == SEGMENT and n.spec.get("segment_of") == model_key),
                  key=lambda n: n.spec["stop_at"])


def evaluations_of(plan: Plan, trained_key: str) -> list[PlanNode]:
    """The evaluation nodes of a model or segment node in `plan`."""
    return [n for n in plan if n.kind == "evaluate" and n.spec.get("model_node") == trained_key]


def subplan(plan: Plan, keys: Iterable[str]) -> Plan:
    """The nodes of `plan` with `keys` and every node they depend on."""
    out, todo = Plan(), list(keys)
    while todo:
        key = todo.pop()
        if key in out.nodes:
            continue
        node = plan.nodes[key]
        out.add(node)
        todo.extend(d for d in node.deps if d in plan.nodes)
    return out
