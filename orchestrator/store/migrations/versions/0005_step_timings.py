"""Measured step times (`orchestrate models bench`), read by `--dry-run` estimates: table `step_timings`.

Revision ID: 0005
Revises: 0004
"""
import sqlalchemy as sa
from alembic import op

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None


def upgrade() -> None:
    if "step_timings" in sa.inspect(op.get_bind()).get_table_names():
        return   # a store whose tables were created at a later head, then marked older (tests simulate old stores so)
    op.create_table(
        "step_timings",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("model", sa.String(300), nullable=False),
        sa.Column("model_args", sa.String(2000), nullable=False),
        sa.Column("device", sa.String(32), nullable=False),
        sa.Column("device_name", sa.String(300), nullable=False),
        sa.Column("batch", sa.Integer(), nullable=False),
        sa.Column("crop_h", sa.Integer(), nullable=False),
        sa.Column("crop_w", sa.Integer(), nullable=False),
        sa.Column("precision", sa.String(8), nullable=False),
        sa.Column("steps", sa.Integer(), nullable=False),
        sa.Column("train_step_s", sa.Float(), nullable=True),
        sa.Column("eval_s", sa.Float(), nullable=True),
        sa.Column("measured_at", sa.Float(), nullable=False),
        sa.UniqueConstraint("model", "model_args", "device_name", "batch", "crop_h", "crop_w", "precision",
                            name="uq_step_timing"))
