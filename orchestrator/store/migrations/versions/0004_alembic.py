"""The store's schema is managed by Alembic from here on (meta schema_version 3): programs from before refuse
it as newer instead of guessing; this program compares `alembic_version` with its own revisions.

Revision ID: 0004
Revises: 0003
"""
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.execute("UPDATE meta SET value = '3' WHERE key = 'schema_version'")
