"""Queries of the scheduler: claiming a node under a lease, renewing it, recording the outcome (one conditional
UPDATE each: exactly one attempt wins), giving a node back, resetting it for `--rerun`."""
from __future__ import annotations

import time
from typing import Iterable, Sequence

from sqlalchemy import delete, func, or_, select, update
from sqlalchemy.orm import Session

from orchestrator.store.engine import StoreBase, finite, retrying
from orchestrator.store.schema import (Attempt, Evaluation, ExperimentNode, FAILED, INTERRUPTED, ImageMetric, Node,
                                       PENDING, Prediction, RUNNING)


class LeaseQueries(StoreBase):
    @retrying
    def node(self, key: str) -> Node | None:
        with self.session() as s:
            return s.get(Node, key)

    @retrying
    def nodes(self, keys: Iterable[str] | None = None, *, experiment_id: int | None = None) -> list[Node]:
        with self.session() as s:
            q = select(Node)
            if keys is not None:
                q = q.where(Node.key.in_(list(keys)))
            if experiment_id is not None:
                q = q.join(ExperimentNode, ExperimentNode.node_key == Node.key).where(
                    ExperimentNode.experiment_id == experiment_id)
            return list(s.scalars(q.order_by(Node.created_at, Node.key)))

    @retrying
    def states(self, keys: Iterable[str]) -> dict[str, str]:
        keys = list(keys)
        out: dict[str, str] = {}
        with self.session() as s:
            for i in range(0, len(keys), 500):
                out.update(dict(s.execute(select(Node.key, Node.state).where(Node.key.in_(keys[i:i + 500]))).all()))
        return out

    @retrying
    def find_nodes(self, pattern: str) -> list[Node]:
        """Nodes whose key starts with `pattern`, or whose name or kind equals it."""
        with self.session() as s:
            return list(s.scalars(select(Node).where(or_(Node.key.startswith(pattern), Node.name == pattern,
                                                         Node.kind == pattern))))

    @retrying
    def claim(self, key: str, owner: str, lease_seconds: float, *, host: str | None = None,
              retry_failed: bool = False, code: tuple[str | None, bool | None] = (None, None)) -> bool:
        """Take a node for `owner` in one conditional UPDATE: pending/interrupted (failed with retry_failed), or
        running under an expired lease. True when this call got it (row count 1). Liveness is the lease only:
        an owner is a random token, never a host or process id."""
        now = time.time()
        claimable = [Node.state.in_([PENDING, INTERRUPTED] + ([FAILED] if retry_failed else [])),
                     (Node.state == RUNNING) & (Node.lease_expires < now)]
        with self.session() as s:
            res = s.execute(update(Node).where(Node.key == key, or_(*claimable)).values(
                state=RUNNING, lease_owner=owner, lease_expires=now + lease_seconds, heartbeat_at=now,
                attempts=Node.attempts + 1, started_at=now, finished_at=None, host=host, error=None,
                code_commit=code[0], code_dirty=code[1]).execution_options(synchronize_session=False))
            if res.rowcount != 1:
                return False
            self._log_change(s, [{"node_key": key, "state": RUNNING, "lease_owner": owner,
                                  "lease_expires": now + lease_seconds}])
            return True

    @retrying
    def heartbeat(self, keys: Sequence[str], owner: str, lease_seconds: float) -> set[str]:
        """Extend the leases `owner` holds; returns the keys whose lease was still ours."""
        if not keys:
            return set()
        now = time.time()
        with self.session() as s:
            s.execute(update(Node).where(Node.key.in_(list(keys)), Node.lease_owner == owner, Node.state == RUNNING)
                      .values(lease_expires=now + lease_seconds, heartbeat_at=now)
                      .execution_options(synchronize_session=False))
            return set(s.scalars(select(Node.key).where(Node.key.in_(list(keys)), Node.lease_owner == owner,
                                                        Node.state == RUNNING)))

    @retrying
    def set_job(self, key: str, owner: str, job_id: str, run_dir: str) -> None:
        with self.session() as s:
            s.execute(update(Node).where(Node.key == key, Node.lease_owner == owner, Node.state == RUNNING)
                      .values(job_id=job_id, run_dir=run_dir).execution_options(synchronize_session=False))

    @retrying
    def finish(self, key: str, owner: str, state: str, *, result: dict | None = None, error: str | None = None,
               evaluation: dict | None = None, seconds: float | None = None) -> bool:
        """Record a node's outcome in one conditional UPDATE (`state = running AND lease_owner = owner`); an
        evaluation result is stored in the same transaction, so a node is never `done` without its numbers.

        False when `owner` no longer holds the node: its result is then kept as a superseded attempt and the
        winner's stays. Calling it again after a commit whose answer was lost (a dropped connection) is True."""
        now = time.time()
        with self.session() as s:
            values = dict(state=state, finished_at=now, error=error, result=result, lease_expires=None)
            values["seconds"] = seconds if seconds is not None else (
                now - Node.started_at)  # SQL expression: no read before the write
            res = s.execute(update(Node).where(Node.key == key, Node.lease_owner == owner, Node.state == RUNNING)
                            .values(**values).execution_options(synchronize_session=False))
            won = res.rowcount == 1
            row = s.execute(select(Node.attempts, Node.state, Node.lease_owner, Node.finished_at)
                            .where(Node.key == key)).first()
            if not won and row is not None and row.lease_owner == owner and row.state == state:
                return True   # our own earlier commit (this is a retry after a lost reply)
            s.add(Attempt(node_key=key, attempt=row.attempts if row else None, owner=owner, state=state,
                          superseded=not won, result=result, error=error, recorded_at=now))
            if not won:
                return False
            self._log_change(s, [{"node_key": key, "state": state, "lease_owner": owner, "lease_expires": None}])
            if evaluation is not None:
                self._store_evaluation(s, key, evaluation)
            return True

    def _store_evaluation(self, s: Session, key: str, ev: dict) -> None:
        s.execute(delete(Evaluation).where(Evaluation.node_key == key))
        s.flush()
        row = Evaluation(node_key=key, model_key=ev["model_key"], benchmark=ev["benchmark"], dataset=ev["dataset"],
                         protocol=ev["protocol"], metric=ev["metric"], value=finite(ev.get("value")),
                         metrics={k: finite(v) for k, v in (ev.get("mean") or {}).items()},
                         n_images=len(ev.get("images") or []))
        s.add(row)
        s.flush()
        s.add_all([ImageMetric(evaluation_id=row.id, image=str(im.get("name")), valid_pixels=im.get("valid_pixels"),
                               metrics={k: finite(v) for k, v in im.items() if k not in ("name", "valid_pixels")})
                   for im in ev.get("images") or []])
        s.add_all([Prediction(evaluation_id=row.id, image=str(name), path=str(path))
                   for name, path in (ev.get("predictions") or {}).items()])

    @retrying
    def continue_attempt(self, key: str, owner: str) -> None:
        """A claim that took over a live job (re-attached) continues that job's attempt: attempts count jobs
        that failed, not changes of owner (`claim` counted one)."""
        with self.session() as s:
            s.execute(update(Node).where(Node.key == key, Node.lease_owner == owner, Node.state == RUNNING,
                                         Node.attempts > 1)
                      .values(attempts=Node.attempts - 1).execution_options(synchronize_session=False))

    @retrying
    def release(self, key: str, owner: str, state: str = INTERRUPTED, error: str | None = None) -> bool:
        """Give a claimed node back (Ctrl-C, a lost job to retry) so another run can take it; the outcome is kept
        as an attempt. False when `owner` no longer held it."""
        now = time.time()
        with self.session() as s:
            res = s.execute(update(Node).where(Node.key == key, Node.lease_owner == owner, Node.state == RUNNING)
                            .values(state=state, lease_expires=None, finished_at=now, error=error)
                            .execution_options(synchronize_session=False))
            if res.rowcount != 1:
                return False
            attempt = s.scalar(select(Node.attempts).where(Node.key == key))
            s.add(Attempt(node_key=key, attempt=attempt, owner=owner, state=state, superseded=False, error=error,
                          recorded_at=now))
            self._log_change(s, [{"node_key": key, "state": state, "lease_owner": owner, "lease_expires": None}])
            return True

    @retrying
    def reset(self, keys: Iterable[str]) -> int:
        """Mark nodes for recomputation (`--rerun`): back to pending, results and evaluations dropped."""
        keys = list(keys)
        if not keys:
            return 0
        with self.session() as s:
            ev_ids = list(s.scalars(select(Evaluation.id).where(Evaluation.node_key.in_(keys))))
            if ev_ids:
                s.execute(delete(ImageMetric).where(ImageMetric.evaluation_id.in_(ev_ids)))
                s.execute(delete(Prediction).where(Prediction.evaluation_id.in_(ev_ids)))
                s.execute(delete(Evaluation).where(Evaluation.id.in_(ev_ids)))
            chosen = list(s.scalars(select(Node.key).where(Node.key.in_(keys), Node.state != RUNNING)))
            res = s.execute(update(Node).where(Node.key.in_(chosen), Node.state != RUNNING).values(
                state=PENDING, result=None, error=None, attempts=0, finished_at=None, seconds=None)
                .execution_options(synchronize_session=False))
            s.execute(update(Attempt).where(Attempt.node_key.in_(chosen)).values(superseded=True)
                      .execution_options(synchronize_session=False))   # a rerun replaces every earlier result
            self._log_change(s, [{"node_key": k, "state": PENDING, "lease_owner": None, "lease_expires": None}
                                 for k in chosen])
            return res.rowcount

    @retrying
    def attempts(self, key: str | None = None) -> list[Attempt]:
        """Recorded outcomes (winners and superseded late finishers), oldest first."""
        with self.session() as s:
            q = select(Attempt).order_by(Attempt.id)
            if key is not None:
                q = q.where(Attempt.node_key == key)
            return list(s.scalars(q))

    @retrying
    def counts(self) -> dict[str, int]:
        with self.session() as s:
            return dict(s.execute(select(Node.state, func.count()).group_by(Node.state)).all())
