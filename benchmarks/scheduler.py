"""Scheduler makespan against the lower bound, and scheduling overhead per node.

The paper's graph (1 pretrain, 11 fine-tunes, 11 mixes, 92 evaluations; each mix waits for the ranking, i.e.
for every single-run evaluation) runs through the real `Scheduler` and a real SQLite store, on an executor
whose jobs take simulated durations on a virtual clock: whenever the scheduler would sleep, the clock jumps
to the next job end. Makespan is compared with max(critical path, total work / N) for N slots; the overhead
is the wall time the scheduler itself spends per node (claims, heartbeats, records, planning the next step).

    python benchmarks/scheduler.py [--slots 1 8 64] [--seed 0]

`--load` measures instead what one orchestrator costs the store server: SQL statements and bytes fetched per
minute (counted on the Store's engine by SQLAlchemy event listeners and a counting SQLite cursor), on a store of
10,000 nodes with ~1 KB specs, in real time: *idle* (the root node runs under another orchestrator's lease, so
nothing can start) and *busy* (8 slots of simulated jobs of 0.2-0.6 s each, always something finishing).

    python benchmarks/scheduler.py --load [--nodes 10000] [--seconds 20]
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import orchestrator.running.scheduler as scheduler_module  # noqa: E402
from orchestrator.running.executors.base import Executor, Job, JobState, Task  # noqa: E402
from orchestrator.planning.plan import Plan, PlanNode, critical_path  # noqa: E402
from orchestrator.running.scheduler import Scheduler  # noqa: E402
from orchestrator.store import Store  # noqa: E402

BENCHMARKS = ("kitti12", "kitti15", "middlebury", "eth3d")


class VirtualClock:
    def __init__(self):
        self.now = 0.0
        self.ends: list[float] = []

    def sleep(self, seconds: float) -> None:
        pending = [t for t in self.ends if t > self.now]
        self.now = min(pending) if pending else self.now + seconds


class SimJob(Job):
    def __init__(self, task: Task, end: float, clock: VirtualClock, executor: "SimExecutor"):
        super().__init__(task, f"sim:{task.key}")
        self.end, self.clock, self.executor = end, clock, executor
        self._released = False

    def state(self) -> JobState:
        if self.clock.now < self.end:
            return JobState.RUNNING
        if not self._released:
            self._released = True
            self.executor.free += 1
        return JobState.DONE

    def cancel(self) -> None:
        self.end = self.clock.now

    def result(self, timeout=None, poll=0.1) -> dict:
        outputs = {"checkpoint": f"/sim/{self.task.key}.pt"}
        if self.task.kind == "evaluate":
            outputs = {"evaluation": {"benchmark": self.task.spec["benchmark"], "protocol": "stereo-anything",
                                      "metric": "d1", "value": 1.0, "mean": {"d1": 1.0}, "images": []}}
        return {"status": "ok", "outputs": outputs, "seconds": self.end}


class SimExecutor(Executor):
    name = "simulated"

    def __init__(self, slots: int, durations: dict[str, float], clock: VirtualClock):
        self.free, self.slots, self.durations, self.clock = slots, slots, durations, clock
        self.starts: dict[str, float] = {}

    def free_for(self, task: Task) -> bool:
        return self.free > 0

    def submit(self, task: Task) -> Job:
        self.free -= 1
        end = self.clock.now + self.durations[task.key]
        self.clock.ends.append(end)
        self.starts[task.key] = self.clock.now
        return SimJob(task, end, self.clock, self)

    def attach(self, job_id: str, task: Task):
        return None

    def capacity(self) -> int:
        return self.slots


def paper_graph(rng: np.random.Generator) -> tuple[Plan, dict[str, float]]:
    """The paper's nodes with durations in seconds (8 it/s trainings, ±10 % per dataset; 90 s evaluations)."""
    plan, durations = Plan(), {}

    def add(key, kind, deps, seconds, **spec):
        plan.add(PlanNode(key=key, kind=kind, name=key, spec={"kind": kind, **spec}, deps=deps, role=kind,
                          label=key, cost=seconds, gpus=1))
        durations[key] = seconds

    def evals(model):
        keys = []
        for b in BENCHMARKS:
            key = f"eval:{model}@{b}"
            add(key, "evaluate", [model], 90.0 * rng.uniform(0.8, 1.2), benchmark=b, model_node=model, metric="d1",
                dataset={"name": b})
            keys.append(key)
        return keys

    add("pretrain", "pretrain", [], 2 * 31250 / 8.0)
    evals("pretrain")
    single_evals = []
    for i in range(11):
        add(f"finetune:{i}", "finetune", ["pretrain"], 31250 / 8.0 * rng.uniform(0.9, 1.1))
        single_evals += evals(f"finetune:{i}")
    for k in range(1, 12):  # a mix waits for the ranking: every single run's evaluations
        add(f"mix:{k}", "mix", ["pretrain", *single_evals], 81000 / 8.0 * rng.uniform(0.9, 1.1))
        evals(f"mix:{k}")
    return plan, durations


def run(slots: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    plan, durations = paper_graph(rng)
    clock = VirtualClock()
    with tempfile.TemporaryDirectory() as tmp:
        store = Store(f"sqlite:///{tmp}/bench.db")
        store.add_nodes([n.as_row() for n in plan])
        executor = SimExecutor(slots, durations, clock)
        sched = Scheduler(store, executor, Path(tmp) / "runs", lease_seconds=3600, display=False, poll_seconds=1.0)
        real_sleep = scheduler_module.time.sleep
        scheduler_module.time.sleep = clock.sleep
        started = time.perf_counter()
        try:
            report = sched.run(plan)
        finally:
            scheduler_module.time.sleep = real_sleep
        wall = time.perf_counter() - started
        store.close()
    assert len(report.done) == len(plan) and not report.failed
    cp = max(critical_path(plan).values())
    work = sum(durations.values())
    bound = max(cp, work / slots)
    rigid = max(bound, rigid_bound(plan, durations, slots))
    return {"slots": slots, "nodes": len(plan), "makespan_s": clock.now, "bound_s": bound, "ratio": clock.now / bound,
            "rigid_bound_s": rigid, "rigid_ratio": clock.now / rigid,
            "critical_path_s": cp, "work_s": work, "overhead_per_node_s": wall / len(plan)}


def rigid_bound(plan: Plan, durations: dict[str, float], slots: int) -> float:
    """A lower bound that knows jobs use one slot each, without preemption: the mixes start after the ranking
    barrier (at the earliest: pretrain + the longest fine-tune with its longest evaluation); then 11 mixes on N
    slots need at least the (N)-th plus the (N+1)-th longest mix when there are more mixes than slots (two of
    the N+1 longest share a slot), plus the shortest mix evaluation after the last mix."""
    def evals_of(key):
        return [durations[n.key] for n in plan if n.kind == "evaluate" and n.deps == [key]]
    singles = [n.key for n in plan if n.kind == "finetune"]
    barrier = durations["pretrain"] + max(durations[k] + max(evals_of(k)) for k in singles)
    mixes = sorted((durations[n.key] for n in plan if n.kind == "mix"), reverse=True)
    tail = min(min(evals_of(n.key)) for n in plan if n.kind == "mix")
    phase = mixes[0]
    if len(mixes) > slots:
        phase = max(phase, mixes[slots - 1] + mixes[slots])
    return barrier + phase + tail


class RealClock:
    """The wall clock in VirtualClock's shape (SimJob reads `now`)."""

    @property
    def now(self) -> float:
        return time.monotonic()


class RealTimeExecutor(Executor):
    """Jobs that take 0.2-0.6 s of wall time each (deterministic per key), on `slots` slots."""
    name = "simulated"

    def __init__(self, slots: int):
        self.free = slots

    def free_for(self, task: Task) -> bool:
        return self.free > 0

    def submit(self, task: Task) -> Job:
        self.free -= 1
        return SimJob(task, time.monotonic() + 0.2 + (hash(task.key) % 400) / 1000.0, RealClock(), self)

    def attach(self, job_id: str, task: Task):
        return None


def load_graph(nodes: int) -> Plan:
    """`nodes` nodes: one root, trainings on it, four evaluations per training; specs of about 1 KB."""
    plan = Plan()
    payload = {"files": "x" * 700, "schedule": {"iters": 1000, "batch_size": 8, "lr": 5e-4}}

    def add(key, kind, deps, **spec):
        plan.add(PlanNode(key=key, kind=kind, name=key, spec={"kind": kind, **payload, **spec}, deps=deps,
                          role=kind, label=key, gpus=1))

    add("root", "pretrain", [])
    i = 0
    while len(plan) < nodes:
        add(f"train{i:05d}", "finetune", ["root"])
        for b in BENCHMARKS:
            if len(plan) < nodes:
                add(f"eval{i:05d}{b}", "evaluate", [f"train{i:05d}"], benchmark=b, model_node=f"train{i:05d}",
                    metric="d1", dataset={"name": b})
        i += 1
    return plan


class _Counter:
    """Statements and fetched bytes on one engine (a counting cursor for SQLite's driver)."""

    def __init__(self, store: Store):
        import sqlite3
        from sqlalchemy import event
        self.queries = 0
        self.bytes = 0
        counter = self

        class CountingCursor(sqlite3.Cursor):
            def _count(self, rows):
                for row in rows:
                    counter.bytes += sum(len(v) if isinstance(v, (str, bytes)) else 8 for v in row)
                return rows

            def fetchone(self):
                row = super().fetchone()
                return row if row is None else self._count([row])[0]

            def fetchmany(self, size=None):
                return self._count(super().fetchmany(size if size is not None else self.arraysize))

            def fetchall(self):
                return self._count(super().fetchall())

        class CountingConnection(sqlite3.Connection):
            def cursor(self, factory=CountingCursor):
                return super().cursor(factory)

        @event.listens_for(store.engine, "do_connect")
        def _connect(dialect, record, cargs, cparams):
            return sqlite3.connect(*cargs, factory=CountingConnection, **cparams)

        @event.listens_for(store.engine, "before_cursor_execute")
        def _count(conn, cursor, statement, parameters, context, executemany):
            counter.queries += 1

        store.engine.dispose()  # new connections go through the counting factory

    def reset(self) -> None:
        self.queries = self.bytes = 0


def measure_load(nodes: int, seconds: float, warmup: float = 5.0) -> dict:
    """Per-minute figures over `seconds` of steady state, after `warmup` seconds (the first full look, the
    first claims) that are not counted."""
    import signal
    import threading
    plan = load_graph(nodes)
    out = {}
    for mode in ("idle", "busy"):
        with tempfile.TemporaryDirectory() as tmp:
            url = f"sqlite:///{tmp}/load.db"
            other = Store(url)
            other.add_nodes([n.as_row() for n in plan])
            if mode == "idle":  # another orchestrator runs the root for longer than we watch
                assert other.claim("root", "other-orchestrator", 3600)
            store = Store(url)
            counter = _Counter(store)
            executor = RealTimeExecutor(8)
            sched = Scheduler(store, executor, Path(tmp) / "runs", lease_seconds=60, display=False)
            counter.reset()
            mark = [time.monotonic()]

            def steady():
                counter.reset()
                mark[0] = time.monotonic()
            threading.Timer(warmup, steady).start()

            def stop(signum, frame):
                raise KeyboardInterrupt
            previous = signal.signal(signal.SIGALRM, stop)
            signal.setitimer(signal.ITIMER_REAL, warmup + seconds, 0.5)  # again every 0.5 s until it stops
            try:
                sched.run(plan)
            except KeyboardInterrupt:
                pass
            finally:
                signal.setitimer(signal.ITIMER_REAL, 0)
                signal.signal(signal.SIGALRM, previous)
            wall = time.monotonic() - mark[0]
            done = other.counts().get("done", 0)
            out[mode] = {"queries_per_min": counter.queries * 60 / wall, "bytes_per_min": counter.bytes * 60 / wall,
                         "nodes_done": done, "seconds": wall}
            store.close()
            other.close()
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--slots", type=int, nargs="+", default=[1, 8, 64])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--load", action="store_true", help="store queries and bytes per minute, idle and busy")
    parser.add_argument("--nodes", type=int, default=10000, help="--load: nodes in the store")
    parser.add_argument("--seconds", type=float, default=20.0, help="--load: how long each mode is watched")
    args = parser.parse_args()
    if args.load:
        for mode, r in measure_load(args.nodes, args.seconds).items():
            print(f"{mode:>5}: {r['queries_per_min']:10.0f} queries/min {r['bytes_per_min'] / 1e3:10.1f} kB/min "
                  f"({r['nodes_done']} nodes done in {r['seconds']:.0f} s)")
        return
    print(f"{'slots':>5} {'nodes':>5} {'makespan h':>10} {'bound h':>8} {'ratio':>6} {'rigid bound h':>13} "
          f"{'ratio':>6} {'overhead/node':>14}")
    for n in args.slots:
        r = run(n, args.seed)
        print(f"{r['slots']:>5} {r['nodes']:>5} {r['makespan_s'] / 3600:>10.2f} {r['bound_s'] / 3600:>8.2f} "
              f"{r['ratio']:>6.3f} {r['rigid_bound_s'] / 3600:>13.2f} {r['rigid_ratio']:>6.3f} "
              f"{r['overhead_per_node_s'] * 1000:>11.1f} ms")


if __name__ == "__main__":
    main()
