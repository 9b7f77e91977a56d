"""One job per fine-tune across its segments: a segment's process parks after its result and the executor hands it
the next link, so a training evaluated at fractions runs in one process; the weights are an uninterrupted run's.

The pid in each link's `attempts.jsonl` says which process trained it; the final weights are compared with a run
of the same experiment without intermediate evaluations, in another results folder.
"""
from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import pytest
import torch

from orchestrator.cli import main
from orchestrator.config import load_config
from orchestrator.planning.plan import Planner
from orchestrator.planning.segments import segments_of
from orchestrator.running.executors.base import HANDOFF_FILE, PARKED_FILE, continues
from orchestrator.running.executors.local import LocalExecutor
from orchestrator.running.jobs import ATTEMPTS_FILE
from orchestrator.store import DONE, Store

sys.path.insert(0, str(Path(__file__).parent))
from orchestrator_data import tiny_experiment  # noqa: E402

BENCH = (("bench1", "eth3d"), ("bench2", "middlebury"))


def _attempts(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / ATTEMPTS_FILE).read_text().splitlines()]


def _final_state(run_dir: Path) -> dict:
    return torch.load(run_dir / "final.pt", weights_only=True)["model_state"]


def _chain(config_path: Path):
    cfg = load_config(config_path)
    plan, _, singles = Planner(cfg).rank_plan()
    return plan, singles


def _experiments(tmp_path: Path, slots: int, **extra):
    plain = tiny_experiment(tmp_path, train=("alpha",), iters=6, benchmarks=BENCH, slots=slots, name="plain")
    paused = tiny_experiment(tmp_path, train=("alpha",), iters=6, benchmarks=BENCH, slots=slots, name=f"at{slots}",
                             extra={"evaluation": {"at": [0.34, 0.67, 1.0]}, **extra})
    return plain, paused


def _links(paused: Path, results: Path):
    plan, singles = _chain(paused)
    model = singles["alpha"]
    segments = segments_of(plan, model.key)
    assert [s.spec["stop_at"] for s in segments] == [2, 4]
    return [results / "runs" / s.key for s in segments] + [results / "runs" / model.key], model


def _rank_both(tmp_path: Path, slots: int):
    """`rank` of the experiment without and with intermediate evaluations: (paused config, its results folder,
    its links' run folders, the uninterrupted run's final weights)."""
    plain, paused = _experiments(tmp_path, slots=slots)
    r1, r2 = tmp_path / "r-plain", tmp_path / f"r-paused{slots}"
    assert main(["--config", str(plain), "--results", str(r1), "rank", "--quiet"]) == 0
    assert main(["--config", str(paused), "--results", str(r2), "rank", "--quiet"]) == 0
    links, model = _links(paused, r2)
    return paused, r2, links, _final_state(r1 / "runs" / model.key)


def test_a_segmented_fine_tune_runs_in_one_process_to_the_uninterrupted_weights(tmp_path):
    paused, r2, links, a = _rank_both(tmp_path, slots=2)
    starts = [_attempts(d) for d in links]
    assert [len(a) for a in starts] == [1, 1, 1]                       # each link trained once
    pids = {a[0]["pid"] for a in starts}
    assert len(pids) == 1, starts                                       # ... by the same process
    assert [a[0].get("handoff_from") for a in starts] == [None, links[0].name, links[1].name]
    logs = [[json.loads(line)["iter"] for line in (d / "log.jsonl").read_text().splitlines()] for d in links]
    assert logs == [[1, 2], [3, 4], [5, 6]]
    b = _final_state(links[-1])
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    store = Store(f"sqlite:///{r2 / 'experiments.db'}")
    plan, _ = _chain(paused)
    assert all(n.state == DONE for n in store.nodes(list(plan.nodes)))
    for d in links:                                                     # no wait left behind
        assert not (d / PARKED_FILE).exists() and not (d / HANDOFF_FILE).exists()
    # every intermediate evaluation is stored (it ran beside the training, in the second slot)
    evaluated = {e.model_key for e in store.evaluations()}
    assert {d.name for d in links} <= evaluated


@pytest.mark.slow
def test_one_slot_still_finishes_and_without_a_hold_each_segment_is_its_own_process(tmp_path):
    _, _, links, a = _rank_both(tmp_path, slots=1)
    assert len({_attempts(d)[0]["pid"] for d in links}) == 1   # the training goes first; evaluations after it
    b = _final_state(links[-1])
    assert all(torch.equal(a[k], b[k]) for k in a)
    # executor.hold_seconds: 0 keeps today's behaviour: a process per segment, the same weights
    _, held0 = _experiments(tmp_path / "h0", slots=2, **{"executor.hold_seconds": 0})
    r3 = tmp_path / "r-hold0"
    assert main(["--config", str(held0), "--results", str(r3), "rank", "--quiet"]) == 0
    links0, _ = _links(held0, r3)
    assert len({_attempts(d)[0]["pid"] for d in links0}) == 3
    c = _final_state(links0[-1])
    assert all(torch.equal(a[k], c[k]) for k in a)


class _OneGpu(LocalExecutor):
    """The local executor with one GPU that every node takes (its accounting; the jobs are real processes)."""

    def _wants(self, task) -> int:
        return 1


@pytest.mark.slow
def test_a_parked_cpu_trainer_gives_its_slot_back_and_a_gpu_one_yields_it(tmp_path, monkeypatch):
    """One slot, a budgeted ranking: each rung's evaluations need the slot. A parked CPU process gives it back
    at once (it only sleeps), so the evaluations run and the next rung continues the same process; a parked
    process on a GPU keeps its GPU until the evaluations need it, is stopped then, and the next rung starts a
    fresh one. All three rankings train the same weights."""
    import orchestrator.results.budget as budget
    import orchestrator.running.scheduler as scheduler
    _, paused = _experiments(tmp_path, slots=1)
    _, fresh = _experiments(tmp_path / "fresh", slots=1, **{"executor.hold_seconds": 0})
    _, gpu = _experiments(tmp_path / "gpu", slots=1)
    outs = []
    for path, results in ((paused, tmp_path / "r1"), (fresh, tmp_path / "r2"), (gpu, tmp_path / "r3")):
        if path == gpu:   # one (pretend) GPU: every node takes it; the jobs see no CUDA device and run on the CPU
            for var in ("OMP_NUM_THREADS", "ORCHESTRATOR_THREADS"):   # (one thread, as the CPU runs: same sums)
                monkeypatch.setenv(var, "1")
            for module in (scheduler, budget):
                monkeypatch.setattr(module, "create_executor",
                                    lambda config: _OneGpu(["none0"], 1, 1, 1, hold=600.0).start())
        assert main(["--config", str(path), "--results", str(results), "rank", "--budget", "halving", "--keep", "1",
                     "--quiet"]) == 0
        links, _ = _links(path, results)
        outs.append([_final_state(links[-1]), [_attempts(d)[0]["pid"] for d in links]])
    (a, cpu_pids), (b, fresh_pids), (c, gpu_pids) = outs
    assert all(torch.equal(a[k], b[k]) and torch.equal(a[k], c[k]) for k in a)
    assert len(set(cpu_pids)) == 1 and len(set(fresh_pids)) == 3 and len(set(gpu_pids)) == 3


@pytest.mark.slow
def test_a_handed_over_process_killed_mid_segment_resumes_exactly(tmp_path):
    """SIGKILL the training process once it was handed the second segment: the scheduler starts that segment
    again in a fresh process, from the first segment's checkpoint, and the final weights are the uninterrupted
    run's."""
    import signal
    import threading
    kw = dict(train=("alpha",), iters=60, benchmarks=BENCH[:1], slots=2, checkpoint_every=1000)
    plain = tiny_experiment(tmp_path, name="plain", **kw)
    paused = tiny_experiment(tmp_path, name="paused", extra={"evaluation": {"at": [0.34, 0.67, 1.0]}}, **kw)
    r1, r2 = tmp_path / "r-plain", tmp_path / "r-paused"
    assert main(["--config", str(plain), "--results", str(r1), "rank", "--quiet"]) == 0
    plan, singles = _chain(paused)
    model = singles["alpha"]
    second = r2 / "runs" / segments_of(plan, model.key)[1].key
    killed, stop = [], threading.Event()

    def kill_after_handoff():
        while not stop.is_set() and not killed:
            try:
                first = json.loads((second / "attempts.jsonl").read_text().splitlines()[0])
            except (OSError, IndexError, ValueError):
                time.sleep(0.005)
                continue
            if first.get("handoff_from"):
                os.kill(first["pid"], signal.SIGKILL)
                killed.append(first["pid"])
            return
    watcher = threading.Thread(target=kill_after_handoff, daemon=True)
    watcher.start()
    try:
        assert main(["--config", str(paused), "--results", str(r2), "rank", "--quiet"]) == 0
    finally:
        stop.set()
        watcher.join(5)
    assert killed, "the second segment was never handed over"
    starts = _attempts(second)
    assert len(starts) == 2 and starts[0]["pid"] == killed[0] and starts[1]["pid"] != killed[0]
    assert "handoff_from" not in starts[1]                       # a fresh job, resuming from its folder
    a, b = _final_state(r1 / "runs" / model.key), _final_state(r2 / "runs" / model.key)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_continues_names_only_the_next_link_of_the_same_training():
    base = {"kind": "segment", "model": {"name": "m"}, "init": "P", "datasets": [{"name": "a"}], "synth": {},
            "schedule": {"iters": 6}, "seed": 0, "inputs": {"P": {"checkpoint": "p.pt"}}, "stop_at": 2}
    nxt = dict(base, stop_at=4, resume="S2", inputs={"P": {"checkpoint": "p.pt"}, "S2": {"checkpoint": "i2.pt"}})
    assert continues(nxt, "S2", base)
    assert continues(dict(nxt, kind="finetune", stop_at=None), "S2", base)
    assert not continues(nxt, "S1", base)                                   # resumes another node
    assert not continues(dict(nxt, seed=1), "S2", base)                     # another training
    assert not continues(dict(nxt, schedule={"iters": 7}), "S2", base)
    assert not continues(dict(nxt, inputs={"P": {"checkpoint": "q.pt"}}), "S2", base)   # another start
    assert not continues(dict(nxt, kind="evaluate"), "S2", base)
    assert not continues(nxt, "S2", dict(base, kind="finetune"))           # a finished model ends its process
