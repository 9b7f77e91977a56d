"""Rankings record what they were made from (meta schema_version 2): per benchmark the metric and protocol,
and the fine-tune nodes ranked.

Revision ID: 0003
Revises: 0002
"""
import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.add_column("rankings", sa.Column("basis", sa.JSON(), nullable=True))
    op.execute("UPDATE meta SET value = '2' WHERE key = 'schema_version'")
