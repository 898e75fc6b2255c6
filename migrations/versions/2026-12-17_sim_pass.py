"""sim pass: campaign.sim_trials_per_robot and claim.sim_pass

A mixed-fidelity campaign may give each robot a bounded sim pass before the stand (issue 15;
docs/runbook.md, "A mixed-fidelity campaign"): ``campaign.sim_trials_per_robot`` simulated trials per
robot, which sim workers run while the stand tests other robots, and then ``trials_per_robot`` counts
physical trials only. A claim granted for a robot's sim pass is marked ``claim.sim_pass``: completing
it gives the robot back for its physical pass instead of finishing it.

The backfill keeps every existing campaign as it was: no sim pass (0), one budget that every trial
counts toward, and no claim was a sim pass.

Revision ID: 0008_sim_pass
Revises: 0007_results_fidelity
Create Date: 2026-12-17 02:00:00.000000
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0008_sim_pass"
down_revision: str | None = "0007_results_fidelity"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    """Apply this revision."""
    with op.batch_alter_table("campaign", schema=None) as batch_op:
        batch_op.add_column(
            sa.Column("sim_trials_per_robot", sa.Integer(), nullable=False, server_default="0")
        )
        batch_op.create_check_constraint(
            batch_op.f("ck_campaign_sim_trials_per_robot"), "sim_trials_per_robot >= 0"
        )
    with op.batch_alter_table("claim", schema=None) as batch_op:
        batch_op.add_column(sa.Column("sim_pass", sa.Boolean(), nullable=False, server_default=sa.false()))
    # The model gives new rows their value; the server defaults were only the backfill.
    with op.batch_alter_table("campaign", schema=None) as batch_op:
        batch_op.alter_column("sim_trials_per_robot", server_default=None)
    with op.batch_alter_table("claim", schema=None) as batch_op:
        batch_op.alter_column("sim_pass", server_default=None)


def downgrade() -> None:
    """Revert this revision."""
    with op.batch_alter_table("claim", schema=None) as batch_op:
        batch_op.drop_column("sim_pass")
    with op.batch_alter_table("campaign", schema=None) as batch_op:
        batch_op.drop_constraint(batch_op.f("ck_campaign_sim_trials_per_robot"), type_="check")
        batch_op.drop_column("sim_trials_per_robot")
