"""Query functions over a :class:`~sqlalchemy.orm.Session`. They never commit (``service.db`` does).

Row locks are taken on PostgreSQL as ``FOR NO KEY UPDATE``: they exclude each other but not the
``FOR KEY SHARE`` locks that inserting a referencing row (a trial, an event) takes on its parents, so
two transactions that each inserted an event and then lock the campaign cannot deadlock. We never
update keys, so nothing weaker is lost. SQLite ignores row locks; its write transactions
(``BEGIN IMMEDIATE``) already hold the database's single write lock.
"""

from __future__ import annotations

import uuid
from collections.abc import Sequence
from datetime import datetime
from typing import Any, NamedTuple, TypeVar

from sqlalchemy import CursorResult, bindparam, case, func, select, text, update
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.orm import Session

from service.errors import (
    CampaignNotFound,
    ClaimNotFound,
    NotFound,
    RobotNotFound,
    TokenNotFound,
    WaferNotFound,
    WorkerNameTaken,
)
from service.models import (
    TERMINAL_ROBOT_STATES,
    ApiToken,
    Campaign,
    Claim,
    ControllerTrial,
    Event,
    Robot,
    Wafer,
    Worker,
)
from service.schemas import (
    FIDELITY_OF,
    CampaignStatus,
    ClaimStatus,
    RobotStatus,
    TrialPhase,
    WaferStatus,
    counts_toward_results,
)

#: Wafer states in which a wafer still has work ahead of it.
OPEN_WAFER_STATES = (WaferStatus.PROPOSED, WaferStatus.ORDERED, WaferStatus.FABRICATED, WaferStatus.TESTING)


# ----------------------------------------------------------------------------- single rows


#: The error raised when a row of each model is missing, and the noun its message uses.
_NOT_FOUND: dict[type[Any], tuple[type[NotFound], str]] = {
    Campaign: (CampaignNotFound, "campaign"),
    Wafer: (WaferNotFound, "wafer"),
    Robot: (RobotNotFound, "robot"),
    Claim: (ClaimNotFound, "claim"),
    ApiToken: (TokenNotFound, "token"),
}

_M = TypeVar("_M", Campaign, Wafer, Robot, Claim, ApiToken)


def get(session: Session, model: type[_M], row_id: int, *, lock: bool = False, reload: bool = False) -> _M:
    """Return one row by id, optionally locking it (``FOR NO KEY UPDATE``, reloaded from the database).

    The campaign's lock is the planning lock; every fenced write on a claim locks the claim first.

    Args:
        reload: Overwrite the session's copy of the row with what the database holds now, without a
            lock (implied by ``lock``).

    Raises:
        CampaignNotFound, WaferNotFound, RobotNotFound, ClaimNotFound, TokenNotFound: no such row.
    """
    stmt = select(model).where(model.id == row_id)
    if lock:
        stmt = stmt.with_for_update(key_share=True)
    if lock or reload:
        stmt = stmt.execution_options(populate_existing=True)
    row = session.scalars(stmt).first()
    if row is None:
        error, noun = _NOT_FOUND[model]
        raise error(f"{noun} {row_id} does not exist")
    return row


def lock_campaign_of_wafer(session: Session, wafer_id: int) -> None:
    """Take the planning lock (the campaign row, ``FOR NO KEY UPDATE``) of the wafer's campaign, reading
    nothing else.

    Raises:
        WaferNotFound: no such wafer.
    """
    stmt = (
        select(Campaign.id)
        .join(Wafer, Wafer.campaign_id == Campaign.id)
        .where(Wafer.id == wafer_id)
        .with_for_update(key_share=True, of=Campaign)
    )
    if session.scalar(stmt) is None:
        raise WaferNotFound(f"wafer {wafer_id} does not exist")


def ping(session: Session) -> None:
    """Have the database answer ``SELECT 1``; raises whatever the driver raises when it cannot."""
    session.execute(text("SELECT 1")).scalar_one()


def find_token_by_hash(session: Session, token_hash: str) -> ApiToken | None:
    """Return the token whose sha256 is ``token_hash``, if any."""
    return session.scalars(select(ApiToken).where(ApiToken.token_hash == token_hash)).first()


# ----------------------------------------------------------------------------- lists


def list_campaigns(session: Session, *, before: int | None, limit: int) -> Sequence[Campaign]:
    """Campaigns newest first, with id below ``before`` when given."""
    stmt = select(Campaign).order_by(Campaign.id.desc()).limit(limit)
    if before is not None:
        stmt = stmt.where(Campaign.id < before)
    return session.scalars(stmt).all()


def list_tokens(session: Session) -> Sequence[ApiToken]:
    """Every API token, oldest first."""
    return session.scalars(select(ApiToken).order_by(ApiToken.id)).all()


def list_wafers(session: Session, campaign_id: int) -> Sequence[Wafer]:
    """The campaign's wafers by index."""
    return session.scalars(select(Wafer).where(Wafer.campaign_id == campaign_id).order_by(Wafer.index)).all()


def robots_of_wafers(session: Session, wafer_ids: Sequence[int]) -> dict[int, list[Robot]]:
    """Robots grouped by wafer id, each list by slot."""
    out: dict[int, list[Robot]] = {w: [] for w in wafer_ids}
    if not wafer_ids:
        return out
    stmt = select(Robot).where(Robot.wafer_id.in_(wafer_ids)).order_by(Robot.wafer_id, Robot.slot)
    for robot in session.scalars(stmt):
        out[robot.wafer_id].append(robot)
    return out


def robots_of_campaign(session: Session, campaign_id: int) -> Sequence[Robot]:
    """Every robot of a campaign, by id."""
    return session.scalars(select(Robot).where(Robot.campaign_id == campaign_id).order_by(Robot.id)).all()


def robot_trials(
    session: Session, robot_id: int, *, start: int = 0, limit: int | None = None
) -> Sequence[ControllerTrial]:
    """A robot's trials by index (from index ``start``; at most ``limit`` of them, all by default)."""
    if start == 0 and limit is None:
        return session.scalars(_ROBOT_TRIALS, {"robot_id": robot_id}).all()
    stmt = (
        select(ControllerTrial)
        .where(ControllerTrial.robot_id == robot_id, ControllerTrial.index >= start)
        .order_by(ControllerTrial.index)
        .limit(limit)
    )
    return session.scalars(stmt).all()


_ROBOT_TRIALS = (
    select(ControllerTrial)
    .where(ControllerTrial.robot_id == bindparam("robot_id"))
    .order_by(ControllerTrial.index)
)


def campaign_trials(
    session: Session, campaign_id: int, *, after: int, limit: int
) -> list[tuple[ControllerTrial, list[Any]]]:
    """One page of a campaign's trials in id order (id > ``after``), each with its robot's morphology."""
    stmt = (
        select(ControllerTrial, Robot.morphology)
        .join(Robot, Robot.id == ControllerTrial.robot_id)
        .where(ControllerTrial.campaign_id == campaign_id, ControllerTrial.id > after)
        .order_by(ControllerTrial.id)
        .limit(limit)
    )
    return [(t, m) for t, m in session.execute(stmt).all()]


def campaign_claims(session: Session, campaign_id: int) -> Sequence[Claim]:
    """Every claim of a campaign, by id."""
    return session.scalars(select(Claim).where(Claim.campaign_id == campaign_id).order_by(Claim.id)).all()


def campaign_events(session: Session, campaign_id: int) -> Sequence[Event]:
    """The campaign's event log, by id."""
    return session.scalars(select(Event).where(Event.campaign_id == campaign_id).order_by(Event.id)).all()


def campaign_counts(session: Session, campaign_id: int) -> dict[str, int]:
    """Numbers of wafers, robots, done robots and trials of a campaign."""
    wafers = session.scalar(select(func.count()).where(Wafer.campaign_id == campaign_id)) or 0
    robots = session.scalar(select(func.count()).where(Robot.campaign_id == campaign_id)) or 0
    done = (
        session.scalar(
            select(func.count()).where(
                Robot.campaign_id == campaign_id, Robot.status == RobotStatus.DONE.value
            )
        )
        or 0
    )
    trials = session.scalar(select(func.count()).where(ControllerTrial.campaign_id == campaign_id)) or 0
    return {"wafers": wafers, "robots": robots, "robots_done": done, "trials": trials}


def best_robot(session: Session, campaign_id: int) -> Robot | None:
    """The done robot with the highest best reward (ties: the earliest)."""
    stmt = (
        select(Robot)
        .where(
            Robot.campaign_id == campaign_id,
            Robot.status == RobotStatus.DONE.value,
            Robot.best_reward.is_not(None),
        )
        .order_by(Robot.best_reward.desc(), Robot.id)
        .limit(1)
    )
    return session.scalars(stmt).first()


def find_trial(session: Session, trial_id: uuid.UUID) -> ControllerTrial | None:
    """The trial stored under a client ``trial_id``, if any."""
    return session.scalars(select(ControllerTrial).where(ControllerTrial.trial_id == trial_id)).first()


# The statements of a trial post are built once with bind parameters: building one per call cost as much
# Python time as executing it.
_FENCE_CLAIM = (
    select(
        Claim.id,
        Claim.robot_id,
        Claim.campaign_id,
        Claim.token_id,
        Claim.worker,
        Claim.status,
        Claim.epoch,
        Claim.lease_expires_at,
    )
    .where(Claim.id == bindparam("claim_id"))
    .with_for_update(key_share=True)
)
_CLAIM = Claim.metadata.tables[Claim.__tablename__]
_EXTEND_LEASE = (
    update(_CLAIM)
    .where(_CLAIM.c.id == bindparam("claim_id"))
    .values(heartbeat_at=bindparam("heartbeat_at"), lease_expires_at=bindparam("expires_at"))
)
_ROBOT = Robot.metadata.tables[Robot.__tablename__]
_COUNT_TRIAL = (
    update(_ROBOT)
    .where(_ROBOT.c.id == bindparam("robot_id"))
    .values(
        n_trials=_ROBOT.c.n_trials + 1,
        best_reward_any=case(
            (_ROBOT.c.best_reward_any.is_(None), bindparam("reward")),
            (_ROBOT.c.best_reward_any < bindparam("reward"), bindparam("reward")),
            else_=_ROBOT.c.best_reward_any,
        ),
    )
    .returning(_ROBOT.c.morphology)
)
#: A trial that does not count toward the campaign's results: counted, its reward left out of the best.
_COUNT_TRIAL_ONLY = (
    update(_ROBOT)
    .where(_ROBOT.c.id == bindparam("robot_id"))
    .values(n_trials=_ROBOT.c.n_trials + 1)
    .returning(_ROBOT.c.morphology)
)
_TRIAL = ControllerTrial.metadata.tables[ControllerTrial.__tablename__]
_INSERT_TRIAL_IF_NEW = {
    "postgresql": postgresql.insert(_TRIAL).on_conflict_do_nothing().returning(_TRIAL.c.id),
    "sqlite": sqlite.insert(_TRIAL).on_conflict_do_nothing().returning(_TRIAL.c.id),
}


class ClaimFence(NamedTuple):
    """The fields of a claim that a fenced write checks (read by :func:`fence_claim`)."""

    id: int
    robot_id: int
    campaign_id: int
    token_id: int | None
    worker: str
    status: str
    epoch: int
    lease_expires_at: datetime


def fence_claim(session: Session, claim_id: int) -> ClaimFence:
    """The fencing fields of a claim, its row locked: what a trial post checks (one Core statement).

    Raises:
        ClaimNotFound: if there is no such claim.
    """
    row = session.execute(_FENCE_CLAIM, {"claim_id": claim_id}).first()
    if row is None:
        raise ClaimNotFound(f"claim {claim_id} does not exist")
    return ClaimFence._make(row)


def _fixed_campaign_field(session: Session, campaign_id: int, column: Any) -> Any:
    """One field of a campaign that is fixed when it is created.

    Raises:
        CampaignNotFound: if there is no such campaign.
    """
    value = session.scalar(select(column).where(Campaign.id == campaign_id))
    if value is None:
        raise CampaignNotFound(f"campaign {campaign_id} does not exist")
    return value


def lease_s(session: Session, campaign_id: int) -> float:
    """The campaign's lease of a claim, seconds (fixed when the campaign is created).

    Raises:
        CampaignNotFound: if there is no such campaign.
    """
    return float(_fixed_campaign_field(session, campaign_id, Campaign.lease_s))


def extend_lease(session: Session, claim_id: int, *, now: datetime, expires_at: datetime) -> None:
    """A heartbeat's write: the claim's lease now ends at ``expires_at`` (one prebuilt Core statement; the
    caller has locked and checked the claim with :func:`fence_claim`)."""
    session.execute(_EXTEND_LEASE, {"claim_id": claim_id, "heartbeat_at": now, "expires_at": expires_at})


def trials_per_robot(session: Session, campaign_id: int) -> int:
    """The campaign's trial budget per robot (fixed when the campaign is created).

    Raises:
        CampaignNotFound: if there is no such campaign.
    """
    return int(_fixed_campaign_field(session, campaign_id, Campaign.trials_per_robot))


def sim_trials_per_robot(session: Session, campaign_id: int) -> int:
    """The campaign's sim pass budget per robot, 0 for none (fixed when the campaign is created).

    Raises:
        CampaignNotFound: if there is no such campaign.
    """
    return int(_fixed_campaign_field(session, campaign_id, Campaign.sim_trials_per_robot))


def robot_trial_count(
    session: Session, robot_id: int, provenance_kind: str, *, besides: uuid.UUID | None = None
) -> int:
    """How many trials of ``provenance_kind`` (``sim`` or ``real``) the robot has, leaving out the trial
    ``besides`` (a retried post's own row must not count against it)."""
    stmt = select(func.count()).where(
        ControllerTrial.robot_id == robot_id, ControllerTrial.provenance_kind == provenance_kind
    )
    if besides is not None:
        stmt = stmt.where(ControllerTrial.trial_id != besides)
    return int(session.scalar(stmt) or 0)


def controller_space(session: Session, campaign_id: int) -> list[dict[str, Any]]:
    """The campaign's controller space (fixed when the campaign is created).

    Raises:
        CampaignNotFound: if there is no such campaign.
    """
    return list(_fixed_campaign_field(session, campaign_id, Campaign.controller_space))


def evaluators(session: Session, campaign_id: int) -> list[str]:
    """The evaluator kinds whose trials the campaign admits (fixed when the campaign is created).

    Raises:
        CampaignNotFound: if there is no such campaign.
    """
    return list(_fixed_campaign_field(session, campaign_id, Campaign.evaluators))


def results_fidelity(session: Session, campaign_id: int) -> str:
    """Which trials the campaign's results use, ``physical`` or ``any`` (fixed when it is created).

    Raises:
        CampaignNotFound: if there is no such campaign.
    """
    return str(_fixed_campaign_field(session, campaign_id, Campaign.results_fidelity))


class Admitting(NamedTuple):
    """The active campaigns as a claim of one evaluator kind sees them."""

    #: Ids of those that admit the evaluator and whose robots its trials can complete.
    ids: list[int]
    #: Every active campaign's evaluator kinds, by id.
    kinds: dict[int, list[str]]
    #: Of ``ids``, those with a sim pass (``sim_trials_per_robot > 0``).
    sim_pass: list[int]
    #: Ids of those that admit the evaluator but whose robots it could never complete: a simulated
    #: evaluator on a campaign whose results use physical trials only and that has no sim pass.
    unfinishable: list[int]


_ACTIVE_CAMPAIGNS = select(
    Campaign.id, Campaign.evaluators, Campaign.sim_trials_per_robot, Campaign.results_fidelity
).where(Campaign.status == CampaignStatus.ACTIVE.value)


def active_campaigns_admitting(session: Session, evaluator: str, *, simulated: bool) -> Admitting:
    """The active campaigns: the ids of those that admit ``evaluator`` (of a ``simulated`` fidelity or
    not) and can be finished by it, every one's evaluators, which of the admitting ones have a sim
    pass, and which admit it but could not be finished by it."""
    rows = session.execute(_ACTIVE_CAMPAIGNS).all()
    kinds = {int(cid): list(evs) for cid, evs, _n, _f in rows}
    with_pass = {int(cid) for cid, _evs, n, _f in rows if n > 0}
    physical = {int(cid) for cid, _evs, _n, f in rows if f == "physical"}
    admitted = [cid for cid, evs in kinds.items() if evaluator in evs]
    unfinishable = [cid for cid in admitted if cid in physical and cid not in with_pass] if simulated else []
    ids = [cid for cid in admitted if cid not in unfinishable]
    return Admitting(
        ids=ids,
        kinds=kinds,
        sim_pass=[cid for cid in ids if cid in with_pass],
        unfinishable=unfinishable,
    )


def insert_trial_if_new(session: Session, fields: dict[str, Any]) -> int | None:
    """Insert a trial unless its ``trial_id`` or its (robot, index) is taken; one statement, no savepoint.

    Returns:
        The new row's id, or ``None`` when a unique key was already taken (nothing written).
    """
    stmt = _INSERT_TRIAL_IF_NEW[session.get_bind().dialect.name]
    return session.execute(stmt, fields).scalar()


def count_trial(session: Session, robot_id: int, reward: float, *, counts: bool = True) -> list[Any]:
    """Add one trial to the robot's running count and, when it ``counts`` toward the campaign's results
    (its fidelity is the campaign's results fidelity), to its best-of-all reward; returns its morphology.

    Raises:
        RobotNotFound: if there is no such robot.
    """
    stmt = _COUNT_TRIAL if counts else _COUNT_TRIAL_ONLY
    morphology = session.execute(stmt, {"robot_id": robot_id, "reward": reward}).scalar()
    if morphology is None:
        raise RobotNotFound(f"robot {robot_id} does not exist")
    return list(morphology)


def next_trial_index(session: Session, robot_id: int) -> int:
    """One past the robot's highest trial index (0 when it has none)."""
    top = session.scalar(select(func.max(ControllerTrial.index)).where(ControllerTrial.robot_id == robot_id))
    return 0 if top is None else int(top) + 1


def done_observations(session: Session, campaign_id: int) -> tuple[list[list[float]], list[float]]:
    """(morphologies, best rewards) of the campaign's done robots: what the morphology GP is fitted on."""
    stmt = (
        select(Robot.morphology, Robot.best_reward)
        .where(
            Robot.campaign_id == campaign_id,
            Robot.status == RobotStatus.DONE.value,
            Robot.best_reward.is_not(None),
        )
        .order_by(Robot.id)
    )
    X, y = [], []
    for morphology, reward in session.execute(stmt).all():
        X.append([float(v) for v in morphology])
        y.append(float(reward))
    return X, y


def open_wafer_count(session: Session, campaign_id: int) -> int:
    """Wafers of the campaign that are proposed, ordered, fabricated or testing."""
    stmt = select(func.count()).where(
        Wafer.campaign_id == campaign_id, Wafer.status.in_([s.value for s in OPEN_WAFER_STATES])
    )
    return session.scalar(stmt) or 0


def complete_wafer_count(session: Session, campaign_id: int) -> int:
    """Wafers of the campaign that completed (cancelled ones do not count against the budget)."""
    stmt = select(func.count()).where(
        Wafer.campaign_id == campaign_id, Wafer.status == WaferStatus.COMPLETE.value
    )
    return session.scalar(stmt) or 0


def next_wafer_index(session: Session, campaign_id: int) -> int:
    """One past the campaign's highest wafer index (0 when it has none)."""
    top = session.scalar(select(func.max(Wafer.index)).where(Wafer.campaign_id == campaign_id))
    return 0 if top is None else int(top) + 1


def wafer_was_claimed(session: Session, wafer_id: int) -> bool:
    """Whether any robot of the wafer was ever claimed (the wafer went to ``testing``)."""
    stmt = select(Claim.id).join(Robot, Robot.id == Claim.robot_id).where(Robot.wafer_id == wafer_id).limit(1)
    return session.scalar(stmt) is not None


def unfinished_robot_count(session: Session, wafer_id: int) -> int:
    """Robots of the wafer that are not in a terminal state."""
    stmt = select(func.count()).where(
        Robot.wafer_id == wafer_id, Robot.status.not_in([s.value for s in TERMINAL_ROBOT_STATES])
    )
    return session.scalar(stmt) or 0


def active_campaigns_needing_plan(session: Session) -> list[int]:
    """Active campaigns with no open wafer (a crash between a wafer's completion and the next proposal)."""
    open_states = [s.value for s in OPEN_WAFER_STATES]
    has_open = (
        select(Wafer.id).where(Wafer.campaign_id == Campaign.id, Wafer.status.in_(open_states)).exists()
    )
    stmt = (
        select(Campaign.id)
        .where(Campaign.status == CampaignStatus.ACTIVE.value, ~has_open)
        .order_by(Campaign.id)
    )
    return list(session.scalars(stmt).all())


def active_claims_of_wafer(session: Session, wafer_id: int) -> Sequence[Claim]:
    """Active claims on robots of the wafer (locked)."""
    stmt = (
        select(Claim)
        .join(Robot, Robot.id == Claim.robot_id)
        .where(Robot.wafer_id == wafer_id, Claim.status == ClaimStatus.ACTIVE.value)
        .order_by(Claim.id)
        .with_for_update(key_share=True, of=Claim)
    )
    return session.scalars(stmt).all()


def active_claim_of_robot(session: Session, robot_id: int) -> Claim | None:
    """The robot's active claim, if any."""
    stmt = select(Claim).where(Claim.robot_id == robot_id, Claim.status == ClaimStatus.ACTIVE.value)
    return session.scalars(stmt).first()


# ----------------------------------------------------------------------------- the worker protocol


def claims_of_token(
    session: Session, token_id: int, *, abandoned_since: datetime | None
) -> tuple[int, int, datetime | None]:
    """How many active claims a token holds; and, with ``abandoned_since``, how many claims it abandoned
    since then and when the latest of those ended (one prebuilt statement over the token's claims).

    The active count sees committed claims: on PostgreSQL, claims of the same token in flight at the same
    instant are not counted, so a burst can pass a cap by that many. An abandoned claim ended by lapsing
    (reaped; not a quarantine, which is the server's doing) or by a release with no trial posted on it
    (looked up by the claim's robot, whose trials are indexed).

    Returns:
        ``(active, abandoned, latest_abandoned_at)``; ``(active, 0, None)`` without ``abandoned_since``.
    """
    if abandoned_since is None:
        return int(session.scalar(_ACTIVE_CLAIMS_OF_TOKEN, {"token_id": token_id}) or 0), 0, None
    held, count, latest = session.execute(
        _CLAIMS_OF_TOKEN, {"token_id": token_id, "since": abandoned_since}
    ).one()
    return int(held or 0), int(count or 0), latest


_ACTIVE_CLAIM = Claim.status == ClaimStatus.ACTIVE.value
_ACTIVE_CLAIMS_OF_TOKEN = (
    select(func.count()).select_from(Claim).where(Claim.token_id == bindparam("token_id"), _ACTIVE_CLAIM)
)
_ABANDONED_CLAIM = (Claim.ended_at >= bindparam("since")) & (
    ((Claim.status == ClaimStatus.EXPIRED.value) & ~Claim.end_reason.startswith("quarantined"))  # lapsed
    | (
        (Claim.status == ClaimStatus.RELEASED.value)  # released with no trial posted on it
        & ~select(ControllerTrial.id)
        .where(ControllerTrial.robot_id == Claim.robot_id, ControllerTrial.claim_id == Claim.id)
        .exists()
    )
)
_CLAIMS_OF_TOKEN = select(
    func.count().filter(_ACTIVE_CLAIM),
    func.count().filter(_ABANDONED_CLAIM),
    func.max(Claim.ended_at).filter(_ABANDONED_CLAIM),
).where(Claim.token_id == bindparam("token_id"), _ACTIVE_CLAIM | (Claim.ended_at >= bindparam("since")))


def latest_claim(session: Session, robot_id: int) -> Claim | None:
    """The robot's most recent claim (highest epoch), or ``None`` if it was never claimed."""
    return session.scalar(
        select(Claim).where(Claim.robot_id == robot_id).order_by(Claim.epoch.desc()).limit(1)
    )


def claim_of_request(session: Session, *, token_id: int | None, request_id: uuid.UUID) -> Claim | None:
    """The claim a token made with this request id, locked (``None``: no such request yet)."""
    if token_id is None:
        return None
    return session.scalar(_CLAIM_OF_REQUEST, {"token_id": token_id, "request_id": request_id})


_CLAIM_OF_REQUEST = (
    select(Claim)
    .where(Claim.token_id == bindparam("token_id"), Claim.request_id == bindparam("request_id"))
    .with_for_update(key_share=True)
    .execution_options(populate_existing=True)
)


#: The provenance kind of each fidelity (``schemas.FIDELITY_OF`` read backwards).
_KIND_OF = {fidelity: kind for kind, fidelity in FIDELITY_OF.items()}


def _sim_pass_pending() -> Any:
    """SQL: the robot's sim pass is still to run: its campaign has one, the robot has fewer simulated
    trials than ``sim_trials_per_robot``, and no physical trial yet (the stand has not started it)."""
    simulated = (
        select(func.count())
        .where(ControllerTrial.robot_id == Robot.id, ControllerTrial.provenance_kind == _KIND_OF["simulated"])
        .scalar_subquery()
    )
    physical = (
        select(ControllerTrial.id)
        .where(ControllerTrial.robot_id == Robot.id, ControllerTrial.provenance_kind == _KIND_OF["physical"])
        .exists()
    )
    return (Campaign.sim_trials_per_robot > 0) & (simulated < Campaign.sim_trials_per_robot) & ~physical


def claim_next_robot(
    session: Session,
    *,
    campaign_ids: list[int],
    campaign_id: int | None = None,
    exclude: list[int] | None = None,
    sim_pass_campaigns: Sequence[int] = (),
    simulated: bool = False,
) -> tuple[Robot, Wafer, Campaign] | None:
    """Lock the next ready robot of ``campaign_ids`` (fewest evaluation failures, then oldest first),
    skipping rows other transactions hold and the robots in ``exclude`` (an operator skipped them).

    A robot whose evaluation failed goes behind the ready robots that have not failed, so a worker moves
    on rather than taking the same robot again at once.

    The campaigns of ``sim_pass_campaigns`` have a sim pass (docs/runbook.md, "A mixed-fidelity
    campaign"). There a ``simulated`` claimer (a sim worker) gets only robots whose sim pass is still
    to run (:func:`_sim_pass_pending`); a physical one gets any ready robot, those whose sim pass is done
    first, after the failure order: it prefers a pre-tuned robot but never waits for one.

    PostgreSQL: ``SELECT ... FOR UPDATE SKIP LOCKED``, so concurrent claimers never wait on each other
    and never get the same robot. SQLite drops the clause, and the write transaction's lock serialises
    the claimers instead. Returns ``None`` when nothing is ready.

    Returns:
        The robot (locked) with its wafer and campaign, read in the same statement (not locked).
    """
    if not campaign_ids:
        return None
    stmt = (
        select(Robot, Wafer, Campaign)
        .join(Wafer, Wafer.id == Robot.wafer_id)
        .join(Campaign, Campaign.id == Robot.campaign_id)
        .where(
            Robot.status == RobotStatus.READY.value,
            Campaign.status == CampaignStatus.ACTIVE.value,
            Robot.campaign_id.in_(campaign_ids),
        )
        .limit(1)
        .with_for_update(skip_locked=True, key_share=True, of=Robot)
    )
    if not sim_pass_campaigns:
        stmt = stmt.order_by(Robot.failures, Robot.id)  # the statement of every other campaign
    elif simulated:
        pending = _sim_pass_pending()
        stmt = stmt.where(Robot.campaign_id.not_in(list(sim_pass_campaigns)) | pending)
        stmt = stmt.order_by(Robot.failures, Robot.id)
    else:
        stmt = stmt.order_by(Robot.failures, case((_sim_pass_pending(), 1), else_=0), Robot.id)
    if campaign_id is not None:
        stmt = stmt.where(Robot.campaign_id == campaign_id)
    if exclude:
        stmt = stmt.where(Robot.id.not_in(exclude))
    row = session.execute(stmt).first()
    return None if row is None else (row[0], row[1], row[2])


def expired_claim_ids(session: Session, *, now: datetime, limit: int = 100) -> list[int]:
    """Ids of active claims whose lease ended before ``now``."""
    stmt = (
        select(Claim.id)
        .where(Claim.status == ClaimStatus.ACTIVE.value, Claim.lease_expires_at < now)
        .order_by(Claim.lease_expires_at)
        .limit(limit)
    )
    return list(session.scalars(stmt).all())


def _rowcount(result: Any) -> int:
    """Rows an UPDATE matched (``Session.execute`` is typed as returning a plain ``Result``)."""
    assert isinstance(result, CursorResult)
    return result.rowcount


def expire_claim_if_lapsed(
    session: Session, *, claim_id: int, now: datetime, reason: str = "lease expired"
) -> bool:
    """One conditional UPDATE: mark the claim expired if it is still active and its lease has lapsed.

    Args:
        reason: The claim's ``end_reason`` (the reaper's quarantine records why it gave up on a claim).

    Returns:
        Whether this call expired it (False if a heartbeat, a completion or another reaper got there first).
    """
    stmt = (
        update(Claim)
        .where(Claim.id == claim_id, Claim.status == ClaimStatus.ACTIVE.value, Claim.lease_expires_at < now)
        .values(status=ClaimStatus.EXPIRED.value, ended_at=now, end_reason=reason)
        .execution_options(synchronize_session=False)
    )
    return _rowcount(session.execute(stmt)) == 1


def best_of_trials(
    trials: Sequence[ControllerTrial], results_fidelity: str = "any"
) -> tuple[float | None, uuid.UUID | None, float | None]:
    """A robot's best reward as the morphology model sees it, over the trials that count toward its
    campaign's results (``schemas.counts_toward_results``: of the campaign's ``results_fidelity``).

    Returns:
        ``(best_reward, best_trial_id, best_reward_any)``: the max over ``bo`` trials (over all trials
        when none is ``bo``; the paper excludes the random initial controllers), the trial that reached
        it (the earliest on ties), and the max over every trial; all ``None`` when no trial counts.
    """
    trials = [t for t in trials if counts_toward_results(t.provenance_kind, results_fidelity)]
    if not trials:
        return None, None, None
    bo = [t for t in trials if t.phase == TrialPhase.BO.value]
    pool = bo or list(trials)
    best = max(pool, key=lambda t: (t.reward, -t.index))
    return float(best.reward), best.trial_id, float(max(t.reward for t in trials))


_WORKER = Worker.metadata.tables[Worker.__tablename__]
_TOKEN = ApiToken.metadata.tables[ApiToken.__tablename__]
#: A worker row this token may write: its own, nobody's, or a revoked or expired token's.
_FREE_NAME = (
    (_WORKER.c.token_id == bindparam("worker_token_id"))
    | _WORKER.c.token_id.is_(None)
    | _WORKER.c.token_id.in_(
        select(_TOKEN.c.id).where(
            _TOKEN.c.revoked_at.is_not(None) | (_TOKEN.c.expires_at <= bindparam("seen_at"))
        )
    )
)
#: A worker seen again: its row, if the name is free or this token's (prebuilt: see _FENCE_CLAIM).
_TOUCH_WORKER = (
    update(_WORKER)
    .where(_WORKER.c.name == bindparam("worker_name"), _FREE_NAME)
    .values(last_seen_at=bindparam("seen_at"), token_id=bindparam("worker_token_id"))
)


def _insert_worker(insert: Any) -> Any:
    """``INSERT`` a worker row; on a name taken, ``UPDATE`` it only where it is free (:data:`_FREE_NAME`),
    returning its id either way (no row: another live token holds the name)."""
    stmt = insert(_WORKER).values(
        name=bindparam("worker_name"),
        token_id=bindparam("worker_token_id"),
        created_at=bindparam("seen_at"),
        last_seen_at=bindparam("seen_at"),
    )
    return stmt.on_conflict_do_update(
        index_elements=[_WORKER.c.name],
        set_={"token_id": stmt.excluded.token_id, "last_seen_at": stmt.excluded.last_seen_at},
        where=_FREE_NAME,
    ).returning(_WORKER.c.id)


_INSERT_WORKER = {"postgresql": _insert_worker(postgresql.insert), "sqlite": _insert_worker(sqlite.insert)}


def touch_worker(session: Session, *, name: str, token_id: int | None, now: datetime) -> None:
    """Record that worker ``name`` was seen now, under ``token_id`` (insert it the first time).

    A name belongs to the token that first used it, so one machine cannot pose as another in the
    claims, the events and the dashboard; it is freed when that token is revoked, expires or is deleted.

    Raises:
        WorkerNameTaken: another live token holds the name; nothing is written.
    """
    params = {"worker_name": name, "worker_token_id": token_id, "seen_at": now}
    if _rowcount(session.execute(_TOUCH_WORKER, params)):
        return
    # A new name (or a race with its first use): insert it, or take it over if free; one statement.
    if session.execute(_INSERT_WORKER[session.get_bind().dialect.name], params).first() is None:
        raise WorkerNameTaken(
            f"worker name {name!r} belongs to another token; give this worker its own --name"
        )


def add_event(
    session: Session,
    *,
    campaign_id: int,
    kind: str,
    at: datetime,
    actor: str = "",
    wafer_id: int | None = None,
    robot_id: int | None = None,
    **data: Any,
) -> Event:
    """Append one row to the campaign's event log."""
    row = Event(
        campaign_id=campaign_id,
        kind=kind,
        at=at,
        actor=actor,
        wafer_id=wafer_id,
        robot_id=robot_id,
        data=data,
    )
    session.add(row)
    return row


def add_wafer_event(
    session: Session, wafer: Wafer, kind: str, *, at: datetime, actor: str, **data: Any
) -> Event:
    """:func:`add_event` about ``wafer`` (its campaign and id filled in)."""
    return add_event(
        session, campaign_id=wafer.campaign_id, kind=kind, at=at, actor=actor, wafer_id=wafer.id, **data
    )


def add_robot_event(
    session: Session, robot: Robot, kind: str, *, at: datetime, actor: str, **data: Any
) -> Event:
    """:func:`add_event` about ``robot`` (its campaign, wafer and id filled in)."""
    return add_event(
        session,
        campaign_id=robot.campaign_id,
        kind=kind,
        at=at,
        actor=actor,
        wafer_id=robot.wafer_id,
        robot_id=robot.id,
        **data,
    )
