"""Use cases of the worker protocol: claim, heartbeat, post a trial, complete, release, reap; and the
robot reads and the staff's manual (real test stand) trials.

Every write on a claim locks the claim row first and then checks, in this order: the caller owns it
(403), it is active (409 ``claim_not_active``), the epoch matches (409 ``stale_epoch``) and the lease
has not lapsed (409 ``lease_expired``). A refused write changes nothing. The reaper's conditional
UPDATE and a heartbeat therefore never both win.
"""

from __future__ import annotations

import functools
import math
import uuid
from datetime import datetime, timedelta
from typing import Any, TypeVar

from sqlalchemy import update
from sqlalchemy.orm import Session

from service import campaigns, repository, views
from service.auth import Principal
from service.context import ServiceContext
from service.errors import (
    ClaimNotActive,
    ControllerOutOfSpace,
    IdempotencyConflict,
    LeaseExpired,
    NotClaimOwner,
    NoTrials,
    RobotNotTestable,
    StaleEpoch,
    TrialIndexTaken,
)
from service.models import Claim, ControllerTrial, Wafer
from service.repository import ClaimFence
from service.schemas import (
    ClaimComplete,
    ClaimGranted,
    ClaimRelease,
    ClaimRequest,
    ClaimStatus,
    Heartbeat,
    LeaseStatus,
    ManualTrial,
    RobotPublic,
    RobotStatus,
    Role,
    TrialPublic,
    TrialReport,
    TrialsPage,
    WaferStatus,
)

#: Relative slack when checking a controller against its space (JSON round trips of boundary values).
BOUNDS_RTOL = 1e-9


# ----------------------------------------------------------------------------- helpers

#: A claim as a fenced write sees it: the ORM row, or the fencing fields a trial post reads.
_C = TypeVar("_C", Claim, ClaimFence)


def _fenced(session: Session, principal: Principal, claim_id: int, epoch: int, now: datetime) -> Claim:
    """Lock the claim and check ownership, state, epoch and lease, in that order."""
    claim = repository.get_claim(session, claim_id, lock=True)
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


def _check_owner(claim: Claim | ClaimFence, principal: Principal) -> None:
    if principal.role == Role.WORKER and claim.token_id != principal.token_id:
        raise NotClaimOwner(f"claim {claim.id} belongs to another worker")


def check_controller(space: list[dict[str, Any]], controller: list[float]) -> list[float]:
    """Check a controller against a campaign's controller space (length and bounds).

    Raises:
        ControllerOutOfSpace: naming the first offending parameter.
    """
    if len(controller) != len(space):
        raise ControllerOutOfSpace(
            f"controller has {len(controller)} values; the campaign's space has {len(space)} "
            f"({', '.join(p['name'] for p in space)})"
        )
    out = []
    for value, p in zip(controller, space):
        tol = BOUNDS_RTOL * (p["high"] - p["low"])
        if not math.isfinite(value) or value < p["low"] - tol or value > p["high"] + tol:
            raise ControllerOutOfSpace(
                f"controller parameter {p['name']!r} is {value}, outside [{p['low']}, {p['high']}]",
                detail={"parameter": p["name"], "value": value, "low": p["low"], "high": p["high"]},
            )
        out.append(float(min(max(value, p["low"]), p["high"])))
    return out


def _controller_space(ctx: ServiceContext, session: Session, campaign_id: int) -> list[dict[str, Any]]:
    """The campaign's controller space, cached in the process (it is fixed when the campaign is made)."""
    key = ("controller_space", campaign_id)
    space = ctx.cache.get(key)
    if space is None:
        space = ctx.cache[key] = repository.controller_space(session, campaign_id)
    return space


def _match_stored(stored: ControllerTrial | None, fields: dict[str, Any]) -> ControllerTrial:
    """The stored trial a post collided with, if the post repeats it exactly.

    Raises:
        IdempotencyConflict: same ``trial_id``, different payload.
        TrialIndexTaken: no trial under this ``trial_id``, so the robot's index was taken.
    """
    if stored is None:
        raise TrialIndexTaken(f"robot {fields['robot_id']} already has a trial at index {fields['index']}")
    if all(getattr(stored, k) == fields[k] for k in _COMPARED):
        return stored
    raise IdempotencyConflict(
        f"trial {fields['trial_id']} was already stored with a different payload",
        detail={"stored_id": stored.id},
    )


def _insert_trial(session: Session, fields: dict[str, Any]) -> tuple[ControllerTrial, list[Any] | None]:
    """Insert a trial idempotently and count it on its robot.

    One conditional INSERT (``ON CONFLICT DO NOTHING``) and one UPDATE of the robot on the fast path; only
    a collision reads the stored row. The caller holds the lock that serialises posts on this robot (the
    claim row, or the robot row), so a collision is a retry, a conflict or a taken index, never a race.

    Returns:
        ``(row, morphology)``: ``morphology`` is the robot's when the trial is new, ``None`` when the
        same trial was already stored (``row`` is then the stored one).

    Raises:
        IdempotencyConflict, TrialIndexTaken.
    """
    new_id = repository.insert_trial_if_new(session, fields)
    if new_id is None:
        return _match_stored(repository.find_trial(session, fields["trial_id"]), fields), None
    morphology = repository.count_trial(session, fields["robot_id"], fields["reward"])
    return ControllerTrial(id=new_id, **fields), morphology


#: Fields a retry must repeat exactly (the idempotency payload).
_COMPARED = ("robot_id", "index", "controller", "reward", "phase", "provenance", "metrics", "wall_s")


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
        campaign = repository.get_campaign(session, robot.campaign_id)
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
        session.execute(
            update(Wafer)
            .where(Wafer.id == robot.wafer_id, Wafer.status == WaferStatus.FABRICATED.value)
            .values(status=WaferStatus.TESTING.value)
            .execution_options(synchronize_session=False)
        )
        repository.touch_worker(session, name=worker, token_id=principal.token_id, now=now)
        session.flush()
        repository.add_event(
            session,
            campaign_id=robot.campaign_id,
            kind="robot_claimed",
            at=now,
            actor=principal.actor,
            robot_id=robot.id,
            wafer_id=robot.wafer_id,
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
        claim.extend(now, repository.get_campaign(session, claim.campaign_id).lease_s)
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
            "controller": check_controller(
                _controller_space(ctx, session, claim.campaign_id), body.controller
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
            row, morphology = _match_stored(ended_retry, fields), None
        else:
            row, morphology = _insert_trial(session, fields)
        if morphology is None:
            return views.trial_public(row, row.robot.morphology), False
        return views.trial_public(row, morphology), True

    return ctx.db.write(write)


def complete_claim(
    ctx: ServiceContext, principal: Principal, claim_id: int, body: ClaimComplete
) -> RobotPublic:
    """Close a claim and its robot in one transaction; the robot's best reward becomes final.

    When this was the wafer's last unfinished robot, the wafer completes and the next wafer is proposed.

    Raises:
        ClaimNotFound, NotClaimOwner, ClaimNotActive, StaleEpoch, LeaseExpired, NoTrials.
    """

    def write(session: Session) -> tuple[RobotPublic, int | None]:
        now = ctx.clock.now()
        claim = _fenced(session, principal, claim_id, body.epoch, now)
        robot = repository.get_robot(session, claim.robot_id, lock=True)
        trials = repository.robot_trials(session, robot.id)
        if not trials:
            raise NoTrials(f"robot {robot.id} has no trial; release the claim instead")
        robot.best_reward, robot.best_trial_id, robot.best_reward_any = repository.best_of_trials(trials)
        robot.finish(now)
        claim.complete(now)
        repository.add_event(
            session,
            campaign_id=robot.campaign_id,
            kind="robot_done",
            at=now,
            actor=principal.actor,
            robot_id=robot.id,
            wafer_id=robot.wafer_id,
            claim_id=claim.id,
            best_reward=robot.best_reward,
            n_trials=len(trials),
        )
        session.flush()
        plan = campaigns.after_wafer_terminal(session, robot.wafer_id, now, principal.actor)
        return views.robot_public(robot), plan

    robot, plan = ctx.db.write(write)
    campaigns.plan_quietly(ctx, plan)
    return robot


def release_claim(
    ctx: ServiceContext, principal: Principal, claim_id: int, body: ClaimRelease
) -> RobotPublic:
    """Give a robot back (ready again, attempt refunded), or mark it failed with ``failed=True``.

    Raises:
        ClaimNotFound, NotClaimOwner, ClaimNotActive, StaleEpoch, LeaseExpired.
    """

    def write(session: Session) -> tuple[RobotPublic, int | None]:
        now = ctx.clock.now()
        claim = _fenced(session, principal, claim_id, body.epoch, now)
        robot = repository.get_robot(session, claim.robot_id, lock=True)
        claim.release(now, body.reason)
        plan = None
        if body.failed:
            robot.fail(now)
            session.flush()
            plan = campaigns.after_wafer_terminal(session, robot.wafer_id, now, principal.actor)
        else:
            robot.release(now)
        repository.add_event(
            session,
            campaign_id=robot.campaign_id,
            kind="robot_failed" if body.failed else "robot_released",
            at=now,
            actor=principal.actor,
            robot_id=robot.id,
            wafer_id=robot.wafer_id,
            claim_id=claim.id,
            reason=body.reason,
        )
        return views.robot_public(robot), plan

    robot, plan = ctx.db.write(write)
    campaigns.plan_quietly(ctx, plan)
    return robot


# ----------------------------------------------------------------------------- the reaper


def _reap_one(ctx: ServiceContext, session: Session, *, claim_id: int) -> tuple[bool, int | None]:
    now = ctx.clock.now()
    if not repository.expire_claim_if_lapsed(session, claim_id=claim_id, now=now):
        return False, None
    claim = repository.get_claim(session, claim_id)
    session.refresh(claim)
    robot = repository.get_robot(session, claim.robot_id, lock=True)
    campaign = repository.get_campaign(session, claim.campaign_id)
    target = robot.requeue(now, max_attempts=campaign.max_attempts)
    repository.add_event(
        session,
        campaign_id=robot.campaign_id,
        kind="claim_expired",
        at=now,
        actor=campaigns.SYSTEM_ACTOR,
        robot_id=robot.id,
        wafer_id=robot.wafer_id,
        claim_id=claim_id,
        epoch=claim.epoch,
        attempts=robot.attempts,
        requeued_as=target.value,
    )
    if target != RobotStatus.NEEDS_ATTENTION:
        return True, None
    session.flush()
    return True, campaigns.after_wafer_terminal(session, robot.wafer_id, now, campaigns.SYSTEM_ACTOR)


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
        done, plan = ctx.db.write(functools.partial(_reap_one, ctx, claim_id=claim_id))
        reaped += int(done)
        campaigns.plan_quietly(ctx, plan)
    return reaped


# ----------------------------------------------------------------------------- robots


def robot_public(session: Session, robot_id: int) -> RobotPublic:
    """One robot.

    Raises:
        RobotNotFound: if there is no such robot.
    """
    return views.robot_public(repository.get_robot(session, robot_id))


def robot_trials(session: Session, robot_id: int) -> TrialsPage:
    """Every trial of a robot, by index (a robot has at most a few thousand)."""
    robot = repository.get_robot(session, robot_id)
    items = [views.trial_public(t, robot.morphology) for t in repository.robot_trials(session, robot_id)]
    return TrialsPage(items=items, next_cursor=None)


def campaign_trials(session: Session, campaign_id: int, *, after: int, limit: int) -> TrialsPage:
    """One page of the campaign's trials with id above ``after``, in id order.

    ``next_cursor`` is the last returned id (``after`` itself when the page is empty), so a worker
    polling for its siblings' new trials passes it back as ``after``; a page shorter than ``limit``
    means it has caught up.
    """
    repository.get_campaign(session, campaign_id)
    rows = repository.campaign_trials(session, campaign_id, after=after, limit=limit)
    items = [views.trial_public(t, m) for t, m in rows]
    return TrialsPage(items=items, next_cursor=items[-1].id if items else after)


def record_manual_trial(
    ctx: ServiceContext, principal: Principal, robot_id: int, body: ManualTrial
) -> tuple[TrialPublic, bool]:
    """Store a trial that staff ran by hand on a real test stand (provenance ``real``).

    It takes the robot's next index. On a done robot the best reward is recomputed (the wafer's
    proposal, if already made, is not redone).

    Returns:
        ``(trial, created)``.

    Raises:
        RobotNotFound, RobotNotTestable, ControllerOutOfSpace, IdempotencyConflict.
    """
    trial_id = body.trial_id or uuid.uuid4()

    def write(session: Session) -> tuple[TrialPublic, bool]:
        now = ctx.clock.now()
        robot = repository.get_robot(session, robot_id, lock=True)
        controller = check_controller(_controller_space(ctx, session, robot.campaign_id), body.controller)
        provenance = {
            "kind": "real",
            "config_hash": None,
            "station": body.station or None,
            "operator": body.operator,
        }
        fields = {
            "trial_id": trial_id,
            "robot_id": robot.id,
            "campaign_id": robot.campaign_id,
            "claim_id": None,
            "controller": controller,
            "reward": float(body.reward),
            "phase": body.phase.value,
            "provenance_kind": "real",
            "provenance": provenance,
            "metrics": {k: float(v) for k, v in body.metrics.items()},
            "wall_s": 0.0,
            "worker": principal.name,
            "notes": body.notes,
            "created_at": now,
        }
        stored = repository.find_trial(session, trial_id)
        if stored is not None:
            fields["index"] = stored.index
            row = _match_stored(stored, fields)
            return views.trial_public(row, robot.morphology), False
        if robot.status in (RobotStatus.AWAITING_FABRICATION, RobotStatus.DEFECTIVE):
            raise RobotNotTestable(f"robot {robot.id} is {robot.status}; it cannot be tested")
        if robot.status == RobotStatus.CLAIMED:
            raise RobotNotTestable(f"robot {robot.id} is claimed by {robot.claimed_by}; wait or release it")
        fields["index"] = repository.next_trial_index(session, robot.id)
        row, morphology = _insert_trial(session, fields)
        created = morphology is not None
        if created:
            if robot.status == RobotStatus.DONE:
                session.flush()
                robot.best_reward, robot.best_trial_id, robot.best_reward_any = repository.best_of_trials(
                    repository.robot_trials(session, robot.id)
                )
            repository.add_event(
                session,
                campaign_id=robot.campaign_id,
                kind="trial_manual",
                at=now,
                actor=principal.actor,
                robot_id=robot.id,
                trial_id=str(trial_id),
                reward=float(body.reward),
            )
        session.flush()
        return views.trial_public(row, robot.morphology), created

    return ctx.db.write(write)
