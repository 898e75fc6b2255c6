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
import logging
import math
from collections.abc import Sequence
from datetime import datetime, timedelta
from typing import NamedTuple, TypeVar

from sqlalchemy.exc import DBAPIError, IntegrityError, InterfaceError, OperationalError
from sqlalchemy.orm import Session

from service import repository, trials, views, wafers
from service.auth import SYSTEM_ACTOR, Principal
from service.context import ServiceContext
from service.errors import (
    ClaimCapReached,
    ClaimNotActive,
    ClaimRequestEnded,
    ClaimThrottled,
    EvaluatorNotAdmitted,
    FabloopError,
    LeaseExpired,
    NoPhysicalTrials,
    NotClaimOwner,
    NoTrials,
    OverrideRequired,
    StaleEpoch,
)
from service.models import Campaign, Claim, ControllerTrial, Robot
from service.repository import ClaimFence
from service.schemas import (
    PROVENANCE_OF,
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
    fidelity_of,
)

log = logging.getLogger(__name__)

# ----------------------------------------------------------------------------- helpers

#: A claim as a fenced write sees it: the ORM row, or the fencing fields a trial post reads.
_C = TypeVar("_C", Claim, ClaimFence)


def _fenced_or_repeat(
    session: Session, principal: Principal, claim_id: int, epoch: int, now: datetime, ended: ClaimStatus
) -> Claim:
    """Lock the claim and check ownership, state, epoch and lease, in that order; but a claim already
    ended as ``ended`` at ``epoch`` is returned as it is: the owner repeating a complete or a release
    whose answer it lost (docs/reliability.md §1)."""
    claim = repository.get(session, Claim, claim_id, lock=True)
    action = "complete" if ended == ClaimStatus.COMPLETED else "release"
    _check_owner(session, claim, principal, action, now)
    if claim.status == ended.value and claim.epoch == epoch:
        return claim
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


def _check_owner(
    session: Session, claim: Claim | ClaimFence, principal: Principal, action: str, now: datetime
) -> None:
    """A worker acts on its own claims only; an admin on another token's claim only with a stated
    reason (``Principal.override``), recorded as an ``admin_override`` event of the robot in the same
    transaction (so a refused write leaves no event either)."""
    if claim.token_id == principal.token_id:
        return
    if principal.role == Role.WORKER:
        raise NotClaimOwner(f"claim {claim.id} belongs to another worker")
    if principal.role == Role.ADMIN:
        if not principal.override:
            raise OverrideRequired(
                f"claim {claim.id} belongs to worker {claim.worker!r}: an admin acting on it sends the header "
                "X-Fabloop-Override with the reason, which the event log records"
            )
        repository.add_event(
            session,
            campaign_id=claim.campaign_id,
            kind="admin_override",
            at=now,
            actor=principal.actor,
            robot_id=claim.robot_id,
            claim_id=claim.id,
            worker=claim.worker,
            action=action,
            reason=principal.override,
        )


# ----------------------------------------------------------------------------- claim


def claim_robot(ctx: ServiceContext, principal: Principal, body: ClaimRequest | None) -> ClaimGranted | None:
    """Claim the next ready robot for the calling worker (one write transaction).

    With a ``request_id``, the request is idempotent per token: a repeat (the worker lost the answer)
    gets the grant of the claim the first one made while that claim's lease holds, and makes no second
    claim. Two repeats racing on two replicas meet at the UNIQUE (token, request id); the loser is run
    again and finds the winner's claim.

    Returns:
        The grant, or ``None`` when no robot is ready (the route answers 204).

    Raises:
        ClaimRequestEnded: a repeat whose claim has ended since (lapsed, completed or released).
        EvaluatorNotAdmitted: ``campaign_id`` names an active campaign that does not admit the worker's
            ``evaluator`` (without ``campaign_id``, such campaigns are skipped).
        WorkerNameTaken: ``worker_name`` belongs to another live token.
        ClaimCapReached: the token already holds ``max_active_claims`` active claims (429).
        ClaimThrottled: the token abandoned many claims lately (:func:`_check_abandons`, 429).
    """
    body = body or ClaimRequest()
    worker = body.worker_name or principal.name

    def write(session: Session) -> ClaimGranted | None:
        now = ctx.clock.now()
        if body.request_id is not None:
            earlier = repository.claim_of_request(
                session, token_id=principal.token_id, request_id=body.request_id
            )
            if earlier is not None:
                return _repeated_grant(session, earlier, now, cap=ctx.settings.max_active_claims)
        repository.touch_worker(session, name=worker, token_id=principal.token_id, now=now)
        cap = ctx.settings.max_active_claims
        limit = ctx.settings.claim_abandon_limit
        held, abandoned, latest = repository.claims_of_token(
            session,
            principal.token_id,
            abandoned_since=now - timedelta(seconds=ctx.settings.claim_abandon_window_s)
            if limit > 0
            else None,
        )
        if held >= cap:
            raise ClaimCapReached(
                f"this token holds {held} active claims, the server's cap (FABLOOP_MAX_ACTIVE_CLAIMS = {cap}); "
                "finish or release one first",
                detail={"active_claims": held, "max_active_claims": cap},
            )
        _check_abandons(ctx, held=held, abandoned=abandoned, latest=latest, now=now)
        simulated = fidelity_of(PROVENANCE_OF[body.evaluator]) == "simulated"
        admitting = repository.active_campaigns_admitting(session, body.evaluator, simulated=simulated)
        kinds = admitting.kinds
        if body.campaign_id in admitting.unfinishable:
            raise EvaluatorNotAdmitted(
                f"campaign {body.campaign_id} counts physical trials only and has no sim pass: a "
                f"{body.evaluator!r} worker's trials could never complete its robots (run it at a stand, "
                "or give the campaign a sim pass when it is created)",
                detail={
                    "evaluator": body.evaluator,
                    "evaluators": kinds[body.campaign_id],
                    "results_fidelity": "physical",
                    "sim_trials_per_robot": 0,
                },
            )
        if body.campaign_id in kinds and body.campaign_id not in admitting.ids:
            raise EvaluatorNotAdmitted(
                f"campaign {body.campaign_id} admits {', '.join(kinds[body.campaign_id])} evaluators, "
                f"not this worker's {body.evaluator!r}",
                detail={"evaluator": body.evaluator, "evaluators": kinds[body.campaign_id]},
            )
        found = repository.claim_next_robot(
            session,
            campaign_ids=admitting.ids,
            campaign_id=body.campaign_id,
            exclude=body.exclude_robot_ids,
            sim_pass_campaigns=admitting.sim_pass,
            simulated=simulated,
        )
        if found is None:
            return None
        robot, wafer, campaign = found
        # A sim worker on a campaign with a sim pass runs the robot's sim pass (docs/runbook.md).
        sim_pass = simulated and campaign.sim_trials_per_robot > 0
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
            request_id=body.request_id if principal.token_id is not None else None,
            sim_pass=sim_pass,
        )
        session.add(claim)
        if wafer.status == WaferStatus.FABRICATED.value:
            wafer.start_testing()  # its first claim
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
            evaluator=body.evaluator,
            **({"sim_pass": True} if sim_pass else {}),
        )
        return _grant(session, claim, robot, campaign, cap=cap)

    try:
        return ctx.db.write(write)
    except IntegrityError:
        if body.request_id is None:
            raise
        return ctx.db.write(write)  # a racing repeat committed first: its claim is found now


def _check_abandons(
    ctx: ServiceContext, *, held: int, abandoned: int, latest: datetime | None, now: datetime
) -> None:
    """Throttle a token that claims and gives back (docs/reliability.md §5).

    Once a token has abandoned ``claim_abandon_limit`` claims (released without a trial, or let lapse)
    within ``claim_abandon_window_s``, it may claim again only ``claim_throttle_base_s`` after its latest
    abandon, doubled for each abandon beyond the limit (capped at ``claim_throttle_max_s``), and only
    while it holds no other claim. So a token that lets every lease lapse burns at most the limit's
    attempts quickly, then one per growing wait; its other requests (heartbeats, trials, completes) go
    on. The count is read from the claims table, so it holds across replicas and restarts.

    Raises:
        ClaimThrottled: 429 with ``retry_after_s``.
    """
    settings = ctx.settings
    limit = settings.claim_abandon_limit
    if limit <= 0:
        return
    window = settings.claim_abandon_window_s
    if abandoned < limit or latest is None:
        return
    wait_s = min(
        settings.claim_throttle_max_s, settings.claim_throttle_base_s * 2 ** min(abandoned - limit, 32)
    )
    left_s = (latest + timedelta(seconds=wait_s) - now).total_seconds()
    if left_s <= 0 and held == 0:
        return
    retry = max(1, math.ceil(left_s if left_s > 0 else settings.claim_throttle_base_s))
    then = f"it may claim again in {retry} s" if left_s > 0 else "it finishes the claim it holds first"
    raise ClaimThrottled(
        f"this token abandoned {abandoned} claims in the last {window:g} s (released without a trial or "
        f"let lapse; FABLOOP_CLAIM_ABANDON_LIMIT = {limit}): {then}, and holds one robot at a time",
        detail={
            "abandoned_claims": abandoned,
            "window_s": window,
            "claim_abandon_limit": limit,
            "active_claims": held,
            "retry_after_s": retry,
        },
        retry_after_s=retry,
    )


def _grant(session: Session, claim: Claim, robot: Robot, campaign: Campaign, *, cap: int) -> ClaimGranted:
    """The answer to a claim (first or repeated): the lease, the robot, its campaign, its trials, and
    the token's cap on active claims."""
    # A fresh robot (most claims) has no trials to send: no query. The robot row is locked by the claim,
    # so no trial can be added between this read of its count and the commit.
    rows = repository.robot_trials(session, robot.id) if robot.n_trials else []
    trials = [views.trial_public(t, robot.morphology) for t in rows]
    return ClaimGranted(
        claim_id=claim.id,
        epoch=claim.epoch,
        lease_expires_at=claim.lease_expires_at,
        lease_s=campaign.lease_s,
        heartbeat_s=campaign.lease_s / 3,
        robot=views.robot_public(robot),
        campaign=views.campaign_settings(campaign),
        trials=trials,
        max_active_claims=cap,
        campaign_name=campaign.name,
        wafer_index=robot.wafer.index,
        sim_pass=claim.sim_pass,
    )


def _repeated_grant(session: Session, claim: Claim, now: datetime, *, cap: int) -> ClaimGranted:
    """The grant of a repeated claim request, while the claim it made is active and within its lease.

    Raises:
        ClaimRequestEnded: the claim has ended, or its lease lapsed (the reaper will re-queue it).
    """
    if claim.status != ClaimStatus.ACTIVE.value or now >= claim.lease_expires_at:
        state = claim.status if claim.status != ClaimStatus.ACTIVE.value else "lapsed"
        raise ClaimRequestEnded(
            f"this request already made claim {claim.id}, which has ended ({state}); "
            "claim again with a new request_id",
            detail={"claim_id": claim.id, "status": state},
        )
    robot = repository.get(session, Robot, claim.robot_id)
    return _grant(session, claim, robot, repository.get(session, Campaign, claim.campaign_id), cap=cap)


def heartbeat(ctx: ServiceContext, principal: Principal, claim_id: int, body: Heartbeat) -> LeaseStatus:
    """Extend a claim's lease by its campaign's ``lease_s`` from now.

    Raises:
        ClaimNotFound, NotClaimOwner, ClaimNotActive, StaleEpoch, LeaseExpired.
    """

    def write(session: Session) -> LeaseStatus:
        now = ctx.clock.now()
        claim = repository.fence_claim(session, claim_id)  # the fencing fields, the row locked
        _check_owner(session, claim, principal, "heartbeat", now)
        _check_live(claim, body.epoch, now)
        lease_s = ctx.campaign_setting(
            ("lease_s", claim.campaign_id), lambda: repository.lease_s(session, claim.campaign_id)
        )
        expires_at = now + timedelta(seconds=lease_s)
        repository.extend_lease(session, claim.id, now=now, expires_at=expires_at)
        if principal.token_id == claim.token_id:  # (an admin's heartbeat is not the worker being seen)
            repository.touch_worker(session, name=claim.worker, token_id=principal.token_id, now=now)
        return LeaseStatus(claim_id=claim.id, epoch=claim.epoch, lease_expires_at=expires_at)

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
        IdempotencyConflict, TrialIndexTaken, TrialIndexOutOfBudget, TrialBudgetSpent (a campaign with
        a sim pass: the robot's trials of this fidelity are spent), EvaluatorNotAdmitted (a provenance
        the campaign's evaluators do not produce).
    """

    def write(session: Session) -> tuple[TrialPublic, bool]:
        now = ctx.clock.now()
        claim = repository.fence_claim(session, claim_id)
        _check_owner(session, claim, principal, "trial", now)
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
            "worker": claim.worker if principal.override is None else principal.actor,
            "notes": "" if principal.override is None else f"admin override: {principal.override}",
            "created_at": now,
        }
        if ended_retry is not None:
            row, morphology = trials.match_stored(ended_retry, fields), None
        else:
            trials.check_provenance(ctx, session, claim.campaign_id, body.provenance.kind)
            trials.check_worker_budget(
                ctx,
                session,
                claim.campaign_id,
                claim.robot_id,
                body.index,
                body.provenance.kind,
                body.trial_id,
            )
            counts = trials.counts(ctx, session, claim.campaign_id, body.provenance.kind)
            row, morphology = trials.insert_trial(session, fields, counts=counts)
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

    A claim granted for a robot's sim pass (``Claim.sim_pass``) ends its pass instead: the claim
    completes and the robot is ready again for its physical pass, its attempt given back
    (``Robot.release``) and its bests left to the stand (event ``sim_pass_done``).

    Raises:
        ClaimNotFound, NotClaimOwner, ClaimNotActive, StaleEpoch, LeaseExpired, NoTrials, NoPhysicalTrials
        (trials, but none of a physical campaign's results fidelity: only physical trials count).

    A repeat by the claim's owner at the same epoch (the worker lost the answer) answers the robot as
    it is, changing nothing.
    """

    def write(session: Session) -> tuple[RobotPublic, bool]:
        now = ctx.clock.now()
        claim = _fenced_or_repeat(session, principal, claim_id, body.epoch, now, ClaimStatus.COMPLETED)
        robot = repository.get(session, Robot, claim.robot_id, lock=True)
        if claim.status == ClaimStatus.COMPLETED.value:
            return views.robot_public(robot), False  # a repeat: the stored outcome
        rows = repository.robot_trials(session, robot.id)
        if not rows:
            raise NoTrials(f"robot {robot.id} has no trial; release the claim instead")
        if claim.sim_pass:
            return _end_sim_pass(session, principal, claim, robot, rows, now), False
        fidelity = trials.results_fidelity(ctx, session, robot.campaign_id)
        best = repository.best_of_trials(rows, fidelity)
        if best[0] is None:
            simulated = sum(1 for t in rows if fidelity_of(t.provenance_kind) == "simulated")
            raise NoPhysicalTrials(
                f"robot {robot.id} has no physical trial ({simulated} simulated); its campaign's results "
                "use physical trials only: release the claim so that a stand tests it",
                detail={"results_fidelity": fidelity, "n_trials": len(rows), "simulated": simulated},
            )
        robot.best_reward, robot.best_trial_id, robot.best_reward_any = best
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

    return ctx.write_then_plan(write)


def _end_sim_pass(
    session: Session,
    principal: Principal,
    claim: Claim,
    robot: Robot,
    rows: Sequence[ControllerTrial],
    now: datetime,
) -> RobotPublic:
    """Complete a sim-pass claim: the robot goes back to ``ready`` for its physical pass (its attempt
    given back, as a graceful release), and the stand's worker starts it from these trials."""
    robot.release(now)
    claim.complete(now)
    simulated = sum(1 for t in rows if fidelity_of(t.provenance_kind) == "simulated")
    repository.add_robot_event(
        session,
        robot,
        "sim_pass_done",
        at=now,
        actor=principal.actor,
        claim_id=claim.id,
        n_simulated=simulated,
    )
    return views.robot_public(robot)


def release_claim(
    ctx: ServiceContext, principal: Principal, claim_id: int, body: ClaimRelease
) -> RobotPublic:
    """Give a robot back (ready again, attempt refunded), mark it failed with ``failed=True``, or give
    it back as a failed evaluation with ``evaluation_failed=True``: one failure counted, and at the
    campaign's ``max_failures``-th the robot goes to ``needs_attention`` (a ``robot_needs_attention``
    event with the reason) instead of being offered again.

    A repeat by the claim's owner at the same epoch answers the robot as it is, changing nothing.

    Raises:
        ClaimNotFound, NotClaimOwner, ClaimNotActive, StaleEpoch, LeaseExpired.
    """

    def write(session: Session) -> tuple[RobotPublic, bool]:
        now = ctx.clock.now()
        claim = _fenced_or_repeat(session, principal, claim_id, body.epoch, now, ClaimStatus.RELEASED)
        robot = repository.get(session, Robot, claim.robot_id, lock=True)
        if claim.status == ClaimStatus.RELEASED.value:
            return views.robot_public(robot), False  # a repeat: the stored outcome
        claim.release(now, body.reason)
        ended = False
        kind, data = ("robot_failed" if body.failed else "robot_released"), {}
        if body.failed:
            robot.fail(now)
        elif body.evaluation_failed:
            budget = repository.get(session, Campaign, claim.campaign_id).max_failures
            target = robot.fail_evaluation(now, max_failures=budget)
            kind = "robot_needs_attention" if target == RobotStatus.NEEDS_ATTENTION else "evaluation_failed"
            data = {"failures": robot.failures, "max_failures": budget}
        else:
            robot.release(now)
        if robot.terminal:
            session.flush()
            ended = wafers.complete_if_finished(session, robot.wafer_id, now, principal.actor)
        repository.add_robot_event(
            session, robot, kind, at=now, actor=principal.actor, claim_id=claim.id, reason=body.reason, **data
        )
        return views.robot_public(robot), ended

    return ctx.write_then_plan(write)


# ----------------------------------------------------------------------------- the reaper


def _reaper_event(
    session: Session, robot: Robot, claim: Claim, kind: str, now: datetime, **data: object
) -> None:
    """Record what the reaper did to ``claim`` in its robot's event log."""
    repository.add_robot_event(
        session, robot, kind, at=now, actor=SYSTEM_ACTOR, claim_id=claim.id, epoch=claim.epoch, **data
    )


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
    _reaper_event(
        session, robot, claim, "claim_expired", now, attempts=robot.attempts, requeued_as=target.value
    )
    if target != RobotStatus.NEEDS_ATTENTION:
        return True, False
    session.flush()
    return True, wafers.complete_if_finished(session, robot.wafer_id, now, SYSTEM_ACTOR)


#: Longest quarantine reason kept (the claim's ``end_reason`` and the event's ``reason``).
_REASON_MAX = 500


class ReapPass(NamedTuple):
    """What one reaper pass did."""

    #: Claims expired and their robots re-queued.
    reaped: int
    #: Claims whose reap raised (each logged); the pass went on with the next one.
    failed: int
    #: Of those, the claims ended by a ``claim_quarantined`` event (never tried again).
    quarantined: int


def _failure_reason(exc: Exception) -> str:
    """A one-line reason for a failed reap: the domain message, or the driver's (never the SQL)."""
    if isinstance(exc, FabloopError):
        text = exc.message
    elif isinstance(exc, DBAPIError):
        text = f"{type(exc.orig).__name__}: {exc.orig}"
    else:
        text = f"{type(exc).__name__}: {exc}"
    return " ".join(text.split())[:_REASON_MAX]


def _quarantine_one(ctx: ServiceContext, session: Session, *, claim_id: int, reason: str) -> bool:
    """End a lapsed claim the reaper cannot reap, leaving its robot as it is, with its reason as an event.

    Returns:
        Whether this call ended it (False if it is no longer active and lapsed).
    """
    now = ctx.clock.now()
    if not repository.expire_claim_if_lapsed(
        session, claim_id=claim_id, now=now, reason=f"quarantined: {reason}"[:_REASON_MAX]
    ):
        return False
    claim = repository.get(session, Claim, claim_id)
    robot = repository.get(session, Robot, claim.robot_id)
    _reaper_event(session, robot, claim, "claim_quarantined", now, robot_status=robot.status, reason=reason)
    return True


def _quarantine(ctx: ServiceContext, claim_id: int, exc: Exception) -> bool:
    """Log a failed reap and quarantine its claim (its own transaction); returns whether it was."""
    reason = _failure_reason(exc)
    if isinstance(exc, (OperationalError, InterfaceError)):
        # The database failed, not this claim (``db.write`` already retried deadlocks and serialization
        # failures): keep the claim for the next pass.
        log.warning("reaping claim %d failed, retried next pass: %s", claim_id, reason)
        return False
    # A traceback for a bug; a domain or database error says all in its reason (a DBAPIError's text
    # would log the SQL and its bound values).
    log.error(
        "reaping claim %d failed; quarantining it: %s",
        claim_id,
        reason,
        exc_info=not isinstance(exc, (FabloopError, DBAPIError)),
    )
    try:
        return ctx.db.write(functools.partial(_quarantine_one, ctx, claim_id=claim_id, reason=reason))
    except Exception as again:  # the pass goes on; the next pass tries this claim again
        log.error("quarantining claim %d failed: %s", claim_id, _failure_reason(again))
        return False


def reap_pass(ctx: ServiceContext, *, limit: int = 500) -> ReapPass:
    """Re-queue every claim whose lease lapsed (one short transaction and one conditional UPDATE each).

    A robot goes back to ``ready`` until it has had ``max_attempts`` claims, then to
    ``needs_attention``. Safe to run on several replicas at once: each claim is reaped once.

    A claim whose reap fails is isolated: its transaction is rolled back, the failure is logged and
    counted, and the pass goes on with the next claim. A claim that cannot be reaped (its robot is not
    ``claimed``, say, as an import can leave it) is quarantined in a transaction of its own: it ends as
    ``expired`` with ``end_reason`` ``quarantined: <reason>`` and a ``claim_quarantined`` event naming
    the reason and the robot's status; the robot is left as it is for staff. A failure of the database
    itself (connection lost) quarantines nothing; that claim is tried again at the next pass.
    """
    now = ctx.clock.now()
    ids = ctx.db.read(lambda s: repository.expired_claim_ids(s, now=now, limit=limit))
    reaped = failed = quarantined = 0
    for claim_id in ids:
        try:
            done, ended = ctx.db.write(functools.partial(_reap_one, ctx, claim_id=claim_id))
        except Exception as exc:  # isolate it: the other claims are still reaped
            failed += 1
            quarantined += int(_quarantine(ctx, claim_id, exc))
            continue
        reaped += int(done)
        if ended:
            ctx.wake_planner()
    return ReapPass(reaped=reaped, failed=failed, quarantined=quarantined)


def reap_expired(ctx: ServiceContext, *, limit: int = 500) -> int:
    """:func:`reap_pass`, returning how many claims it reaped."""
    return reap_pass(ctx, limit=limit).reaped
