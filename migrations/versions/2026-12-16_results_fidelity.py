"""results fidelity: campaign.results_fidelity (``physical`` or ``any``)

A campaign says which trials its results use (robots' bests, the morphology model, the reports):
``physical`` trials only, or ``any`` (docs/runbook.md, "A mixed-fidelity campaign"). A trial's fidelity
is derived from its stored provenance kind (``sim``: simulated, ``real``: physical), so no trial column is
added.

The backfill keeps every existing campaign's meaning: before this revision every trial counted. A
campaign that admits ``sim`` (every campaign made before evaluator policies, whose backfill admitted
every kind, and any simulated or mixed one since) gets ``any``, so its bests, its planning and whether
its robots can be completed stay as they were; one that admits only physical kinds gets ``physical``,
what a new campaign of those evaluators gets, and the same results (it holds no simulated trial).

Revision ID: 0007_results_fidelity
Revises: 0006_fabrication_settings
Create Date: 2026-12-16 23:30:00.000000
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0007_results_fidelity"
down_revision: str | None = "0006_fabrication_settings"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    """Apply this revision."""
    with op.batch_alter_table("campaign", schema=None) as batch_op:
        batch_op.add_column(
            sa.Column("results_fidelity", sa.String(length=16), nullable=False, server_default="any")
        )
        batch_op.create_check_constraint(
            batch_op.f("ck_campaign_results_fidelity"), "results_fidelity IN ('physical', 'any')"
        )
    campaign = sa.table(
        "campaign",
        sa.column("id", sa.Integer()),
        sa.column("evaluators", sa.JSON()),
        sa.column("results_fidelity", sa.String()),
    )
    bind = op.get_bind()
    for row in bind.execute(sa.select(campaign.c.id, campaign.c.evaluators)).all():
        if "sim" not in list(row.evaluators or []):
            bind.execute(campaign.update().where(campaign.c.id == row.id).values(results_fidelity="physical"))
    # The model gives new rows their value; the server default was only the backfill.
    with op.batch_alter_table("campaign", schema=None) as batch_op:
        batch_op.alter_column("results_fidelity", server_default=None)


def downgrade() -> None:
    """Revert this revision."""
    with op.batch_alter_table("campaign", schema=None) as batch_op:
        batch_op.drop_constraint(batch_op.f("ck_campaign_results_fidelity"), type_="check")
        batch_op.drop_column("results_fidelity")
