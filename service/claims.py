"""Use cases of the worker protocol: claim, heartbeat, post a trial, complete, release, and the reaper's
re-queue of lapsed claims. This module is the one owner of claims and of a robot's claim-driven
transitions (``ready → claimed → done | ready | failed | needs_attention``).

Every write on a claim locks the claim row first and then checks, in this order: the caller owns it
(403), it is active (409 ``claim_not_active``), the epoch matches (409 ``stale_epoch``) and the lease
has not lapsed (409 ``lease_expired``). A refused write changes nothing. The reaper's conditional
UPDATE and a heartbeat therefore never both win.

When a write makes the last unfinished robot of a wafer terminal, it completes the wafer in the same
transaction (``wafers.complete_if_finished``) and returns; the planner proposes the next wafer.
"""

from __future__ import annotations

import functools
from datetime import datetime, timedelta
from typing import TypeVar

from sqlalchemy.orm import Session

from service import repository, trials, views, wafers
from service.auth import SYSTEM_ACTOR, Principal
from service.context import ServiceContext
from service.errors import (
    ClaimNotActive,
    LeaseExpired,
    NotClaimOwner,
    NoTrials,
    StaleEpoch,
)
from service.models import Campaign, Claim, Robot, Wafer
from service.repository import ClaimFence
from service.schemas import (
    ClaimComplete,
    ClaimGranted,
    ClaimRelease,
    ClaimRequest,
    ClaimStatus,
    Heartbeat,
    LeaseStatus,
    RobotPublic,
    RobotStatus,
    Role,
    TrialPublic,
    TrialReport,
    WaferStatus,
)

# ----------------------------------------------------------------------------- helpers

#: A claim as a fenced write sees it: the ORM row, or the fencing fields a trial post reads.
_C = TypeVar("_C", Claim, ClaimFence)


def _fenced(session: Session, principal: Principal, claim_id: int, epoch: int, now: datetime) -> Claim:
    """Lock the claim and check ownership, state, epoch and lease, in that order."""
    claim = repository.get(session, Claim, claim_id, lock=True)
    _check_owner(claim, principal)
    return _check_live(claim, epoch, now)


def _check_live(claim: _C, epoch: int, now: datetime) -> _C:
    """Check that a (locked, owned) claim is active, at ``epoch`` and within its lease."""
    claim_id = claim.id
    if claim.status != ClaimStatus.ACTIVE.value:
        raise ClaimNotActive(f"claim {claim_id} is {claim.status}", detail={"status": claim.status})
    if epoch != claim.epoch:
        raise StaleEpoch(
            f"claim {claim_id} is at epoch {claim.epoch}, the request carried {epoch}",
            detail={"epoch": claim.epoch},
        )
    if now >= claim.lease_expires_at:
        raise LeaseExpired(
            f"the lease of claim {claim_id} lapsed at {claim.lease_expires_at.isoformat()}",
            detail={"lease_expires_at": claim.lease_expires_at.isoformat()},
        )
    return claim


def _then_wake(ctx: ServiceContext, answer: tuple[RobotPublic, bool]) -> RobotPublic:
    """The answer of a committed write; wakes the planner first if the write ended a wafer."""
    robot, wafer_ended = answer
    if wafer_ended:
        ctx.wake_planner()
    return robot


def _check_owner(claim: Claim | ClaimFence, principal: Principal) -> None:
    if principal.role == Role.WORKER and claim.token_id != principal.token_id:
        raise NotClaimOwner(f"claim {claim.id} belongs to another worker")


# ----------------------------------------------------------------------------- claim


def claim_robot(ctx: ServiceContext, principal: Principal, body: ClaimRequest | None) -> ClaimGranted | None:
    """Claim the next ready robot for the calling worker (one write transaction).

    Returns:
        The grant, or ``None`` when no robot is ready (the route answers 204).
    """
    body = body or ClaimRequest()
    worker = body.worker_name or principal.name

    def write(session: Session) -> ClaimGranted | None:
        now = ctx.clock.now()
        robot = repository.claim_next_robot(session, campaign_id=body.campaign_id)
        if robot is None:
            return None
        campaign = repository.get(session, Campaign, robot.campaign_id)
        epoch = robot.claim(worker)
        claim = Claim(
            robot_id=robot.id,
            campaign_id=robot.campaign_id,
            worker=worker,
            token_id=principal.token_id,
            epoch=epoch,
            attempt=robot.attempts,
            status=ClaimStatus.ACTIVE.value,
            claimed_at=now,
            lease_expires_at=now + timedelta(seconds=campaign.lease_s),
            end_reason="",
        )
        session.add(claim)
        wafer = repository.get(session, Wafer, robot.wafer_id)
        if wafer.status == WaferStatus.FABRICATED.value:
            wafer.start_testing()  # its first claim
        repository.touch_worker(session, name=worker, token_id=principal.token_id, now=now)
        session.flush()
        repository.add_robot_event(
            session,
            robot,
            "robot_claimed",
            at=now,
            actor=principal.actor,
            claim_id=claim.id,
            epoch=epoch,
            worker=worker,
        )
        trials = [views.trial_public(t, robot.morphology) for t in repository.robot_trials(session, robot.id)]
        return ClaimGranted(
            claim_id=claim.id,
            epoch=epoch,
            lease_expires_at=claim.lease_expires_at,
            lease_s=campaign.lease_s,
            heartbeat_s=campaign.lease_s / 3,
            robot=views.robot_public(robot),
            campaign=views.campaign_settings(campaign),
            trials=trials,
        )

    return ctx.db.write(write)


def heartbeat(ctx: ServiceContext, principal: Principal, claim_id: int, body: Heartbeat) -> LeaseStatus:
    """Extend a claim's lease by its campaign's ``lease_s`` from now.

    Raises:
        ClaimNotFound, NotClaimOwner, ClaimNotActive, StaleEpoch, LeaseExpired.
    """

    def write(session: Session) -> LeaseStatus:
        now = ctx.clock.now()
        claim = _fenced(session, principal, claim_id, body.epoch, now)
        claim.extend(now, repository.get(session, Campaign, claim.campaign_id).lease_s)
        repository.touch_worker(session, name=claim.worker, token_id=principal.token_id, now=now)
        return LeaseStatus(claim_id=claim.id, epoch=claim.epoch, lease_expires_at=claim.lease_expires_at)

    return ctx.db.write(write)


def record_trial(
    ctx: ServiceContext, principal: Principal, claim_id: int, body: TrialReport
) -> tuple[TrialPublic, bool]:
    """Store one trial of a claimed robot, idempotently by ``trial_id``.

    A retry of an acknowledged post (same ``trial_id``, same payload) returns the stored row even if the
    claim has since ended, so a lost response never turns into an error or a duplicate.

    Returns:
        ``(trial, created)``: ``created`` is False for a retry (the route answers 200, not 201).

    Raises:
        ClaimNotFound, NotClaimOwner, ClaimNotActive, StaleEpoch, LeaseExpired, ControllerOutOfSpace,
        IdempotencyConflict, TrialIndexTaken.
    """

    def write(session: Session) -> tuple[TrialPublic, bool]:
        now = ctx.clock.now()
        claim = repository.fence_claim(session, claim_id)
        _check_owner(claim, principal)
        ended_retry = None
        try:
            _check_live(claim, body.epoch, now)
        except (ClaimNotActive, StaleEpoch, LeaseExpired):
            # A retry of an acknowledged post is answered even after its claim ended.
            ended_retry = repository.find_trial(session, body.trial_id)
            if ended_retry is None or ended_retry.robot_id != claim.robot_id:
                raise
        fields = {
            "trial_id": body.trial_id,
            "robot_id": claim.robot_id,
            "campaign_id": claim.campaign_id,
            "claim_id": claim.id,
            "index": body.index,
            "controller": trials.checked_controller(
                trials.controller_space(ctx, session, claim.campaign_id), body.controller
            ),
            "reward": float(body.reward),
            "phase": body.phase.value,
            "provenance_kind": body.provenance.kind,
            "provenance": body.provenance.model_dump(mode="json"),
            "metrics": {k: float(v) for k, v in body.metrics.items()},
            "wall_s": float(body.wall_s),
            "worker": claim.worker,
            "notes": "",
            "created_at": now,
        }
        if ended_retry is not None:
            row, morphology = trials.match_stored(ended_retry, fields), None
        else:
            row, morphology = trials.insert_trial(session, fields)
        if morphology is None:
            return views.trial_public(row, row.robot.morphology), False
        return views.trial_public(row, morphology), True

    return ctx.db.write(write)


def complete_claim(
    ctx: ServiceContext, principal: Principal, claim_id: int, body: ClaimComplete
) -> RobotPublic:
    """Close a claim and its robot in one transaction; the robot's best reward becomes final.

    When this was the wafer's last unfinished robot, the wafer completes in the same transaction and the
    planner is woken: it proposes the next wafer after this answer, off the request path.

    Raises:
        ClaimNotFound, NotClaimOwner, ClaimNotActive, StaleEpoch, LeaseExpired, NoTrials.
    """

    def write(session: Session) -> tuple[RobotPublic, bool]:
        now = ctx.clock.now()
        claim = _fenced(session, principal, claim_id, body.epoch, now)
        robot = repository.get(session, Robot, claim.robot_id, lock=True)
        rows = repository.robot_trials(session, robot.id)
        if not rows:
            raise NoTrials(f"robot {robot.id} has no trial; release the claim instead")
        robot.best_reward, robot.best_trial_id, robot.best_reward_any = repository.best_of_trials(rows)
        robot.finish(now)
        claim.complete(now)
        repository.add_robot_event(
            session,
            robot,
            "robot_done",
            at=now,
            actor=principal.actor,
            claim_id=claim.id,
            best_reward=robot.best_reward,
            n_trials=len(rows),
        )
        session.flush()
        ended = wafers.complete_if_finished(session, robot.wafer_id, now, principal.actor)
        return views.robot_public(robot), ended

    return _then_wake(ctx, ctx.db.write(write))


def release_claim(
    ctx: ServiceContext, principal: Principal, claim_id: int, body: ClaimRelease
) -> RobotPublic:
    """Give a robot back (ready again, attempt refunded), or mark it failed with ``failed=True``.

    Raises:
        ClaimNotFound, NotClaimOwner, ClaimNotActive, StaleEpoch, LeaseExpired.
    """

    def write(session: Session) -> tuple[RobotPublic, bool]:
        now = ctx.clock.now()
        claim = _fenced(session, principal, claim_id, body.epoch, now)
        robot = repository.get(session, Robot, claim.robot_id, lock=True)
        claim.release(now, body.reason)
        ended = False
        if body.failed:
            robot.fail(now)
            session.flush()
            ended = wafers.complete_if_finished(session, robot.wafer_id, now, principal.actor)
        else:
            robot.release(now)
        repository.add_robot_event(
            session,
            robot,
            "robot_failed" if body.failed else "robot_released",
            at=now,
            actor=principal.actor,
            claim_id=claim.id,
            reason=body.reason,
        )
        return views.robot_public(robot), ended

    return _then_wake(ctx, ctx.db.write(write))


# ----------------------------------------------------------------------------- the reaper


def _reap_one(ctx: ServiceContext, session: Session, *, claim_id: int) -> tuple[bool, bool]:
    """Expire one lapsed claim and re-queue its robot; returns ``(reaped, wafer_ended)``."""
    now = ctx.clock.now()
    if not repository.expire_claim_if_lapsed(session, claim_id=claim_id, now=now):
        return False, False
    claim = repository.get(session, Claim, claim_id)
    session.refresh(claim)
    robot = repository.get(session, Robot, claim.robot_id, lock=True)
    campaign = repository.get(session, Campaign, claim.campaign_id)
    target = robot.requeue(now, max_attempts=campaign.max_attempts)
    repository.add_robot_event(
        session,
        robot,
        "claim_expired",
        at=now,
        actor=SYSTEM_ACTOR,
        claim_id=claim_id,
        epoch=claim.epoch,
        attempts=robot.attempts,
        requeued_as=target.value,
    )
    if target != RobotStatus.NEEDS_ATTENTION:
        return True, False
    session.flush()
    return True, wafers.complete_if_finished(session, robot.wafer_id, now, SYSTEM_ACTOR)


def reap_expired(ctx: ServiceContext, *, limit: int = 500) -> int:
    """Re-queue every claim whose lease lapsed (one short transaction and one conditional UPDATE each).

    A robot goes back to ``ready`` until it has had ``max_attempts`` claims, then to
    ``needs_attention``. Safe to run on several replicas at once: each claim is reaped once.

    Returns:
        Number of claims this call reaped.
    """
    now = ctx.clock.now()
    ids = ctx.db.read(lambda s: repository.expired_claim_ids(s, now=now, limit=limit))
    reaped = 0
    for claim_id in ids:
        done, ended = ctx.db.write(functools.partial(_reap_one, ctx, claim_id=claim_id))
        reaped += int(done)
        if ended:
            ctx.wake_planner()
    return reaped
