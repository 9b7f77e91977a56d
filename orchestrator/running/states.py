"""What the scheduler knows of node states: lease owners (random tokens), the plan's states kept current from
the store's change log (`StateView`), and `--rerun`'s reset of nodes to pending.

Why a change log: the loop keeps the plan's states in memory and asks the store only for the changes numbered
after the last it saw (`Store.changes_since`), at most every `store_poll_seconds`; its own claims and records
update the memory directly. A waiting orchestrator thus costs a shared server one small query per poll.
"""
from __future__ import annotations

import shutil
import time
import uuid
from pathlib import Path
from typing import Iterable

from orchestrator.planning.graph import Plan
from orchestrator.store import RUNNING, Store
from stereo.errors import StereoError


def new_owner() -> str:
    """A lease owner: a random token (unique across hosts, containers and PID namespaces)."""
    return uuid.uuid4().hex


GAP_SECONDS = 60.0   # how long a missing change number is asked for again (a PostgreSQL transaction still open)


class StateView:
    """The plan's node states as this orchestrator last saw them: {key: [state, lease_owner, lease_expires]},
    filled once, then kept current from the store's change log (and from our own writes)."""

    def __init__(self, store: Store, keys: list[str]):
        self.store = store
        self.seq = store.last_change()           # first the position, then the look: nothing falls between
        self.rows = {k: list(v) for k, v in store.lease_states(keys).items()}
        self.applied: dict[str, int] = {}
        self.gaps: dict[int, float] = {}
        self.version = 0                         # bumped on every change (the loop re-plans only then)

    def set(self, key: str, state: str, owner: str | None, expires: float | None, seq: int | None = None) -> None:
        if key not in self.rows:
            return
        if seq is not None:
            if seq <= self.applied.get(key, 0):
                return
            self.applied[key] = seq
        self.rows[key] = [state, owner, expires]
        self.version += 1

    def refresh(self) -> None:
        """Apply the changes numbered after the last one seen (and any gaps that have been filled since)."""
        now = time.monotonic()
        self.gaps = {g: t for g, t in self.gaps.items() if now - t < GAP_SECONDS}
        changes = self.store.changes_since(self.seq, sorted(self.gaps))
        first_new = next((c[0] for c in changes if c[0] > self.seq), None)
        if first_new is not None and first_new > self.seq + 1 and self.store.first_change() > self.seq + 1:
            # the changes after our position were pruned (another scheduler consumed them): a full look instead
            self.seq = self.store.last_change()
            self.gaps = {}
            self.recheck(list(self.rows))
            changes = self.store.changes_since(self.seq)
        for seq, key, state, owner, expires in changes:
            self.gaps.pop(seq, None)
            if seq > self.seq:
                self.gaps.update({g: now for g in range(self.seq + 1, seq)})
                self.seq = seq
            self.set(key, state, owner, expires, seq)

    def recheck(self, keys: list[str]) -> None:
        """Read the leases of `keys` again (another owner's heartbeats are not in the change log)."""
        for key, (state, owner, expires) in self.store.lease_states(keys).items():
            if self.rows.get(key) != [state, owner, expires]:
                self.rows[key] = [state, owner, expires]
                self.version += 1

    def state(self, key: str) -> str:
        return self.rows[key][0]


def reset_nodes(store: Store, plan: Plan, patterns: Iterable[str], runs_dir: Path) -> list[str]:
    """`--rerun`: the nodes matching each pattern (key prefix, name, kind or label) and everything that depends
    on them go back to pending with their run folders removed. Returns the keys reset."""
    chosen: set[str] = set()
    for pattern in patterns:
        found = plan.select(pattern)
        if not found:
            raise StereoError(f"--rerun {pattern!r} matches no node of this plan (give a key prefix, a node name "
                              f"such as finetune:FSD, a kind such as evaluate, or a row label)")
        chosen.update(n.key for n in found)
    keys = sorted(plan.descendants(chosen))
    busy = [n.name for n in store.nodes(keys) if n.state == RUNNING]
    if busy:
        raise StereoError(f"--rerun: {', '.join(busy)} is running now; stop it first")
    store.reset(keys)
    for key in keys:
        shutil.rmtree(runs_dir / key, ignore_errors=True)
    return keys
