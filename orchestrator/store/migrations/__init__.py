"""Alembic migration scripts of the store, run by `orchestrator.store.versions` (no alembic.ini needed).

`python -m orchestrator.store.migrations "what changes"` writes a new revision on top of the current head
(see README.md in this folder)."""
