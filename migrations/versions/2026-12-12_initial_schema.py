"""initial schema

Revision ID: 0001
Revises: (none)
Create Date: 2026-12-12 07:36:34.653503
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0001"
down_revision: str | None = None
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    """Apply this revision."""

    op.create_table(
        "api_token",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("role", sa.String(length=16), nullable=False),
        sa.Column("token_hash", sa.String(length=64), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("revoked_at", sa.DateTime(timezone=True), nullable=True),
        sa.CheckConstraint("role IN ('admin', 'staff', 'worker')", name=op.f("ck_api_token_role")),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_api_token")),
        sa.UniqueConstraint("token_hash", name=op.f("uq_api_token_token_hash")),
    )
    op.create_table(
        "campaign",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("strategy", sa.String(length=32), nullable=False),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("morphology_space", sa.JSON(), nullable=False),
        sa.Column("controller_space", sa.JSON(), nullable=False),
        sa.Column("ucb", sa.JSON(), nullable=False),
        sa.Column("wafer_capacity", sa.Integer(), nullable=False),
        sa.Column("wafer_budget", sa.Integer(), nullable=False),
        sa.Column("trials_per_robot", sa.Integer(), nullable=False),
        sa.Column("n_init_controllers", sa.Integer(), nullable=False),
        sa.Column("init_design", sa.String(length=16), nullable=False),
        sa.Column("seed", sa.BigInteger(), nullable=False),
        sa.Column("auto_fabricate", sa.Boolean(), nullable=False),
        sa.Column("lease_s", sa.Float(), nullable=False),
        sa.Column("max_attempts", sa.Integer(), nullable=False),
        sa.Column("notes", sa.Text(), nullable=False),
        sa.Column("code_version", sa.String(length=64), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("completed_at", sa.DateTime(timezone=True), nullable=True),
        sa.CheckConstraint("init_design IN ('sobol', 'random')", name=op.f("ck_campaign_init_design")),
        sa.CheckConstraint("status IN ('active', 'complete', 'cancelled')", name=op.f("ck_campaign_status")),
        sa.CheckConstraint(
            "strategy IN ('hpc-bbo-contextual', 'hpc-bbo', 'random')", name=op.f("ck_campaign_strategy")
        ),
        sa.CheckConstraint("lease_s > 0", name=op.f("ck_campaign_lease_s")),
        sa.CheckConstraint("max_attempts >= 1", name=op.f("ck_campaign_max_attempts")),
        sa.CheckConstraint("wafer_budget >= 1", name=op.f("ck_campaign_wafer_budget")),
        sa.CheckConstraint("wafer_capacity >= 1", name=op.f("ck_campaign_wafer_capacity")),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_campaign")),
    )
    op.create_table(
        "wafer",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("campaign_id", sa.Integer(), nullable=False),
        sa.Column("index", sa.Integer(), nullable=False),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("notes", sa.Text(), nullable=False),
        sa.Column("proposed_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("ordered_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("fabricated_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("completed_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("cancelled_at", sa.DateTime(timezone=True), nullable=True),
        sa.CheckConstraint(
            "status IN ('proposed', 'ordered', 'fabricated', 'testing', 'complete', 'cancelled')",
            name=op.f("ck_wafer_status"),
        ),
        sa.CheckConstraint('"index" >= 0', name=op.f("ck_wafer_index")),
        sa.ForeignKeyConstraint(
            ["campaign_id"], ["campaign.id"], name=op.f("fk_wafer_campaign_id_campaign"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_wafer")),
        sa.UniqueConstraint("campaign_id", "index", name=op.f("uq_wafer_campaign_id_index")),
    )
    with op.batch_alter_table("wafer", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_wafer_campaign_id"), ["campaign_id"], unique=False)

    op.create_table(
        "worker",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("token_id", sa.Integer(), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("last_seen_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["token_id"], ["api_token.id"], name=op.f("fk_worker_token_id_api_token"), ondelete="SET NULL"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_worker")),
        sa.UniqueConstraint("name", name=op.f("uq_worker_name")),
    )
    op.create_table(
        "robot",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("wafer_id", sa.Integer(), nullable=False),
        sa.Column("campaign_id", sa.Integer(), nullable=False),
        sa.Column("slot", sa.Integer(), nullable=False),
        sa.Column("morphology", sa.JSON(), nullable=False),
        sa.Column("status", sa.String(length=24), nullable=False),
        sa.Column("attempts", sa.Integer(), nullable=False),
        sa.Column("epoch", sa.Integer(), nullable=False),
        sa.Column("best_reward", sa.Float(), nullable=True),
        sa.Column("best_reward_any", sa.Float(), nullable=True),
        sa.Column("best_trial_id", sa.Uuid(), nullable=True),
        sa.Column("n_trials", sa.Integer(), nullable=False),
        sa.Column("claimed_by", sa.String(length=200), nullable=True),
        sa.Column("ready_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("done_at", sa.DateTime(timezone=True), nullable=True),
        sa.CheckConstraint(
            "status IN ('awaiting_fabrication', 'ready', 'claimed', 'done', 'defective', 'failed', 'needs_attention')",
            name=op.f("ck_robot_status"),
        ),
        sa.CheckConstraint("attempts >= 0", name=op.f("ck_robot_attempts")),
        sa.CheckConstraint(
            "best_reward IS NULL OR best_reward BETWEEN -1e+308 AND 1e+308", name=op.f("ck_robot_best")
        ),
        sa.CheckConstraint("epoch >= 0", name=op.f("ck_robot_epoch")),
        sa.CheckConstraint("slot >= 0", name=op.f("ck_robot_slot")),
        sa.ForeignKeyConstraint(
            ["campaign_id"], ["campaign.id"], name=op.f("fk_robot_campaign_id_campaign"), ondelete="CASCADE"
        ),
        sa.ForeignKeyConstraint(
            ["wafer_id"], ["wafer.id"], name=op.f("fk_robot_wafer_id_wafer"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_robot")),
        sa.UniqueConstraint("wafer_id", "slot", name=op.f("uq_robot_wafer_id_slot")),
    )
    with op.batch_alter_table("robot", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_robot_campaign_id"), ["campaign_id"], unique=False)
        batch_op.create_index("ix_robot_status_id", ["status", "id"], unique=False)
        batch_op.create_index(batch_op.f("ix_robot_wafer_id"), ["wafer_id"], unique=False)

    op.create_table(
        "claim",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("robot_id", sa.Integer(), nullable=False),
        sa.Column("campaign_id", sa.Integer(), nullable=False),
        sa.Column("worker", sa.String(length=200), nullable=False),
        sa.Column("token_id", sa.Integer(), nullable=True),
        sa.Column("epoch", sa.Integer(), nullable=False),
        sa.Column("attempt", sa.Integer(), nullable=False),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("claimed_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("lease_expires_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("heartbeat_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("ended_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("end_reason", sa.Text(), nullable=False),
        sa.CheckConstraint(
            "status IN ('active', 'completed', 'released', 'expired')", name=op.f("ck_claim_status")
        ),
        sa.CheckConstraint("attempt >= 1", name=op.f("ck_claim_attempt")),
        sa.CheckConstraint("epoch >= 1", name=op.f("ck_claim_epoch")),
        sa.ForeignKeyConstraint(
            ["campaign_id"], ["campaign.id"], name=op.f("fk_claim_campaign_id_campaign"), ondelete="CASCADE"
        ),
        sa.ForeignKeyConstraint(
            ["robot_id"], ["robot.id"], name=op.f("fk_claim_robot_id_robot"), ondelete="CASCADE"
        ),
        sa.ForeignKeyConstraint(
            ["token_id"], ["api_token.id"], name=op.f("fk_claim_token_id_api_token"), ondelete="SET NULL"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_claim")),
        sa.UniqueConstraint("robot_id", "epoch", name=op.f("uq_claim_robot_id_epoch")),
    )
    with op.batch_alter_table("claim", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_claim_campaign_id"), ["campaign_id"], unique=False)
        batch_op.create_index(
            "ix_claim_status_lease_expires_at", ["status", "lease_expires_at"], unique=False
        )
        batch_op.create_index(
            "uq_claim_robot_id_active",
            ["robot_id"],
            unique=True,
            sqlite_where=sa.text("status = 'active'"),
            postgresql_where=sa.text("status = 'active'"),
        )

    op.create_table(
        "event",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("campaign_id", sa.Integer(), nullable=False),
        sa.Column("at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("kind", sa.String(length=48), nullable=False),
        sa.Column("wafer_id", sa.Integer(), nullable=True),
        sa.Column("robot_id", sa.Integer(), nullable=True),
        sa.Column("actor", sa.String(length=200), nullable=False),
        sa.Column("data", sa.JSON(), nullable=False),
        sa.ForeignKeyConstraint(
            ["campaign_id"], ["campaign.id"], name=op.f("fk_event_campaign_id_campaign"), ondelete="CASCADE"
        ),
        sa.ForeignKeyConstraint(
            ["robot_id"], ["robot.id"], name=op.f("fk_event_robot_id_robot"), ondelete="SET NULL"
        ),
        sa.ForeignKeyConstraint(
            ["wafer_id"], ["wafer.id"], name=op.f("fk_event_wafer_id_wafer"), ondelete="SET NULL"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_event")),
    )
    with op.batch_alter_table("event", schema=None) as batch_op:
        batch_op.create_index("ix_event_campaign_id_id", ["campaign_id", "id"], unique=False)

    op.create_table(
        "controller_trial",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("trial_id", sa.Uuid(), nullable=False),
        sa.Column("robot_id", sa.Integer(), nullable=False),
        sa.Column("campaign_id", sa.Integer(), nullable=False),
        sa.Column("claim_id", sa.Integer(), nullable=True),
        sa.Column("index", sa.Integer(), nullable=False),
        sa.Column("controller", sa.JSON(), nullable=False),
        sa.Column("reward", sa.Float(), nullable=False),
        sa.Column("phase", sa.String(length=8), nullable=False),
        sa.Column("provenance_kind", sa.String(length=8), nullable=False),
        sa.Column("provenance", sa.JSON(), nullable=False),
        sa.Column("metrics", sa.JSON(), nullable=False),
        sa.Column("wall_s", sa.Float(), nullable=False),
        sa.Column("worker", sa.String(length=200), nullable=True),
        sa.Column("notes", sa.Text(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.CheckConstraint("phase IN ('init', 'bo')", name=op.f("ck_controller_trial_phase")),
        sa.CheckConstraint(
            "provenance_kind IN ('sim', 'real')", name=op.f("ck_controller_trial_provenance_kind")
        ),
        sa.CheckConstraint('"index" >= 0', name=op.f("ck_controller_trial_index")),
        sa.CheckConstraint(
            "reward BETWEEN -1e+308 AND 1e+308", name=op.f("ck_controller_trial_reward_finite")
        ),
        sa.ForeignKeyConstraint(
            ["campaign_id"],
            ["campaign.id"],
            name=op.f("fk_controller_trial_campaign_id_campaign"),
            ondelete="CASCADE",
        ),
        sa.ForeignKeyConstraint(
            ["claim_id"], ["claim.id"], name=op.f("fk_controller_trial_claim_id_claim"), ondelete="SET NULL"
        ),
        sa.ForeignKeyConstraint(
            ["robot_id"], ["robot.id"], name=op.f("fk_controller_trial_robot_id_robot"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_controller_trial")),
        sa.UniqueConstraint("robot_id", "index", name=op.f("uq_controller_trial_robot_id_index")),
        sa.UniqueConstraint("trial_id", name=op.f("uq_controller_trial_trial_id")),
    )
    with op.batch_alter_table("controller_trial", schema=None) as batch_op:
        batch_op.create_index("ix_controller_trial_campaign_id_id", ["campaign_id", "id"], unique=False)


def downgrade() -> None:
    """Revert this revision."""

    with op.batch_alter_table("controller_trial", schema=None) as batch_op:
        batch_op.drop_index("ix_controller_trial_campaign_id_id")

    op.drop_table("controller_trial")
    with op.batch_alter_table("event", schema=None) as batch_op:
        batch_op.drop_index("ix_event_campaign_id_id")

    op.drop_table("event")
    with op.batch_alter_table("claim", schema=None) as batch_op:
        batch_op.drop_index(
            "uq_claim_robot_id_active",
            sqlite_where=sa.text("status = 'active'"),
            postgresql_where=sa.text("status = 'active'"),
        )
        batch_op.drop_index("ix_claim_status_lease_expires_at")
        batch_op.drop_index(batch_op.f("ix_claim_campaign_id"))

    op.drop_table("claim")
    with op.batch_alter_table("robot", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_robot_wafer_id"))
        batch_op.drop_index("ix_robot_status_id")
        batch_op.drop_index(batch_op.f("ix_robot_campaign_id"))

    op.drop_table("robot")
    op.drop_table("worker")
    with op.batch_alter_table("wafer", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_wafer_campaign_id"))

    op.drop_table("wafer")
    op.drop_table("campaign")
    op.drop_table("api_token")
