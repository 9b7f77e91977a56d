"""Tracking of changes: the append-only `node_changes` log a waiting scheduler reads instead of every node."""
from __future__ import annotations

from typing import Iterable, Sequence

from sqlalchemy import delete, func, or_, select

from orchestrator.store.engine import StoreBase, retrying
from orchestrator.store.schema import Node, NodeChange


class ChangeQueries(StoreBase):
    @retrying
    def lease_states(self, keys: Iterable[str]) -> dict[str, tuple]:
        """{key: (state, lease_owner, lease_expires)}: the few columns a scheduler watches, without specs."""
        keys = list(keys)
        out: dict[str, tuple] = {}
        with self.session() as s:
            for i in range(0, len(keys), 500):
                out.update({r[0]: tuple(r[1:]) for r in s.execute(
                    select(Node.key, Node.state, Node.lease_owner, Node.lease_expires)
                    .where(Node.key.in_(keys[i:i + 500]))).all()})
        return out

    @retrying
    def last_change(self) -> int:
        """The newest change number (0 for none): where a reader starts before taking its first full look."""
        with self.session() as s:
            return s.scalar(select(func.max(NodeChange.seq))) or 0

    @retrying
    def changes_since(self, seq: int, also: Sequence[int] = ()) -> list[tuple]:
        """State changes numbered above `seq` (plus the numbers in `also`: gaps a reader saw, which a slower
        PostgreSQL transaction may still fill), oldest first: (seq, key, state, lease_owner, lease_expires)."""
        with self.session() as s:
            cond = NodeChange.seq > seq
            if also:
                cond = or_(cond, NodeChange.seq.in_(list(also)))
            return [tuple(r) for r in s.execute(
                select(NodeChange.seq, NodeChange.node_key, NodeChange.state, NodeChange.lease_owner,
                       NodeChange.lease_expires).where(cond).order_by(NodeChange.seq)).all()]

    @retrying
    def first_change(self) -> int:
        """The oldest change number still kept (0 for none): a reader whose position is below it missed pruned
        changes and takes a full look instead (`prune_changes`)."""
        with self.session() as s:
            return s.scalar(select(func.min(NodeChange.seq))) or 0

    @retrying
    def prune_changes(self, upto: int) -> int:
        """Delete the changes numbered up to `upto` (what the scheduler that calls it has consumed), always
        keeping the newest row so that numbering goes on upwards. Another reader still behind `upto` notices
        (`first_change`) and reads the leases afresh. Returns the rows deleted."""
        with self.session() as s:
            newest = s.scalar(select(func.max(NodeChange.seq))) or 0
            res = s.execute(delete(NodeChange).where(NodeChange.seq <= min(upto, newest - 1)))
            return res.rowcount or 0
