"""evaluator policy and failure budget: campaign.evaluators, campaign.max_failures, robot.failures

A campaign says which evaluator kinds (``sim``, ``manual``, ``command``) may produce its trials, and how
many evaluation failures a robot may have before it needs attention (docs/runbook.md, "A physical
campaign"). Before this revision any worker took any robot; the backfill keeps that meaning: an old
campaign admits every kind, has a budget of 3 failures, and its robots have 0 so far.

Revision ID: 0005_evaluator_policy
Revises: 0004_claim_request_id
Create Date: 2026-12-16 16:30:00.000000
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0005_evaluator_policy"
down_revision: str | None = "0004_claim_request_id"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

#: What a campaign made before this revision admitted: any worker took any robot.
_EVERY_KIND = '["sim", "manual", "command"]'


def upgrade() -> None:
    """Apply this revision."""
    with op.batch_alter_table("campaign", schema=None) as batch_op:
        batch_op.add_column(
            sa.Column("evaluators", sa.JSON(), nullable=False, server_default=sa.text(f"'{_EVERY_KIND}'"))
        )
        batch_op.add_column(
            sa.Column("max_failures", sa.Integer(), nullable=False, server_default=sa.text("3"))
        )
        batch_op.create_check_constraint(batch_op.f("ck_campaign_max_failures"), "max_failures >= 1")
    with op.batch_alter_table("robot", schema=None) as batch_op:
        batch_op.add_column(sa.Column("failures", sa.Integer(), nullable=False, server_default=sa.text("0")))
        batch_op.create_check_constraint(batch_op.f("ck_robot_failures"), "failures >= 0")
    # The model gives new rows their values; the server defaults were only the backfill.
    with op.batch_alter_table("campaign", schema=None) as batch_op:
        batch_op.alter_column("evaluators", server_default=None)
        batch_op.alter_column("max_failures", server_default=None)
    with op.batch_alter_table("robot", schema=None) as batch_op:
        batch_op.alter_column("failures", server_default=None)


def downgrade() -> None:
    """Revert this revision."""
    with op.batch_alter_table("robot", schema=None) as batch_op:
        batch_op.drop_constraint(batch_op.f("ck_robot_failures"), type_="check")
        batch_op.drop_column("failures")
    with op.batch_alter_table("campaign", schema=None) as batch_op:
        batch_op.drop_constraint(batch_op.f("ck_campaign_max_failures"), type_="check")
        batch_op.drop_column("max_failures")
        batch_op.drop_column("evaluators")
