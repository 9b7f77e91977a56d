"""The scheduler: claims ready nodes in the store, hands them to an executor, records what they produce.

Why leases: several orchestrators may share one store (a second terminal, a second host, another container).
A node is taken by a conditional UPDATE that only one of them can win; the winner renews its lease with
heartbeats, and a node whose orchestrator died is taken over once its lease expires. Owners are random tokens:
liveness is the lease alone, never a process id (which another PID namespace may reuse).
Ready nodes are dispatched longest-remaining-path first (critical-path list scheduling), so evaluations start
as soon as their checkpoint exists while other trainings go on. A failed node is stored with its error and only
its dependents wait; a job that vanished (killed, its fork server dead, a lost Slurm job) is retried from its
last checkpoint up to `max_attempts` times. Ctrl-C stops the children, marks their nodes interrupted and leaves
the store consistent.

Beside it: `states` (what this orchestrator knows of the plan's node states, from the store's change log;
`--rerun`'s reset) and `display` (what a run shows on the terminal). The entry points `execute` and
`summarize` close this module; `session` opens the store a command's run uses.
"""
from __future__ import annotations

import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable

from orchestrator.planning.earlier import adopt_earlier
from orchestrator.planning.graph import Plan, PlanNode, critical_path
from orchestrator.planning.plan import check_runnable, code_version
from orchestrator.running.display import Display, format_seconds
from orchestrator.running.executors import create_executor
from orchestrator.running.executors.base import Executor, Job, JobState, Task, read_result
from orchestrator.running.states import StateView, new_owner, reset_nodes
from orchestrator.store import DONE, FAILED, INTERRUPTED, PENDING, RUNNING, Store, StoreUnavailable
from stereo.errors import StereoError


@dataclass
class RunReport:
    """What one scheduler run achieved: keys done (by anyone), failed (with errors), blocked by a failure."""

    done: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    blocked: list[str] = field(default_factory=list)
    ran: list[str] = field(default_factory=list)        # nodes this orchestrator executed

    @property
    def exit_code(self) -> int:
        return 0 if not self.failed and not self.blocked else 1


def evaluation_record(node: PlanNode | dict, outputs: dict) -> dict:
    """What the store keeps of an evaluate node's outputs (headline value of the configured metric)."""
    spec = node.spec if isinstance(node, PlanNode) else node["spec"]
    ev = outputs["evaluation"]
    metric = spec.get("metric") or ev["metric"]
    value = ev["value"] if ev.get("metric") == metric else (ev.get("mean") or {}).get(metric)
    return {"model_key": spec["model_node"], "benchmark": spec["benchmark"], "dataset": spec["dataset"]["name"],
            "protocol": ev.get("protocol", spec.get("protocol")), "metric": metric, "value": value,
            "mean": ev.get("mean") or {}, "images": ev.get("images") or [], "predictions": ev.get("predictions")}


class Scheduler:
    """Runs a plan to completion against a store with an executor. One instance per orchestrator process."""

    def __init__(self, store: Store, executor: Executor | Callable[[], Executor], runs_dir: Path, *,
                 owner: str | None = None,
                 lease_seconds: float = 60.0, heartbeat_seconds: float | None = None, retry_failed: bool = False,
                 poll_seconds: float = 0.1, store_poll_seconds: float = 2.0, max_attempts: int = 3,
                 display: bool = True, clock: Callable[[], float] = time.time):
        self.store = store
        self._executor = executor if isinstance(executor, Executor) else None
        self._make_executor = None if isinstance(executor, Executor) else executor
        self._hooked = False
        self.runs_dir = Path(runs_dir)
        self.owner = owner or new_owner()
        self.lease = lease_seconds
        self.heartbeat_every = heartbeat_seconds or max(0.05, lease_seconds / 4)
        self.retry_failed = retry_failed
        self.poll = poll_seconds              # how often our own jobs are looked at (no store access)
        self.store_poll = store_poll_seconds  # how often the store's change log is read when nothing happens here
        self.max_attempts = max(1, max_attempts)
        self.show = display
        self.clock = clock
        self.running: dict[str, Job] = {}
        self._attempted: set[str] = set()
        self._held: set[str] = set()       # claimed keys whose leases the heartbeat thread renews
        self._lost: set[str] = set()       # keys whose lease another orchestrator took
        self._handed: dict[str, Job] = {}  # our jobs of those keys: left running for the new owner
        self._lock = threading.Lock()
        self.view: StateView | None = None
        self._unavailable: StoreUnavailable | None = None   # set by the heartbeat thread

    @property
    def executor(self) -> Executor:
        """The executor, created on first need (a run with nothing to do starts no worker)."""
        if self._executor is None:
            self._executor = self._make_executor()
        if not self._hooked:
            self._hooked = True
            hooks = getattr(self._executor, "resubmit_hooks", None)
            if hooks is not None:  # a job submitted again (Slurm requeue) has a new id: keep the node's current
                hooks.append(self._resubmitted)
        return self._executor

    def _resubmitted(self, job: Job) -> None:
        self.store.set_job(job.task.key, self.owner, job.job_id, self._stored_run_dir(job.task.run_dir))

    def close(self) -> None:
        """Close the executor this scheduler created; one it was given (shared by several runs: a budgeted
        ranking's observations) stays open, without this scheduler's hooks."""
        hooks = getattr(self._executor, "resubmit_hooks", None)
        if hooks is not None and self._resubmitted in hooks:
            hooks.remove(self._resubmitted)
        if self._executor is not None and self._make_executor is not None:
            self._executor.close()

    # -------------------------------------------------------------------------------------------- helpers
    def _task(self, node: PlanNode) -> Task:
        inputs = {n.key: (n.result or {}).get("outputs", {}) for n in self.store.nodes(node.deps)}
        spec = dict(node.spec, inputs=inputs)
        return Task(key=node.key, kind=node.kind, name=node.name, spec=spec, run_dir=(self.runs_dir / node.key).resolve(),
                    gpus=node.gpus)

    def _stored_run_dir(self, run_dir: Path) -> str:
        """A run folder as the store keeps it: relative to the results folder (`runs/KEY`; read back with
        `orchestrator.store.engine.run_folder`), so that a copied results folder reads its own runs."""
        results = self.runs_dir.resolve().parent
        try:
            return str(Path(run_dir).resolve().relative_to(results))
        except ValueError:   # a run folder outside the results folder: kept as it is
            return str(run_dir)

    def _drop(self, key: str) -> None:
        with self._lock:
            self._held.discard(key)

    def _beat(self, stop: threading.Event) -> None:
        """Renew our leases every heartbeat interval, also while the main loop waits on a slow job start."""
        while not stop.wait(self.heartbeat_every):
            with self._lock:
                keys = list(self._held)
            if not keys:
                continue
            try:
                kept = self.store.heartbeat(keys, self.owner, self.lease)
            except StoreUnavailable as exc:  # retried for store.retry_seconds already: the loop stops on it
                self._unavailable = exc
                continue
            except Exception:  # anything else: try again at the next beat
                continue
            with self._lock:
                self._lost.update(k for k in keys if k not in kept and k in self._held)

    def _finish(self, key: str, state: str, **kwargs) -> bool:
        won = self.store.finish(key, self.owner, state, **kwargs)
        if won and self.view is not None:
            self.view.set(key, state, self.owner, None)
        return won

    def _release(self, key: str, state: str, error: str) -> bool:
        done = self.store.release(key, self.owner, state, error=error)
        if done and self.view is not None:
            self.view.set(key, state, self.owner, None)
        return done

    def _record(self, node: PlanNode, job: Job, display: Display) -> None:
        self._drop(node.key)
        state = job.state()
        if state == JobState.CANCELLED:
            return
        res = job.result()
        seconds = res.get("seconds")
        if res.get("status") == "ok":
            outputs = res.get("outputs") or {}
            evaluation = evaluation_record(node, outputs) if node.kind == "evaluate" else None
            if evaluation is not None:  # per-image rows live in their own table
                res = dict(res, outputs=dict(outputs, evaluation={k: v for k, v in outputs["evaluation"].items()
                                                                  if k != "images"}))
            if self._finish(node.key, DONE, result=res, evaluation=evaluation, seconds=seconds):
                extra = ""
                if evaluation is not None and evaluation["value"] is not None:
                    extra = f": {evaluation['metric']} {evaluation['value']:.2f}"
                display.event(f"done    {node.name} ({format_seconds(seconds or 0)}){extra}")
            else:
                display.event(f"late    {node.name}: another orchestrator recorded it first (kept as superseded)")
            return
        error = str(res.get("error") or "unknown error")
        if state in (JobState.FAILED, JobState.LOST) and read_result(job.task.run_dir) is None:
            # the job vanished without a word (killed, its fork server died, Slurm lost it): not the node's fault
            row = self.store.node(node.key)
            attempts = row.attempts if row is not None else self.max_attempts
            what = f"lost: {error.splitlines()[0]}"
            if attempts < self.max_attempts:
                if self._release(node.key, INTERRUPTED, what):
                    display.event(f"lost    {node.name}: {what[6:]}; retrying from its last checkpoint "
                                  f"(attempt {attempts + 1}/{self.max_attempts})")
                return
            error = f"{what} (gave up after {attempts} attempts; executor.max_attempts)\n{error}"
        if self._finish(node.key, FAILED, result=res, error=error, seconds=seconds):
            display.event(f"FAILED  {node.name}: {error.splitlines()[0] if error else ''}")

    def _start(self, node: PlanNode, display: Display) -> bool:
        """Claim and start `node`; False when another orchestrator won it."""
        commit, dirty = code_version()
        before = self.view.state(node.key)
        if not self.store.claim(node.key, self.owner, self.lease, host=socket.gethostname(),
                                retry_failed=self.retry_failed and node.key not in self._attempted,
                                code=(commit, dirty)):
            self.view.recheck([node.key])
            return False
        self._attempted.add(node.key)
        self.view.set(node.key, RUNNING, self.owner, self.clock() + self.lease)
        with self._lock:
            self._held.add(node.key)
        task = self._task(node)
        info = self.store.node(node.key)   # the job id an earlier (dead) owner stored, and the attempt count
        done = read_result(task.run_dir)
        if done is not None and done.get("status") == "ok":
            # the job finished but its orchestrator died before recording it: same key, same folder, same result
            self._record(node, _Finished(task, done), display)
            return True
        job = None
        if before == RUNNING and info.job_id:  # taken over from a dead orchestrator: its job may live on
            job = self.executor.attach(info.job_id, task)
            if job is not None:   # the same job goes on: not a new attempt
                self.store.continue_attempt(node.key, self.owner)
                display.event(f"attach  {node.name} (job {job.job_id})")
        if job is None:
            try:
                job = self.executor.submit(task)
            except Exception as exc:
                self._drop(node.key)
                self._finish(node.key, FAILED, error=f"cannot start the job: {exc}")
                display.event(f"FAILED  {node.name}: cannot start the job: {exc}")
                return True
            display.event(f"start   {node.name}" + (f" (attempt {info.attempts})" if info.attempts > 1 else ""))
        self.store.set_job(node.key, self.owner, job.job_id, self._stored_run_dir(task.run_dir))
        self.running[node.key] = job
        return True

    # -------------------------------------------------------------------------------------------- the loop
    def run(self, plan: Plan) -> RunReport:
        """Run every node of `plan` that is not done (by this or another orchestrator); returns the report."""
        display = Display(len(plan), enabled=self.show)
        previous = signal.getsignal(signal.SIGTERM)
        if hasattr(signal, "SIGTERM") and _main_thread():
            signal.signal(signal.SIGTERM, _terminate)
        stop = threading.Event()
        beater = threading.Thread(target=self._beat, args=(stop,), name="heartbeat", daemon=True)
        beater.start()
        try:
            return self._loop(plan, display)
        except StoreUnavailable:
            self._abandon(display)
            raise
        except BaseException:
            self._stop_all(display)
            raise
        finally:
            stop.set()
            beater.join(5)
            display.close()
            if _main_thread():
                signal.signal(signal.SIGTERM, previous)

    def _loop(self, plan: Plan, display: Display) -> RunReport:
        priority = critical_path(plan)
        order = sorted(plan.nodes, key=lambda k: (-priority[k], k))
        ran: list[str] = []
        view = self.view = StateView(self.store, list(plan.nodes))
        missing = [k for k in plan.nodes if k not in view.rows]
        if missing:
            raise StereoError(f"{len(missing)} node(s) of the plan are not in the store (add_nodes first)")
        seen_version, next_refresh, blocked = -1, 0.0, set()
        while True:
            if self._unavailable is not None:   # our leases cannot be renewed: stop rather than run unowned
                raise self._unavailable
            with self._lock:
                lost, self._lost = self._lost, set()
            for key in lost:  # our lease was taken (we stalled past it): the new owner may have re-attached
                self._drop(key)
                job = self.running.pop(key, None)
                if job is not None:
                    display.event(f"lost    {plan.nodes[key].name}: another orchestrator took it over "
                                  f"(its job {job.job_id} is left to it)")
                    self._handed[key] = job
                view.recheck([key])
            for key, job in list(self.running.items()):
                if job.done():
                    self._record(plan.nodes[key], job, display)
                    ran.append(key)
                    del self.running[key]
            now = time.monotonic()
            tick = now >= next_refresh   # also re-plans: a lease may have run out without any change
            if tick:
                view.refresh()
                self._recheck_expired(plan, view)
                self._watch_handed(plan, display)
                next_refresh = now + self.store_poll
            started = False
            if view.version != seen_version or tick:
                seen_version = view.version
                blocked = self._blocked(plan, view)
                for key in self._continuations_first(order, plan):
                    if key in self.running or key in blocked or not self._claimable(key, view):
                        continue
                    node = plan.nodes[key]
                    if not all(view.state(d) == DONE for d in node.deps if d in view.rows):
                        continue
                    finished = read_result(self.runs_dir / key)
                    if not (finished and finished.get("status") == "ok") and \
                            not self.executor.free_for(self._probe(node)):
                        continue
                    started |= self._start(node, display)
            done = sum(1 for k in plan.nodes if view.state(k) == DONE)
            display.update(done, {k: (plan.nodes[k], self.runs_dir / k) for k in self.running})
            if started:
                continue
            if not self.running and not self._handed and self._finished(plan, view, blocked):
                report = RunReport(ran=ran)
                failed = [k for k in plan.nodes if view.state(k) != DONE and k not in blocked]
                errors = {n.key: n.error for n in self.store.nodes(failed)} if failed else {}
                for key in plan.nodes:
                    if view.state(key) == DONE:
                        report.done.append(key)
                    elif key in blocked:
                        report.blocked.append(key)
                    else:
                        report.failed[key] = errors.get(key) or view.state(key)
                display.update(done, {}, force=True)
                view.refresh()                        # read the log to its end (our own last records too), then
                self.store.prune_changes(view.seq)   # prune what was consumed: a finished run leaves it short
                return report
            time.sleep(self.poll)

    def _continuations_first(self, order: list[str], plan: Plan) -> list[str]:
        """`order`, with the nodes a parked process of the executor waits for first (the next link of a training
        whose process is still warm: it takes no new slot; `executors.local`), else unchanged."""
        waiting = getattr(self._executor, "parked_keys", None)
        parked = waiting() if waiting is not None else ()
        if not parked:
            return order
        return sorted(order, key=lambda k: plan.nodes[k].spec.get("resume") not in parked)

    def _recheck_expired(self, plan: Plan, view: StateView) -> None:
        """Another owner's node whose lease seems to have run out: read its lease again (one query for all),
        since heartbeats are not logged; a really expired one is then claimable."""
        now = self.clock()
        stale = [k for k, (state, owner, expires) in view.rows.items()
                 if state == RUNNING and owner != self.owner and expires is not None and expires < now
                 and k in plan.nodes]
        if stale:
            view.recheck(stale)

    def _probe(self, node: PlanNode) -> Task:
        return Task(key=node.key, kind=node.kind, name=node.name, spec=node.spec, run_dir=self.runs_dir / node.key,
                    gpus=node.gpus)

    def _claimable(self, key: str, view: StateView) -> bool:
        state, owner, expires = view.rows[key]
        if state in (PENDING, INTERRUPTED):
            return True
        if state == FAILED:
            return self.retry_failed and key not in self._attempted
        if state == RUNNING:
            return owner != self.owner and expires is not None and expires < self.clock()
        return False

    def _final_failure(self, key: str, view: StateView) -> bool:
        return view.state(key) == FAILED and not (self.retry_failed and key not in self._attempted)

    def _blocked(self, plan: Plan, view: StateView) -> set[str]:
        """Nodes that cannot run because a node they depend on failed for good."""
        failed = {k for k in plan.nodes if self._final_failure(k, view)}
        return plan.descendants(failed) - failed if failed else set()

    def _finished(self, plan: Plan, view: StateView, blocked: set[str]) -> bool:
        return all(view.state(k) == DONE or k in blocked or self._final_failure(k, view) for k in plan.nodes)

    def _watch_handed(self, plan: Plan, display: Display) -> None:
        """Jobs whose lease another orchestrator took are never cancelled while the node names them (the new
        owner re-attached, or is about to try); only once it runs a job of its own is ours a duplicate."""
        for key, job in list(self._handed.items()):
            if job.done():
                del self._handed[key]
                continue
            row = self.store.node(key)
            if row is not None and row.job_id and row.job_id != job.job_id:
                display.event(f"stop    {plan.nodes[key].name}: its new owner runs job {row.job_id}; ours "
                              f"({job.job_id}) would duplicate it")
                job.cancel()
                del self._handed[key]

    def _stop_all(self, display: Display) -> None:
        """Ctrl-C / SIGTERM: stop our jobs and mark their nodes interrupted (their checkpoints stay)."""
        for key, job in list(self.running.items()):
            try:
                job.cancel()
            finally:
                self._drop(key)
                self.store.release(key, self.owner, INTERRUPTED, error="interrupted")
                display.event(f"stopped {job.task.name} (interrupted; it resumes on the next run)")
        self.running.clear()

    def _abandon(self, display: Display) -> None:
        """The store is gone: jobs that outlive us (Slurm) keep running and are re-attached by the next run;
        local ones are stopped (they would die with us anyway). Nothing is written to the store."""
        keeps = getattr(self._executor, "jobs_outlive_orchestrator", False)
        for key, job in list(self.running.items()):
            self._drop(key)
            if not keeps:
                job.cancel()
        if keeps and self.running:
            display.event(f"left {len(self.running)} job(s) running; run the command again to re-attach")
        self.running.clear()


class _Finished(Job):
    """A result already in the run folder (recorded without running anything)."""

    def __init__(self, task: Task, result: dict):
        super().__init__(task, "finished")
        self._result = result

    def state(self) -> JobState:
        return JobState.DONE

    def cancel(self) -> None:
        pass

    def result(self, timeout: float | None = None, poll: float = 0.1) -> dict:
        return self._result


def _main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


def _terminate(signum, frame):
    raise KeyboardInterrupt


# ------------------------------------------------------------------------------------------------ entry points

def execute(config, store: Store, plan: Plan, experiment_id: int, *, retry_failed: bool = False,
            rerun: Iterable[str] = (), display: bool = True, executor: Executor | None = None) -> RunReport:
    """Store the plan's nodes, apply `--rerun`, and run what is not done yet."""
    for scheme, moved in adopt_earlier(store, config, plan).items():
        if display:
            print(f"store: {moved} stored node(s) of an earlier key derivation ({scheme}) moved to their current "
                  f"keys (same inputs, same computation)", file=sys.stderr)
    states = store.states(list(plan.nodes))
    if rerun or any(states.get(k) != DONE for k in plan.nodes):
        check_runnable(config)  # the model, training options and protocol, before anything is stored or started
    store.add_nodes([n.as_row() for n in plan], experiment_id)
    if rerun:
        reset = reset_nodes(store, plan, rerun, config.runs_dir)
        if display:
            print(f"rerun: {len(reset)} node(s) reset", file=sys.stderr)
    scheduler = Scheduler(store, executor or (lambda: create_executor(config)), config.runs_dir,
                          lease_seconds=config.executor.lease_seconds, heartbeat_seconds=config.executor.heartbeat,
                          max_attempts=config.executor.max_attempts, retry_failed=retry_failed, display=display)
    try:
        return scheduler.run(plan)
    finally:
        scheduler.close()


def summarize(report: RunReport, plan: Plan, stream=None, label: str = "") -> None:
    """The closing lines of a run: what failed (with the first line of its error) and what it blocked.
    `label` names the plan (`rank: 60/60 nodes done`), so that a command running two plans says which is which."""
    stream = stream or sys.stderr
    ran = len(report.ran)
    print(f"{label + ': ' if label else ''}{len(report.done)}/{len(plan)} nodes done ({ran} run now), "
          f"{len(report.failed)} failed, "
          f"{len(report.blocked)} waiting on a failure", file=stream)
    for key, error in report.failed.items():
        first = (error or "").strip().splitlines()[0] if error else ""
        print(f"  failed: {plan.nodes[key].name} [{key}]: {first}", file=stream)
    if report.failed:
        print("  see `orchestrate logs NODE`; retry with --retry-failed", file=stream)
