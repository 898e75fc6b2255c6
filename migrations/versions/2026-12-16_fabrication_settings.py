"""fabrication settings and purchase orders: campaign nominal sizes and precision, wafer.po

Columns campaign.nominal_dimensions_mm (JSON), campaign.fabrication_precision_mm (> 0) and wafer.po.

The order sheet prints absolute dimensions, ratio x nominal size, rounded to the campaign's fabrication
precision, and the wafer's purchase order (``service/order_sheet.py``). The backfill gives an existing
campaign what a new one gets by default: the paper robot's 3.7 mm leg (docs/algorithm.md §7) for each
of the paper's leg-scale parameters its morphology space has as a ratio, none for any other, a precision
of 0.01 mm; and an existing wafer no purchase order (its notes keep whatever staff wrote).

Revision ID: 0006_fabrication_settings
Revises: 0005_evaluator_policy
Create Date: 2026-12-16 20:00:00.000000
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0006_fabrication_settings"
down_revision: str | None = "0005_evaluator_policy"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

#: The paper's leg-scale parameters and the microrobot's nominal leg, mm (frozen here: a migration does
#: not follow later changes of ``service.schemas``).
_PAPER_LEGS = ("leg_scale_front", "leg_scale_mid", "leg_scale_rear")
_PAPER_LEG_MM = 3.7
_SCALE_UNITS = ("ratio", "")


def _nominal(space: list[dict]) -> dict[str, float]:
    return {
        p["name"]: _PAPER_LEG_MM
        for p in space
        if p.get("name") in _PAPER_LEGS and p.get("unit", "") in _SCALE_UNITS
    }


def upgrade() -> None:
    """Apply this revision."""
    with op.batch_alter_table("campaign", schema=None) as batch_op:
        batch_op.add_column(
            sa.Column("nominal_dimensions_mm", sa.JSON(), nullable=False, server_default=sa.text("'{}'"))
        )
        batch_op.add_column(
            sa.Column("fabrication_precision_mm", sa.Float(), nullable=False, server_default=sa.text("0.01"))
        )
        batch_op.create_check_constraint(
            batch_op.f("ck_campaign_fabrication_precision_mm"), "fabrication_precision_mm > 0"
        )
    with op.batch_alter_table("wafer", schema=None) as batch_op:
        batch_op.add_column(sa.Column("po", sa.String(length=64), nullable=False, server_default=""))
    campaign = sa.table(
        "campaign",
        sa.column("id", sa.Integer()),
        sa.column("morphology_space", sa.JSON()),
        sa.column("nominal_dimensions_mm", sa.JSON()),
    )
    bind = op.get_bind()
    for row in bind.execute(sa.select(campaign.c.id, campaign.c.morphology_space)).all():
        nominal = _nominal(list(row.morphology_space or []))
        if nominal:
            bind.execute(
                campaign.update().where(campaign.c.id == row.id).values(nominal_dimensions_mm=nominal)
            )
    # The model gives new rows their values; the server defaults were only the backfill.
    with op.batch_alter_table("campaign", schema=None) as batch_op:
        batch_op.alter_column("nominal_dimensions_mm", server_default=None)
        batch_op.alter_column("fabrication_precision_mm", server_default=None)
    with op.batch_alter_table("wafer", schema=None) as batch_op:
        batch_op.alter_column("po", server_default=None)


def downgrade() -> None:
    """Revert this revision."""
    with op.batch_alter_table("wafer", schema=None) as batch_op:
        batch_op.drop_column("po")
    with op.batch_alter_table("campaign", schema=None) as batch_op:
        batch_op.drop_constraint(batch_op.f("ck_campaign_fabrication_precision_mm"), type_="check")
        batch_op.drop_column("fabrication_precision_mm")
        batch_op.drop_column("nominal_dimensions_mm")
