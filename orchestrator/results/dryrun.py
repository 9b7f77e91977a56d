"""`rank / mix / demo --dry-run`: what a command would run, what the store already holds, and how long it would
take, without starting, storing or rendering anything.

The plan is the command's own (the same planner and keys); a node is reused when the store holds it done.
Datasets whose root is missing are planned around (their identity is a placeholder, so nothing depending on them
counts as stored) and listed. The time is estimated from `orchestrate models bench` measurements in the store:
per training node the closest measurement of its model on the device kind (`orchestrator.running.timings.closest`),
scaled from the measured batch × crop to the node's (per GPU of a DDP training) and multiplied by its iterations;
per evaluation the measured seconds per pair times the benchmark's images (scaled by their size when the data is
here). The wall time replays the plan on the executor's resources (list scheduling, longest path first).
"""
from __future__ import annotations

import heapq
import re
import sys
from pathlib import Path

from orchestrator.config.errors import key_path, line_of
from orchestrator.planning.graph import KINDS, TRAINING_KINDS, Plan, critical_path
from orchestrator.running.executors.local import local_resources
from orchestrator.running.timings import closest, scale, timings
from orchestrator.store import DONE, FAILED
from stereo.datasets import get_family
from stereo.datasets.base import DatasetOptions
from stereo.errors import StereoError

TRAINED = (*TRAINING_KINDS, "segment")


# ------------------------------------------------------------------------------------------------ resources
def executor_resources(config) -> dict:
    """Where the executor would run the nodes: {"kind", "device" (cpu|cuda), "units" (GPUs, or CPU slots; None:
    Slurm, as many at once as the queue gives), "gpus_per_training", "gpus_here"}."""
    ex = config.executor
    gpus_per_run = ex_gpus(config)
    if ex.kind == "slurm":
        return {"kind": "slurm", "device": "cuda" if gpus_per_run else "cpu", "units": None,
                "gpus_per_training": gpus_per_run, "gpus_here": None}
    gpus, slots, _ = local_resources(config)
    if gpus:
        return {"kind": "local", "device": "cuda", "units": len(gpus), "gpus_per_training": min(gpus_per_run, len(gpus)),
                "gpus_here": len(gpus)}
    return {"kind": "local", "device": "cpu", "units": slots, "gpus_per_training": 0,
            "gpus_here": 0 if gpus_per_run else None}


def ex_gpus(config) -> int:
    """GPUs per training the configuration asks for."""
    return int(config.executor.gpus or 0)


# ------------------------------------------------------------------------------------------------ the plan
def missing_roots(config) -> list[dict]:
    """Configured datasets whose root does not exist (pseudo-stereo sources are written by their synth node)."""
    out = []
    for ds in config.all_datasets():
        if ds.synth or ds.root.exists():
            continue
        line = line_of(config.lines, key_path(ds.key, "root")) if ds.key else None
        out.append({"dataset": ds.name, "key": f"{ds.key or ds.name}.root", "line": line, "root": shown_path(ds.root)})
    return out


def shown_path(path) -> str:
    """A path as messages show it: relative to the working folder when inside it (no machine paths)."""
    p = Path(path)
    try:
        return str(p.resolve().relative_to(Path.cwd().resolve())) if p.is_absolute() else str(p)
    except ValueError:
        return str(p)


def checkpoints(config) -> list[dict]:
    """The given checkpoint files the plan starts from, and whether each exists."""
    out = []
    for i, model in enumerate(config.models):
        if model.pretrain_checkpoint is not None:
            out.append({"for": f"models[{i}].pretrain.checkpoint", "model": model.display,
                        "path": str(model.pretrain_checkpoint), "exists": model.pretrain_checkpoint.is_file()})
        elif config.pretrain.checkpoint is not None:
            ckpt = config.pretrain.checkpoint
            out.append({"for": "pretrain.checkpoint", "model": model.display, "path": str(ckpt),
                        "exists": ckpt.is_file()})
    return out


def node_states(store, plan: Plan) -> dict[str, str]:
    return store.states(list(plan.nodes)) if store is not None else {}


def to_run(plan: Plan, states: dict[str, str], *, retry_failed: bool = False, rerun=()) -> tuple[set, set]:
    """(keys that would run, failed keys that stay failed and block their dependents)."""
    again = set()
    for pattern in rerun:
        found = plan.select(pattern)
        if not found:
            raise StereoError(f"--rerun {pattern!r} matches no node of this plan (give a key prefix, a node name "
                              f"such as finetune:FSD, a kind such as evaluate, or a row label)")
        again |= {n.key for n in found}
    again = plan.descendants(again) if again else set()
    kept_failed = {k for k in plan.nodes if states.get(k) == FAILED and not retry_failed and k not in again}
    blocked = plan.descendants(kept_failed) - kept_failed if kept_failed else set()
    run = {k for k in plan.nodes if (k in again or states.get(k) != DONE) and k not in kept_failed | blocked}
    return run, kept_failed


def training_iterations(node) -> int:
    """Iterations a training node (or segment) runs: from its previous segment, or from the start."""
    sched = node.spec.get("schedule") or {}
    batch = int(sched.get("batch_size") or 1)
    return int(round(node.cost / batch)) if sched else 0


def benchmark_images(config) -> dict[str, dict]:
    """{benchmark: {"images", "pixels", "from"}} of each configured benchmark: counted and measured (its first
    pair) when its data is here; otherwise its `metadata.samples` or the complete benchmark's sample count its
    format knows, and the size its `metadata.resolution` states as WxH (None where nothing says)."""
    out = {}
    for b in config.benchmarks:
        info = {"images": None, "pixels": None, "from": "data"}
        try:
            if b.root.exists() and not b.synth:
                data = b.build()
                info["images"] = len(data)
                if len(data):
                    h, w = data[0]["left"].shape[:2]
                    info["pixels"] = h * w
            else:
                info["from"] = "format and metadata (data not here)"
                names = get_family(b.format).expected_names(DatasetOptions().with_(**b.option_fields()))
                info["images"] = (b.metadata or {}).get("samples") or (len(names) if names is not None else None)
                m = re.fullmatch(r"\s*(\d+)\s*x\s*(\d+)\s*", str((b.metadata or {}).get("resolution", "")))
                info["pixels"] = int(m.group(1)) * int(m.group(2)) if m else None
        except Exception:   # an unreadable benchmark: `datasets check` says why; the estimate goes without it
            pass
        out[b.benchmark] = info
    return out


# ------------------------------------------------------------------------------------------------ estimate
def bench_command(model: str, device: str, batch: int, crop) -> str:
    return f"orchestrate models bench {model} --device {device} --batch {batch} --crop {crop[0]}x{crop[1]}"


def estimate(config, plan: Plan, run: set, measured: list, resources: dict, images: dict) -> dict:
    """Seconds per node to run on the executor's device, per model and device the totals, and the wall time."""
    device = resources["device"]
    # on the CPU here, unless told to stay there (gpus: 0), the GPUs a run elsewhere would have are estimated too
    wanted = ["cuda"] if device == "cpu" and config.executor.gpus_asked != 0 else []

    def gpus_of(dev: str) -> int:
        if dev != "cuda":
            return 1
        return max(1, (resources["gpus_per_training"] if dev == device else config.executor.gpus_asked) or 1)
    models: dict[tuple, dict] = {}
    seconds: dict[str, float] = {}
    unknown: list[str] = []
    for key in run:
        node = plan.nodes[key]
        spec_model = node.spec.get("model") or {}
        name, args = spec_model.get("target") or spec_model.get("name"), dict(spec_model.get("args") or {})
        if node.kind in TRAINED and node.spec.get("schedule") and not spec_model.get("train_command"):
            sched = node.spec["schedule"]
            batch, crop = int(sched.get("batch_size", 1)), tuple(sched.get("crop") or (352, 640))
            precision = sched.get("amp") or "fp32"
            iters = training_iterations(node)
            for dev in _devices(measured, name, device, wanted):
                local_batch = max(1, batch // gpus_of(dev))      # a DDP training: each GPU steps its share
                t = closest(measured, name, args, dev, local_batch, crop, precision)
                entry = _entry(models, name, dev, t, local_batch, crop, precision)
                if t is not None and t.train_step_s is not None:
                    s = scale(t, local_batch, crop) * iters
                    entry["train_seconds"] += s
                    entry["gpu_hours"] += s * (gpus_of(dev) if dev == "cuda" else 0) / 3600
                    if dev == device:
                        seconds[key] = s
                elif dev == device:
                    unknown.append(key)
                    entry["missing_training"] += 1
        elif node.kind == "evaluate" and not spec_model.get("predict_command"):
            bench = images.get(node.spec.get("benchmark"), {})
            for dev in _devices(measured, name, device, wanted):
                t = closest(measured, name, args, dev, 1, (1, bench.get("pixels") or 256 * 512), "fp32")
                entry = _entry(models, name, dev, t, None, None, None)
                if t is not None and t.eval_s is not None and bench.get("images"):
                    per_pair = t.eval_s * (bench["pixels"] / t.pixels if bench.get("pixels") else 1.0)
                    s = per_pair * bench["images"]
                    entry["eval_seconds"] += s
                    entry["gpu_hours"] += s / 3600 if dev == "cuda" else 0
                    if dev == device:
                        seconds[key] = s
                elif dev == device:
                    unknown.append(key)
                    entry["missing_evaluations"] += 1
    rows = sorted(models.values(), key=lambda r: (r["model"], r["device"] != device, r["device_name"] or ""))
    wall = makespan(plan, run, seconds, resources)
    return {"device": device, "resources": resources, "models": rows, "wall_seconds": wall,
            "complete": not unknown, "unestimated_nodes": len(unknown)}


def _devices(measured: list, model: str, device: str, wanted=()) -> list[str]:
    """The device kinds to estimate a model on: the executor's, those `wanted`, and any other the model was
    measured on."""
    return list(dict.fromkeys([device, *wanted, *sorted({t.device for t in measured if t.model == model})]))


def _entry(models: dict, name: str, device: str, t, batch, crop, precision) -> dict:
    key = (name, device, t.device_name if t else None)
    if key not in models:
        models[key] = {"model": name, "device": device, "device_name": t.device_name if t else None,
                       "measurement": t.as_dict() if t else None, "used": t.describe() if t else None,
                       "train_seconds": 0.0, "eval_seconds": 0.0, "gpu_hours": 0.0, "missing_training": 0,
                       "missing_evaluations": 0, "make_one": None}
    if t is None and batch is not None and models[key]["make_one"] is None:
        models[key]["make_one"] = bench_command(name, device, batch, crop) + (
            f" --precision {precision}" if precision and precision != "fp32" else "")
    return models[key]


def makespan(plan: Plan, run: set, seconds: dict[str, float], resources: dict) -> float | None:
    """Wall seconds of the nodes in `run` on the executor: list scheduling, longest remaining path first, a
    training taking `gpus_per_training` units (GPUs) and anything else one; None when some node has no estimate.
    Slurm (units None): every node starts when its dependencies are done (the longest path)."""
    if any(k not in seconds for k in run):
        return None
    if not run:
        return 0.0
    priority = critical_path(plan, cost=lambda n: seconds.get(n.key, 0.0))
    units = resources["units"]
    need = {k: (max(1, resources["gpus_per_training"] or 1) if plan.nodes[k].kind in TRAINED else 1) for k in run}
    if units is not None:
        need = {k: min(v, units) for k, v in need.items()}
    deps = {k: [d for d in plan.nodes[k].deps if d in run] for k in run}
    done_at: dict[str, float] = {}
    free, now, running = units, 0.0, []     # running: heap of (end time, key)
    waiting = set(run)
    while waiting or running:
        ready = sorted((k for k in waiting if all(d in done_at for d in deps[k])), key=lambda k: -priority[k])
        for k in ready:
            if units is None or need[k] <= free:
                waiting.discard(k)
                if units is not None:
                    free -= need[k]
                heapq.heappush(running, (now + seconds[k], k))
        if not running:
            break
        now, k = heapq.heappop(running)
        done_at[k] = now
        if units is not None:
            free += need[k]
    return now


# ------------------------------------------------------------------------------------------------ the summary
def summary(config, command: str, plan: Plan, store, *, retry_failed=False, rerun=(), notes=(),
            store_exists: bool | None = None) -> dict:
    """The dry run's outcome as plain data (what `--json` prints). `store_exists`: a store that is there but was
    not read (default: whether `store` is given)."""
    states = node_states(store, plan)
    run, kept_failed = to_run(plan, states, retry_failed=retry_failed, rerun=rerun)
    kinds = {}
    for kind in KINDS:
        keys = [n.key for n in plan if n.kind == kind]
        if not keys:
            continue
        kinds[kind] = {"nodes": len(keys), "reused": sum(1 for k in keys if states.get(k) == DONE and k not in run),
                       "to_run": sum(1 for k in keys if k in run),
                       "failed_kept": sum(1 for k in keys if k in kept_failed)}
        kinds[kind]["blocked"] = kinds[kind]["nodes"] - kinds[kind]["reused"] - kinds[kind]["to_run"] \
            - kinds[kind]["failed_kept"]
    training = []
    for n in plan:
        if n.key in run and n.kind in TRAINED and n.spec.get("schedule"):
            sched = n.spec["schedule"]
            training.append({"node": n.name, "kind": n.kind, "model": n.spec["model"].get("name"),
                             "iterations": training_iterations(n), "batch": int(sched.get("batch_size", 1)),
                             "crop": list(sched.get("crop") or [])})
    measured = timings(store) if store is not None else []
    resources = executor_resources(config)
    images = benchmark_images(config)
    return {
        "dry_run": True, "command": command, "experiment": config.name,
        "config": str(config.path) if config.path else None, "store": config.store_display,
        "store_exists": store is not None if store_exists is None else store_exists, "store_read": store is not None,
        "missing_roots": missing_roots(config), "kinds": kinds,
        "training": {"nodes": len(training), "iterations": sum(t["iterations"] for t in training),
                     "iterations_x_batch": sum(t["iterations"] * t["batch"] for t in training), "runs": training},
        "evaluations": {"to_run": sum(1 for k in run if plan.nodes[k].kind == "evaluate"),
                        "benchmarks": images},
        "checkpoints": checkpoints(config),
        "estimate": estimate(config, plan, run, measured, resources, images),
        "notes": list(notes),
    }


def hours(seconds: float | None) -> str:
    if seconds is None:
        return "?"
    if seconds < 60:
        return f"{seconds:.0f} s"
    if seconds < 3600:
        return f"{seconds / 60:.1f} min"
    return f"{seconds / 3600:,.1f} h"


def print_summary(out: dict, stream=None) -> None:
    """The dry run as text (stdout): the plan by kind, the training and evaluations to run, the checkpoints,
    the missing roots, the estimate and what it came from."""
    stream = stream or sys.stdout
    p = lambda text="": print(text, file=stream)   # noqa: E731
    p(f"dry run of `{out['command']}` for experiment {out['experiment']!r} ({out['config']}): nothing is started, "
      f"stored or written")
    p(f"store {out['store']}" + ("" if out["store_read"] else " (not read: see the note below)" if out["store_exists"]
                                 else " (does not exist yet: nothing is reused)"))
    if out["missing_roots"]:
        p(f"missing dataset roots ({len(out['missing_roots'])}; planned anyway, the run itself refuses until they "
          f"exist):")
        for m in out["missing_roots"]:
            p(f"  {m['key']}" + (f" (line {m['line']})" if m["line"] else "") + f": {m['root']}")
    p()
    p(f"{'kind':<10}{'nodes':>7}{'reused':>8}{'to run':>8}{'failed':>8}{'blocked':>9}")
    for kind, c in out["kinds"].items():
        p(f"{kind:<10}{c['nodes']:>7}{c['reused']:>8}{c['to_run']:>8}{c['failed_kept']:>8}{c['blocked']:>9}")
    t = out["training"]
    p()
    p(f"training to run: {t['nodes']} run(s), {t['iterations']:,} iterations, {t['iterations_x_batch']:,} "
      f"iterations x batch")
    groups: dict[tuple, int] = {}
    for r in t["runs"]:
        shape = (r["kind"], r["model"], r["iterations"], r["batch"], tuple(r["crop"]))
        groups[shape] = groups.get(shape, 0) + 1
    for (kind, model, iters, batch, crop), n in groups.items():
        size = f" at {crop[0]}x{crop[1]}" if crop else ""
        p(f"  {n:>3} x {kind:<8} {model}: {iters:,} iterations x batch {batch}{size}")
    ev = out["evaluations"]
    p(f"evaluations to run: {ev['to_run']}")
    if out["checkpoints"]:
        p("checkpoints it starts from:")
        for c in out["checkpoints"]:
            p(f"  {c['for']} ({c['model']}): {c['path']}: {'exists' if c['exists'] else 'MISSING'}")
    est = out["estimate"]
    res = est["resources"]
    if res["kind"] == "slurm":
        where = f"Slurm, {res['gpus_per_training']} GPU(s) per training, as many jobs at once as the queue runs"
    elif res["device"] == "cuda":
        where = f"this machine's {res['units']} GPU(s), {res['gpus_per_training']} per training"
    else:
        asked = " (the configuration asks for GPUs; none here)" if res.get("gpus_here") == 0 else ""
        where = f"this machine's CPU, {res['units']} slot(s){asked}"
    p()
    p(f"estimate on {where}:")
    for r in est["models"]:
        mark = "" if r["device"] == est["device"] else "  (another device kind, for comparison)"
        if r["measurement"] is None:
            p(f"  {r['model']} on {r['device']}: no measurement in the store; make one with:")
            p(f"    {r['make_one'] or bench_command(r['model'], r['device'], 1, (256, 512))}")
            continue
        gpu = f", {r['gpu_hours']:,.1f} GPU-hours" if r["device"] == "cuda" else ""
        gaps = []
        if r["missing_training"]:
            gaps.append(f"{r['missing_training']} training(s) without a training-step figure")
        if r["missing_evaluations"]:
            gaps.append(f"{r['missing_evaluations']} evaluation(s) of benchmarks not here (image count unknown)")
        p(f"  {r['model']} on {r['device_name']}: training {hours(r['train_seconds'])}, evaluations "
          f"{hours(r['eval_seconds'])}{gpu}{mark}")
        p(f"    from {r['used']}; scaled by batch x crop and iterations" + (f"; {'; '.join(gaps)}" if gaps else ""))
    if est["wall_seconds"] is not None:
        p(f"wall time: about {hours(est['wall_seconds'])} (the plan replayed on these resources)")
    else:
        p(f"wall time: unknown ({est['unestimated_nodes']} node(s) to run have no estimate)")
    for note in out["notes"]:
        p(f"note: {note}")
