"""claim request id: claim.request_id (nullable) and UNIQUE (token_id, request_id)

A worker that lost the answer to ``POST /claims`` repeats the request with the same id and gets the
same grant instead of a second claim (docs/reliability.md §1).

Revision ID: 0004_claim_request_id
Revises: 0003_token_expiry
Create Date: 2026-12-16 13:00:00.000000
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0004_claim_request_id"
down_revision: str | None = "0003_token_expiry"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    """Apply this revision."""
    with op.batch_alter_table("claim", schema=None) as batch_op:
        batch_op.add_column(sa.Column("request_id", sa.Uuid(), nullable=True))
        batch_op.create_unique_constraint(
            batch_op.f("uq_claim_token_id_request_id"), ["token_id", "request_id"]
        )


def downgrade() -> None:
    """Revert this revision."""
    with op.batch_alter_table("claim", schema=None) as batch_op:
        batch_op.drop_constraint(batch_op.f("uq_claim_token_id_request_id"), type_="unique")
        batch_op.drop_column("request_id")
