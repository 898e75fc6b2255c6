"""ORM models (SQLAlchemy 2, typed): Campaign → Wafer → Robot → ControllerTrial, plus Claim, Worker,
ApiToken and the append-only Event log.

The constraints carry the guarantees (docs/reliability.md §3): one wafer per (campaign, index),
one robot per (wafer, slot), at most one active claim per robot (partial unique index), one trial per
client ``trial_id`` and per (robot, index), finite rewards, and CHECKs on every status.

Each lifecycle arrow is one small method that checks the current state and raises
:class:`~service.errors.InvalidTransition` otherwise, so no other code assigns ``status``.
"""

from __future__ import annotations

import uuid
from datetime import UTC, datetime
from enum import Enum
from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    CheckConstraint,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    MetaData,
    String,
    Text,
    TypeDecorator,
    UniqueConstraint,
    Uuid,
    text,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

from service.errors import InvalidTransition
from service.schemas import CampaignStatus, ClaimStatus, RobotStatus, Role, Strategy, TrialPhase, WaferStatus

NAMING_CONVENTION = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}

#: Largest magnitude a stored reward may have: the CHECK that keeps ±inf out (NaN fails every comparison
#: on PostgreSQL and is stored as NULL by SQLite, which NOT NULL rejects). It is only a backstop: every
#: request is held to the accepted range ``service.schemas.REWARD_BOUND``, far inside it.
REWARD_MAX = 1.0e308

#: Robot states from which no arrow leads on (the wafer completes when all its robots are here).
TERMINAL_ROBOT_STATES = frozenset(
    {RobotStatus.DONE, RobotStatus.DEFECTIVE, RobotStatus.FAILED, RobotStatus.NEEDS_ATTENTION}
)


class UtcDateTime(TypeDecorator[datetime]):
    """A timezone-aware UTC datetime on both backends (SQLite stores naive UTC text)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Any) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("naive datetimes are not stored; use an aware UTC datetime")
        value = value.astimezone(UTC)
        return value.replace(tzinfo=None) if dialect.name == "sqlite" else value

    def process_result_value(self, value: datetime | None, dialect: Any) -> datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


def _enum_check(column: str, enum: type[Enum]) -> str:
    values = ", ".join(f"'{m.value}'" for m in enum)
    return f"{column} IN ({values})"


class Base(DeclarativeBase):
    """Declarative base with an explicit constraint naming convention."""

    metadata = MetaData(naming_convention=NAMING_CONVENTION)


def _transition(entity: str, current: str, target: str, allowed: set[str]) -> None:
    if current not in allowed:
        raise InvalidTransition(
            f"{entity} is {current}; it cannot become {target} (allowed from: {', '.join(sorted(allowed))})",
            detail={"status": current, "target": target},
        )


class Campaign(Base):
    """One co-design run: spaces, strategy, wafer capacity K, wafer budget, controller budget, seed."""

    __tablename__ = "campaign"
    __table_args__ = (
        CheckConstraint(_enum_check("status", CampaignStatus), name="status"),
        CheckConstraint(_enum_check("strategy", Strategy), name="strategy"),
        CheckConstraint("init_design IN ('sobol', 'random')", name="init_design"),
        CheckConstraint("wafer_capacity >= 1", name="wafer_capacity"),
        CheckConstraint("wafer_budget >= 1", name="wafer_budget"),
        CheckConstraint("max_attempts >= 1", name="max_attempts"),
        CheckConstraint("max_failures >= 1", name="max_failures"),
        CheckConstraint("lease_s > 0", name="lease_s"),
        CheckConstraint("fabrication_precision_mm > 0", name="fabrication_precision_mm"),
        CheckConstraint("results_fidelity IN ('physical', 'any')", name="results_fidelity"),
        CheckConstraint("sim_trials_per_robot >= 0", name="sim_trials_per_robot"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(200))
    strategy: Mapped[str] = mapped_column(String(32))
    status: Mapped[str] = mapped_column(String(16), default=CampaignStatus.ACTIVE.value)
    morphology_space: Mapped[list[Any]] = mapped_column(JSON)
    controller_space: Mapped[list[Any]] = mapped_column(JSON)
    ucb: Mapped[dict[str, Any]] = mapped_column(JSON)
    wafer_capacity: Mapped[int] = mapped_column(Integer)
    wafer_budget: Mapped[int] = mapped_column(Integer)
    trials_per_robot: Mapped[int] = mapped_column(Integer)
    n_init_controllers: Mapped[int] = mapped_column(Integer)
    init_design: Mapped[str] = mapped_column(String(16))
    seed: Mapped[int] = mapped_column(BigInteger)
    auto_fabricate: Mapped[bool] = mapped_column(Boolean)
    lease_s: Mapped[float] = mapped_column(Float)
    max_attempts: Mapped[int] = mapped_column(Integer)
    #: Evaluator kinds whose trials it admits (``schemas.EvaluatorKind``), in ``EVALUATOR_KINDS`` order.
    evaluators: Mapped[list[str]] = mapped_column(JSON)
    #: Evaluation failures a robot may have before it becomes ``needs_attention``.
    max_failures: Mapped[int] = mapped_column(Integer, default=3)
    #: mm per unit ratio of each morphology parameter that has a nominal size (``service.order_sheet``).
    nominal_dimensions_mm: Mapped[dict[str, float]] = mapped_column(JSON, default=dict)
    #: What the fab resolves, mm; the order sheet rounds absolute dimensions to it.
    fabrication_precision_mm: Mapped[float] = mapped_column(Float, default=0.01)
    #: Which trials its results use (``schemas.ResultsFidelity``): ``physical`` only, or ``any``.
    results_fidelity: Mapped[str] = mapped_column(String(16), default="any")
    #: Simulated trials per robot of its sim pass before the stand (0: none; ``schemas.trial_budget``).
    sim_trials_per_robot: Mapped[int] = mapped_column(Integer, default=0)
    notes: Mapped[str] = mapped_column(Text, default="")
    code_version: Mapped[str] = mapped_column(String(64), default="")
    created_at: Mapped[datetime] = mapped_column(UtcDateTime)
    completed_at: Mapped[datetime | None] = mapped_column(UtcDateTime, nullable=True)

    wafers: Mapped[list[Wafer]] = relationship(back_populates="campaign", order_by="Wafer.index")

    def complete(self, now: datetime) -> None:
        """active → complete (the wafer budget is spent)."""
        _transition(f"campaign {self.id}", self.status, CampaignStatus.COMPLETE, {CampaignStatus.ACTIVE})
        self.status = CampaignStatus.COMPLETE.value
        self.completed_at = now

    def cancel(self, now: datetime) -> None:
        """active → cancelled (staff stop the campaign)."""
        _transition(f"campaign {self.id}", self.status, CampaignStatus.CANCELLED, {CampaignStatus.ACTIVE})
        self.status = CampaignStatus.CANCELLED.value
        self.completed_at = now


class Wafer(Base):
    """One fabrication cycle: K robots ordered together (one batch-BO step)."""

    __tablename__ = "wafer"
    __table_args__ = (
        UniqueConstraint("campaign_id", "index"),
        CheckConstraint(_enum_check("status", WaferStatus), name="status"),
        CheckConstraint('"index" >= 0', name="index"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    campaign_id: Mapped[int] = mapped_column(ForeignKey("campaign.id", ondelete="CASCADE"), index=True)
    index: Mapped[int] = mapped_column(Integer)
    status: Mapped[str] = mapped_column(String(16), default=WaferStatus.PROPOSED.value)
    notes: Mapped[str] = mapped_column(Text, default="")
    #: The purchase-order reference given when it was ordered ("" if none).
    po: Mapped[str] = mapped_column(String(64), default="")
    proposed_at: Mapped[datetime] = mapped_column(UtcDateTime)
    ordered_at: Mapped[datetime | None] = mapped_column(UtcDateTime, nullable=True)
    fabricated_at: Mapped[datetime | None] = mapped_column(UtcDateTime, nullable=True)
    completed_at: Mapped[datetime | None] = mapped_column(UtcDateTime, nullable=True)
    cancelled_at: Mapped[datetime | None] = mapped_column(UtcDateTime, nullable=True)

    campaign: Mapped[Campaign] = relationship(back_populates="wafers")
    robots: Mapped[list[Robot]] = relationship(back_populates="wafer", order_by="Robot.slot")

    def order(self, now: datetime, notes: str = "", po: str = "") -> None:
        """proposed → ordered (staff placed the order, under purchase order ``po``)."""
        _transition(f"wafer {self.id}", self.status, WaferStatus.ORDERED, {WaferStatus.PROPOSED})
        self.status = WaferStatus.ORDERED.value
        self.ordered_at = now
        self.po = po
        if notes:
            self.notes = _join_notes(self.notes, notes)

    def fabricate(self, now: datetime, notes: str = "") -> None:
        """ordered → fabricated (the wafer arrived)."""
        _transition(f"wafer {self.id}", self.status, WaferStatus.FABRICATED, {WaferStatus.ORDERED})
        self.status = WaferStatus.FABRICATED.value
        self.fabricated_at = now
        if notes:
            self.notes = _join_notes(self.notes, notes)

    def reopen(self, *, tested: bool) -> None:
        """complete → testing (a robot of it was claimed) or → fabricated (none was), for a staff
        correction: its fabrication record amended, or a robot returned to service."""
        target = WaferStatus.TESTING if tested else WaferStatus.FABRICATED
        _transition(f"wafer {self.id}", self.status, target, {WaferStatus.COMPLETE})
        self.status = target.value
        self.completed_at = None

    def start_testing(self) -> None:
        """fabricated → testing (its first robot was claimed)."""
        _transition(f"wafer {self.id}", self.status, WaferStatus.TESTING, {WaferStatus.FABRICATED})
        self.status = WaferStatus.TESTING.value

    def complete(self, now: datetime) -> None:
        """fabricated | testing → complete (every robot is terminal)."""
        _transition(
            f"wafer {self.id}",
            self.status,
            WaferStatus.COMPLETE,
            {WaferStatus.FABRICATED, WaferStatus.TESTING},
        )
        self.status = WaferStatus.COMPLETE.value
        self.completed_at = now

    def cancel(self, now: datetime, reason: str = "") -> None:
        """proposed | ordered | fabricated | testing → cancelled."""
        _transition(
            f"wafer {self.id}",
            self.status,
            WaferStatus.CANCELLED,
            {WaferStatus.PROPOSED, WaferStatus.ORDERED, WaferStatus.FABRICATED, WaferStatus.TESTING},
        )
        self.status = WaferStatus.CANCELLED.value
        self.cancelled_at = now
        if reason:
            self.notes = _join_notes(self.notes, f"cancelled: {reason}")


def _join_notes(old: str, new: str) -> str:
    return f"{old}\n{new}" if old else new


class Robot(Base):
    """One morphology in one wafer slot."""

    __tablename__ = "robot"
    __table_args__ = (
        UniqueConstraint("wafer_id", "slot"),
        CheckConstraint(_enum_check("status", RobotStatus), name="status"),
        CheckConstraint("slot >= 0", name="slot"),
        CheckConstraint("attempts >= 0", name="attempts"),
        CheckConstraint("failures >= 0", name="failures"),
        CheckConstraint("epoch >= 0", name="epoch"),
        CheckConstraint(
            f"best_reward IS NULL OR best_reward BETWEEN {-REWARD_MAX} AND {REWARD_MAX}", name="best"
        ),
        Index("ix_robot_status_id", "status", "id"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    wafer_id: Mapped[int] = mapped_column(ForeignKey("wafer.id", ondelete="CASCADE"), index=True)
    campaign_id: Mapped[int] = mapped_column(ForeignKey("campaign.id", ondelete="CASCADE"), index=True)
    slot: Mapped[int] = mapped_column(Integer)
    #: Physical units, morphology-space order.
    morphology: Mapped[list[Any]] = mapped_column(JSON)
    status: Mapped[str] = mapped_column(String(24), default=RobotStatus.AWAITING_FABRICATION.value)
    #: Claims that count against ``max_attempts`` (a graceful release gives its attempt back).
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    #: Evaluations that failed (counted against the campaign's ``max_failures``).
    failures: Mapped[int] = mapped_column(Integer, default=0)
    #: Fencing epoch of the latest claim (never decreases).
    epoch: Mapped[int] = mapped_column(Integer, default=0)
    best_reward: Mapped[float | None] = mapped_column(Float, nullable=True)
    best_reward_any: Mapped[float | None] = mapped_column(Float, nullable=True)
    best_trial_id: Mapped[uuid.UUID | None] = mapped_column(Uuid, nullable=True)
    n_trials: Mapped[int] = mapped_column(Integer, default=0)
    claimed_by: Mapped[str | None] = mapped_column(String(200), nullable=True)
    ready_at: Mapped[datetime | None] = mapped_column(UtcDateTime, nullable=True)
    done_at: Mapped[datetime | None] = mapped_column(UtcDateTime, nullable=True)

    wafer: Mapped[Wafer] = relationship(back_populates="robots")

    def fabricate(self, now: datetime, *, defective: bool) -> None:
        """awaiting_fabrication → ready | defective."""
        target = RobotStatus.DEFECTIVE if defective else RobotStatus.READY
        _transition(f"robot {self.id}", self.status, target, {RobotStatus.AWAITING_FABRICATION})
        self.status = target.value
        if not defective:
            self.ready_at = now

    def amend_fabrication(self, now: datetime, *, defective: bool) -> None:
        """Correct the fabrication record of an untested robot: ready | claimed | needs_attention | failed →
        defective, or defective → ready (the caller ends an active claim first)."""
        if defective:
            if self.status == RobotStatus.DEFECTIVE:
                return
            _transition(
                f"robot {self.id}",
                self.status,
                RobotStatus.DEFECTIVE,
                {RobotStatus.READY, RobotStatus.CLAIMED, RobotStatus.NEEDS_ATTENTION, RobotStatus.FAILED},
            )
            self.status = RobotStatus.DEFECTIVE.value
            self.claimed_by = None
            return
        if self.status != RobotStatus.DEFECTIVE:
            return
        self.status = RobotStatus.READY.value
        self.attempts = 0
        self.failures = 0
        self.ready_at = now

    def claim(self, worker: str) -> int:
        """ready → claimed; returns the new fencing epoch and counts one attempt."""
        _transition(f"robot {self.id}", self.status, RobotStatus.CLAIMED, {RobotStatus.READY})
        self.status = RobotStatus.CLAIMED.value
        self.attempts += 1
        self.epoch += 1
        self.claimed_by = worker
        return self.epoch

    def release(self, now: datetime) -> None:
        """claimed → ready, giving the attempt back (a graceful hand-back is not a failure)."""
        _transition(f"robot {self.id}", self.status, RobotStatus.READY, {RobotStatus.CLAIMED})
        self.status = RobotStatus.READY.value
        self.attempts = max(0, self.attempts - 1)
        self.claimed_by = None
        self.ready_at = now

    def fail_evaluation(self, now: datetime, *, max_failures: int) -> RobotStatus:
        """claimed → ready (attempt given back, one failure counted), or → needs_attention at the
        ``max_failures``-th failure."""
        self.failures += 1
        if self.failures < max_failures:
            self.release(now)
            return RobotStatus.READY
        _transition(f"robot {self.id}", self.status, RobotStatus.NEEDS_ATTENTION, {RobotStatus.CLAIMED})
        self.status = RobotStatus.NEEDS_ATTENTION.value
        self.claimed_by = None
        return RobotStatus.NEEDS_ATTENTION

    def return_to_service(self, now: datetime) -> None:
        """needs_attention → ready, with a fresh count of attempts and failures (staff fixed the cause)."""
        _transition(f"robot {self.id}", self.status, RobotStatus.READY, {RobotStatus.NEEDS_ATTENTION})
        self.status = RobotStatus.READY.value
        self.attempts = 0
        self.failures = 0
        self.ready_at = now

    def requeue(self, now: datetime, *, max_attempts: int) -> RobotStatus:
        """claimed → ready, or → needs_attention once ``max_attempts`` claims have lapsed."""
        exhausted = self.attempts >= max_attempts
        target = RobotStatus.NEEDS_ATTENTION if exhausted else RobotStatus.READY
        _transition(f"robot {self.id}", self.status, target, {RobotStatus.CLAIMED})
        self.status = target.value
        self.claimed_by = None
        if not exhausted:
            self.ready_at = now
        return target

    def finish(self, now: datetime) -> None:
        """claimed → done (its best reward is final)."""
        _transition(f"robot {self.id}", self.status, RobotStatus.DONE, {RobotStatus.CLAIMED})
        self.status = RobotStatus.DONE.value
        self.claimed_by = None
        self.done_at = now

    def fail(self, now: datetime) -> None:
        """awaiting_fabrication | ready | claimed | needs_attention → failed (broken in testing, or its
        wafer was cancelled)."""
        _transition(
            f"robot {self.id}",
            self.status,
            RobotStatus.FAILED,
            {
                RobotStatus.AWAITING_FABRICATION,
                RobotStatus.READY,
                RobotStatus.CLAIMED,
                RobotStatus.NEEDS_ATTENTION,
            },
        )
        self.status = RobotStatus.FAILED.value
        self.claimed_by = None
        self.done_at = now

    @property
    def terminal(self) -> bool:
        """Whether no arrow leads on from the robot's state."""
        return self.status in TERMINAL_ROBOT_STATES


class ControllerTrial(Base):
    """One controller experiment on one robot (sim or real)."""

    __tablename__ = "controller_trial"
    __table_args__ = (
        UniqueConstraint("trial_id"),
        UniqueConstraint("robot_id", "index"),
        CheckConstraint(f"reward BETWEEN {-REWARD_MAX} AND {REWARD_MAX}", name="reward_finite"),
        CheckConstraint(_enum_check("phase", TrialPhase), name="phase"),
        CheckConstraint('"index" >= 0', name="index"),
        CheckConstraint("provenance_kind IN ('sim', 'real')", name="provenance_kind"),
        Index("ix_controller_trial_campaign_id_id", "campaign_id", "id"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    trial_id: Mapped[uuid.UUID] = mapped_column(Uuid)
    robot_id: Mapped[int] = mapped_column(ForeignKey("robot.id", ondelete="CASCADE"))
    campaign_id: Mapped[int] = mapped_column(ForeignKey("campaign.id", ondelete="CASCADE"))
    claim_id: Mapped[int | None] = mapped_column(ForeignKey("claim.id", ondelete="SET NULL"), nullable=True)
    index: Mapped[int] = mapped_column(Integer)
    #: Physical units, controller-space order.
    controller: Mapped[list[Any]] = mapped_column(JSON)
    reward: Mapped[float] = mapped_column(Float)
    phase: Mapped[str] = mapped_column(String(8))
    provenance_kind: Mapped[str] = mapped_column(String(8))
    provenance: Mapped[dict[str, Any]] = mapped_column(JSON)
    metrics: Mapped[dict[str, Any]] = mapped_column(JSON)
    wall_s: Mapped[float] = mapped_column(Float, default=0.0)
    worker: Mapped[str | None] = mapped_column(String(200), nullable=True)
    notes: Mapped[str] = mapped_column(Text, default="")
    created_at: Mapped[datetime] = mapped_column(UtcDateTime)

    robot: Mapped[Robot] = relationship()


class Claim(Base):
    """One lease of a robot by a worker, fenced by the robot's epoch."""

    __tablename__ = "claim"
    __table_args__ = (
        UniqueConstraint("robot_id", "epoch"),
        # A worker's retry of a claim whose answer it lost names the same request (docs/reliability.md).
        UniqueConstraint("token_id", "request_id"),
        CheckConstraint(_enum_check("status", ClaimStatus), name="status"),
        CheckConstraint("epoch >= 1", name="epoch"),
        CheckConstraint("attempt >= 1", name="attempt"),
        # At most one valid lease per robot at any instant (pgqueuer's pattern).
        Index(
            "uq_claim_robot_id_active",
            "robot_id",
            unique=True,
            sqlite_where=text("status = 'active'"),
            postgresql_where=text("status = 'active'"),
        ),
        Index("ix_claim_status_lease_expires_at", "status", "lease_expires_at"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    robot_id: Mapped[int] = mapped_column(ForeignKey("robot.id", ondelete="CASCADE"))
    campaign_id: Mapped[int] = mapped_column(ForeignKey("campaign.id", ondelete="CASCADE"), index=True)
    worker: Mapped[str] = mapped_column(String(200))
    token_id: Mapped[int | None] = mapped_column(
        ForeignKey("api_token.id", ondelete="SET NULL"), nullable=True
    )
    epoch: Mapped[int] = mapped_column(Integer)
    attempt: Mapped[int] = mapped_column(Integer)
    status: Mapped[str] = mapped_column(String(16), default=ClaimStatus.ACTIVE.value)
    claimed_at: Mapped[datetime] = mapped_column(UtcDateTime)
    lease_expires_at: Mapped[datetime] = mapped_column(UtcDateTime)
    heartbeat_at: Mapped[datetime | None] = mapped_column(UtcDateTime, nullable=True)
    ended_at: Mapped[datetime | None] = mapped_column(UtcDateTime, nullable=True)
    end_reason: Mapped[str] = mapped_column(Text, default="")
    #: The worker's id for the ``POST /claims`` that made this claim (``None``: it sent none).
    request_id: Mapped[uuid.UUID | None] = mapped_column(Uuid, nullable=True)
    #: Granted for the robot's sim pass: completing it gives the robot back for its physical pass
    #: (``claims.complete_claim``) instead of finishing it.
    sim_pass: Mapped[bool] = mapped_column(Boolean, default=False)

    robot: Mapped[Robot] = relationship()

    def _end(self, status: ClaimStatus, now: datetime, reason: str) -> None:
        _transition(f"claim {self.id}", self.status, status, {ClaimStatus.ACTIVE})
        self.status = status.value
        self.ended_at = now
        self.end_reason = reason

    def complete(self, now: datetime) -> None:
        """active → completed."""
        self._end(ClaimStatus.COMPLETED, now, "")

    def release(self, now: datetime, reason: str) -> None:
        """active → released."""
        self._end(ClaimStatus.RELEASED, now, reason)

    def expire(self, now: datetime) -> None:
        """active → expired (reaped)."""
        self._end(ClaimStatus.EXPIRED, now, "lease expired")


class Worker(Base):
    """A worker daemon seen by the server (one row per worker name)."""

    __tablename__ = "worker"
    __table_args__ = (UniqueConstraint("name"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(200))
    token_id: Mapped[int | None] = mapped_column(
        ForeignKey("api_token.id", ondelete="SET NULL"), nullable=True
    )
    created_at: Mapped[datetime] = mapped_column(UtcDateTime)
    last_seen_at: Mapped[datetime] = mapped_column(UtcDateTime)


class ApiToken(Base):
    """A bearer token; only its sha256 is stored."""

    __tablename__ = "api_token"
    __table_args__ = (
        UniqueConstraint("token_hash"),
        CheckConstraint(_enum_check("role", Role), name="role"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(200))
    role: Mapped[str] = mapped_column(String(16))
    #: Hex sha256 of the token.
    token_hash: Mapped[str] = mapped_column(String(64))
    created_at: Mapped[datetime] = mapped_column(UtcDateTime)
    revoked_at: Mapped[datetime | None] = mapped_column(UtcDateTime, nullable=True)
    #: When the token stops working (refused from this instant on); ``None``: never.
    expires_at: Mapped[datetime | None] = mapped_column(UtcDateTime, nullable=True)


class Event(Base):
    """Append-only audit log of a campaign (rows are only ever inserted)."""

    __tablename__ = "event"
    __table_args__ = (Index("ix_event_campaign_id_id", "campaign_id", "id"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    campaign_id: Mapped[int] = mapped_column(ForeignKey("campaign.id", ondelete="CASCADE"))
    at: Mapped[datetime] = mapped_column(UtcDateTime)
    kind: Mapped[str] = mapped_column(String(48))
    wafer_id: Mapped[int | None] = mapped_column(ForeignKey("wafer.id", ondelete="SET NULL"), nullable=True)
    robot_id: Mapped[int | None] = mapped_column(ForeignKey("robot.id", ondelete="SET NULL"), nullable=True)
    actor: Mapped[str] = mapped_column(String(200), default="")
    data: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)


# ----------------------------------------------------------------------------- dashboard (service.dashboard)

#: Media types a gait image may have.
GAIT_MEDIA_TYPES = ("image/png", "image/gif")


class DashboardSession(Base):
    """A signed-in dashboard browser: the cookie holds a random secret, the row only its sha256.

    Signing out deletes the row; revoking the token it was opened with ends it at the next request.
    """

    __tablename__ = "dashboard_session"
    __table_args__ = (UniqueConstraint("session_hash"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    #: Hex sha256 of the cookie's secret.
    session_hash: Mapped[str] = mapped_column(String(64))
    token_id: Mapped[int] = mapped_column(ForeignKey("api_token.id", ondelete="CASCADE"), index=True)
    #: The anti-CSRF secret every state-changing request of this session must echo.
    csrf_token: Mapped[str] = mapped_column(String(64))
    #: A session opened for viewing only (staff actions are refused).
    read_only: Mapped[bool] = mapped_column(Boolean, default=False)
    created_at: Mapped[datetime] = mapped_column(UtcDateTime)
    expires_at: Mapped[datetime] = mapped_column(UtcDateTime, index=True)


class RobotGait(Base):
    """A small picture (PNG) or animation (GIF) of a robot's gait, posted by a worker or staff."""

    __tablename__ = "robot_gait"
    __table_args__ = (
        CheckConstraint(
            "media_type IN ({})".format(", ".join(f"'{m}'" for m in GAIT_MEDIA_TYPES)), name="media_type"
        ),
        CheckConstraint("size_bytes > 0", name="size_bytes"),
    )

    robot_id: Mapped[int] = mapped_column(ForeignKey("robot.id", ondelete="CASCADE"), primary_key=True)
    campaign_id: Mapped[int] = mapped_column(ForeignKey("campaign.id", ondelete="CASCADE"), index=True)
    media_type: Mapped[str] = mapped_column(String(16))
    data: Mapped[bytes] = mapped_column(LargeBinary)
    size_bytes: Mapped[int] = mapped_column(Integer)
    width: Mapped[int] = mapped_column(Integer)
    height: Mapped[int] = mapped_column(Integer)
    #: Hex sha256 of ``data`` (the image's ETag).
    sha256: Mapped[str] = mapped_column(String(64))
    uploaded_by: Mapped[str] = mapped_column(String(200), default="")
    uploaded_at: Mapped[datetime] = mapped_column(UtcDateTime)


class CrossEvaluation(Base):
    """The campaign's Table I: the top robots' controllers evaluated on each other's morphologies.

    ``rewards[i][j]`` is the reward of robot ``robot_ids[i]``'s best controller on robot
    ``robot_ids[j]``'s morphology (rows: controllers, columns: morphologies, as in the paper).
    """

    __tablename__ = "cross_evaluation"

    campaign_id: Mapped[int] = mapped_column(ForeignKey("campaign.id", ondelete="CASCADE"), primary_key=True)
    robot_ids: Mapped[list[Any]] = mapped_column(JSON)
    rewards: Mapped[list[Any]] = mapped_column(JSON)
    notes: Mapped[str] = mapped_column(Text, default="")
    uploaded_by: Mapped[str] = mapped_column(String(200), default="")
    computed_at: Mapped[datetime] = mapped_column(UtcDateTime)
