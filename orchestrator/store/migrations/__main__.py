"""`python -m orchestrator.store.migrations "what changes"`: a new, empty revision on top of the current head."""
from __future__ import annotations

import re
import sys

from orchestrator.store.versions import MIGRATIONS, head

TEMPLATE = '''"""{message}

Revision ID: {revision}
Revises: {parent}
"""
import sqlalchemy as sa  # noqa: F401
from alembic import op  # noqa: F401

revision = "{revision}"
down_revision = "{parent}"
branch_labels = None
depends_on = None


def upgrade() -> None:
    pass   # op.add_column("nodes", sa.Column("x", sa.Integer(), nullable=True)) ...
'''


def main(argv: list[str]) -> int:
    if len(argv) != 1 or not argv[0].strip():
        print(__doc__, file=sys.stderr)
        return 2
    message = argv[0].strip()
    parent = head()
    revision = f"{int(parent) + 1:04d}"
    slug = re.sub(r"[^a-z0-9]+", "_", message.lower()).strip("_")[:40]
    path = MIGRATIONS / "versions" / f"{revision}_{slug}.py"
    path.write_text(TEMPLATE.format(message=message, revision=revision, parent=parent))
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
