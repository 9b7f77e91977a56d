"""The first released schema (meta schema_version 1): experiments, nodes and their links, evaluations with
per-image metrics and predictions, rankings, dataset statistics, imported results.

Revision ID: 0001
Revises: (none)
"""
import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table("meta", sa.Column("key", sa.String(64), primary_key=True),
                    sa.Column("value", sa.Text(), nullable=False))
    op.create_table(
        "experiments",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("name", sa.String(200), nullable=False, unique=True),
        sa.Column("protocol", sa.String(64), nullable=False),
        sa.Column("benchmarks", sa.JSON(), nullable=False),
        sa.Column("config", sa.JSON(), nullable=False),
        sa.Column("updated_at", sa.Float(), nullable=False))
    op.create_table(
        "nodes",
        sa.Column("key", sa.String(64), primary_key=True),
        sa.Column("kind", sa.String(32), nullable=False),
        sa.Column("name", sa.String(300), nullable=False),
        sa.Column("spec", sa.JSON(), nullable=False),
        sa.Column("deps", sa.JSON(), nullable=False),
        sa.Column("state", sa.String(16), nullable=False),
        sa.Column("attempts", sa.Integer(), nullable=False),
        sa.Column("created_at", sa.Float(), nullable=False),
        sa.Column("started_at", sa.Float(), nullable=True),
        sa.Column("finished_at", sa.Float(), nullable=True),
        sa.Column("seconds", sa.Float(), nullable=True),
        sa.Column("host", sa.String(200), nullable=True),
        sa.Column("code_commit", sa.String(64), nullable=True),
        sa.Column("code_dirty", sa.Boolean(), nullable=True),
        sa.Column("error", sa.Text(), nullable=True),
        sa.Column("lease_owner", sa.String(200), nullable=True),
        sa.Column("lease_expires", sa.Float(), nullable=True),
        sa.Column("heartbeat_at", sa.Float(), nullable=True),
        sa.Column("job_id", sa.String(200), nullable=True),
        sa.Column("run_dir", sa.Text(), nullable=True),
        sa.Column("result", sa.JSON(), nullable=True))
    op.create_index("ix_nodes_kind", "nodes", ["kind"])
    op.create_index("ix_nodes_state", "nodes", ["state"])
    op.create_index("ix_nodes_state_lease", "nodes", ["state", "lease_expires"])
    op.create_table(
        "rankings",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("experiment_id", sa.Integer(), sa.ForeignKey("experiments.id", ondelete="CASCADE"),
                  nullable=False),
        sa.Column("created_at", sa.Float(), nullable=False),
        sa.Column("source", sa.String(32), nullable=False),
        sa.Column("entries", sa.JSON(), nullable=False),
        sa.Column("failures", sa.JSON(), nullable=False))
    op.create_index("ix_rankings_experiment_id", "rankings", ["experiment_id"])
    op.create_table(
        "experiment_nodes",
        sa.Column("experiment_id", sa.Integer(), sa.ForeignKey("experiments.id", ondelete="CASCADE"),
                  primary_key=True),
        sa.Column("node_key", sa.String(64), sa.ForeignKey("nodes.key", ondelete="CASCADE"), primary_key=True),
        sa.Column("role", sa.String(32), nullable=False),
        sa.Column("label", sa.String(300), nullable=False),
        sa.Column("datasets", sa.JSON(), nullable=False),
        sa.Column("k", sa.Integer(), nullable=True),
        sa.Column("ranking_id", sa.Integer(), sa.ForeignKey("rankings.id"), nullable=True))
    op.create_table(
        "evaluations",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("node_key", sa.String(64), sa.ForeignKey("nodes.key", ondelete="CASCADE"), nullable=False),
        sa.Column("model_key", sa.String(64), nullable=False),
        sa.Column("benchmark", sa.String(32), nullable=False),
        sa.Column("dataset", sa.String(200), nullable=False),
        sa.Column("protocol", sa.String(64), nullable=False),
        sa.Column("metric", sa.String(16), nullable=False),
        sa.Column("value", sa.Float(), nullable=True),
        sa.Column("metrics", sa.JSON(), nullable=False),
        sa.Column("n_images", sa.Integer(), nullable=False),
        sa.UniqueConstraint("node_key", name="uq_evaluation_node"))
    op.create_index("ix_evaluations_model_key", "evaluations", ["model_key"])
    op.create_table(
        "image_metrics",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("evaluation_id", sa.Integer(), sa.ForeignKey("evaluations.id", ondelete="CASCADE"),
                  nullable=False),
        sa.Column("image", sa.String(300), nullable=False),
        sa.Column("valid_pixels", sa.Integer(), nullable=True),
        sa.Column("metrics", sa.JSON(), nullable=False))
    op.create_index("ix_image_metrics_evaluation_id", "image_metrics", ["evaluation_id"])
    op.create_table(
        "predictions",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("evaluation_id", sa.Integer(), sa.ForeignKey("evaluations.id", ondelete="CASCADE"),
                  nullable=False),
        sa.Column("image", sa.String(300), nullable=False),
        sa.Column("path", sa.Text(), nullable=False))
    op.create_index("ix_predictions_evaluation_id", "predictions", ["evaluation_id"])
    op.create_table(
        "dataset_stats",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("experiment_id", sa.Integer(), sa.ForeignKey("experiments.id", ondelete="CASCADE"),
                  nullable=False),
        sa.Column("dataset", sa.String(200), nullable=False),
        sa.Column("fingerprint", sa.String(64), nullable=True),
        sa.Column("stats", sa.JSON(), nullable=False),
        sa.UniqueConstraint("experiment_id", "dataset", name="uq_stats"))
    op.create_table(
        "imported_results",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("identity", sa.String(64), nullable=False),
        sa.Column("name", sa.String(300), nullable=False),
        sa.Column("kind", sa.String(32), nullable=False),
        sa.Column("datasets", sa.JSON(), nullable=False),
        sa.Column("metrics", sa.JSON(), nullable=False),
        sa.Column("source", sa.Text(), nullable=False),
        sa.UniqueConstraint("identity", name="uq_imported"))
    op.execute("INSERT INTO meta (key, value) VALUES ('schema_version', '1')")
