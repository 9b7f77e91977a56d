"""Keys are derived by content fingerprints from here on: every node records the derivation of its key
(`nodes.key_scheme`; NULL for the nodes made before, whose keys hashed modification times), and `rekeys` records
each stored node that was moved to its current key because its inputs were proven equal
(`orchestrator.planning.earlier`).

Revision ID: 0006
Revises: 0005
"""
import sqlalchemy as sa
from alembic import op

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None


def upgrade() -> None:
    inspector = sa.inspect(op.get_bind())
    # (skipped where present: a store whose tables were created at a later head, then marked older, as tests do)
    if "key_scheme" not in {c["name"] for c in inspector.get_columns("nodes")}:
        op.add_column("nodes", sa.Column("key_scheme", sa.String(32), nullable=True))
    if "rekeys" in inspector.get_table_names():
        return
    op.create_table(
        "rekeys",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("old_key", sa.String(64), nullable=False),
        sa.Column("new_key", sa.String(64), nullable=False),
        sa.Column("scheme", sa.String(64), nullable=False),
        sa.Column("at", sa.Float(), nullable=False))
    op.create_index("ix_rekeys_old_key", "rekeys", ["old_key"])
