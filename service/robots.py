"""Use cases of robots outside the worker protocol: read a robot and its trials, the staff's manual
(real test stand) trials, the staff's return of a ``needs_attention`` robot to service, and the staff's
marking of a robot broken during testing.

A robot's claim-driven transitions (claim, release, finish, requeue) belong to ``service.claims``; its
fabrication and cancellation to ``service.wafers``.
"""

from __future__ import annotations

import uuid

from sqlalchemy.orm import Session

from service import repository, trials, views, wafers
from service.auth import Principal
from service.context import ServiceContext
from service.errors import InvalidTransition, RobotNotTestable, lab_named
from service.models import Campaign, Robot, Wafer
from service.schemas import (
    PAGE_MAX,
    ManualTrial,
    RobotBroken,
    RobotPublic,
    RobotReturn,
    RobotStatus,
    TrialPublic,
    TrialsPage,
    WaferStatus,
    counts_toward_results,
)


def robot_label(session: Session, robot: Robot) -> str:
    """The lab's name of a robot: ``robot at wafer 2 slot 3 of 'hexa-2'`` (what is written on the part)."""
    wafer = repository.get(session, Wafer, robot.wafer_id)
    return f"robot at wafer {wafer.index} slot {robot.slot} of {repository.get(session, Campaign, robot.campaign_id).name!r}"


def robot_public(session: Session, robot_id: int) -> RobotPublic:
    """One robot.

    Raises:
        RobotNotFound: if there is no such robot.
    """
    return views.robot_public(repository.get(session, Robot, robot_id))


def robot_trials(session: Session, robot_id: int, *, start: int = 0, limit: int = PAGE_MAX) -> TrialsPage:
    """One page of a robot's trials by index, from index ``start``.

    ``next_cursor`` is the index to pass as ``start`` for the next page, ``None`` on the last page.

    Raises:
        RobotNotFound: if there is no such robot.
    """
    robot = repository.get(session, Robot, robot_id)
    rows = repository.robot_trials(session, robot_id, start=start, limit=limit + 1)
    items = [views.trial_public(t, robot.morphology) for t in rows[:limit]]
    return TrialsPage(items=items, next_cursor=rows[limit].index if len(rows) > limit else None)


def record_manual_trial(
    ctx: ServiceContext, principal: Principal, robot_id: int, body: ManualTrial
) -> tuple[TrialPublic, bool]:
    """Store a trial that staff ran by hand on a real test stand (provenance ``real``).

    It takes the robot's next index. On a done robot the best reward is recomputed (the wafer's
    proposal, if already made, is not redone).

    Returns:
        ``(trial, created)``.

    Raises:
        RobotNotFound, RobotNotTestable, ControllerOutOfSpace, IdempotencyConflict, EvaluatorNotAdmitted
        (a campaign that admits no physical evaluator).
    """
    trial_id = body.trial_id or uuid.uuid4()

    def write(session: Session) -> tuple[TrialPublic, bool]:
        now = ctx.clock.now()
        robot = repository.get(session, Robot, robot_id, lock=True)
        trials.check_provenance(ctx, session, robot.campaign_id, "real")
        controller = trials.checked_controller(
            trials.controller_space(ctx, session, robot.campaign_id), body.controller
        )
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
            row = trials.match_stored(stored, fields)
            return views.trial_public(row, robot.morphology), False
        if robot.status in (RobotStatus.AWAITING_FABRICATION, RobotStatus.DEFECTIVE):
            raise RobotNotTestable(f"{robot_label(session, robot)} is {robot.status}; it cannot be tested")
        if robot.status == RobotStatus.CLAIMED:
            raise RobotNotTestable(
                f"{robot_label(session, robot)} is claimed by {robot.claimed_by}; wait or release it"
            )
        fields["index"] = repository.next_trial_index(session, robot.id)
        fidelity = trials.results_fidelity(ctx, session, robot.campaign_id)
        row, morphology = trials.insert_trial(session, fields, counts=counts_toward_results("real", fidelity))
        created = morphology is not None
        if created:
            if robot.status == RobotStatus.DONE:
                session.flush()
                robot.best_reward, robot.best_trial_id, robot.best_reward_any = repository.best_of_trials(
                    repository.robot_trials(session, robot.id), fidelity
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


def return_to_service(
    ctx: ServiceContext, principal: Principal, robot_id: int, body: RobotReturn
) -> RobotPublic:
    """Return a ``needs_attention`` robot to ``ready`` with fresh attempt and failure counts, recorded
    as a ``robot_returned`` event with who and why.

    If that robot was the last one its wafer waited for, the wafer had completed and the next wafer was
    proposed without it: as long as that next wafer is not ordered, the proposal is withdrawn and the
    wafer reopens (see :func:`service.wafers.reopen`). Once a later wafer is ordered, the robot's result
    can still be added as a manual trial.

    Raises:
        RobotNotFound, CampaignClosed, InvalidTransition (not ``needs_attention``; code
        ``wafer_not_testing``: a later wafer was ordered without it).
    """

    def write(session: Session) -> RobotPublic:
        now = ctx.clock.now()
        wafer = wafers.lock_for_staff(session, repository.get(session, Robot, robot_id).wafer_id)
        robot = repository.get(session, Robot, robot_id, lock=True)
        label = robot_label(session, robot)
        withdrawn: list[int] = []
        with lab_named(f"robot {robot.id}", label):
            if (
                robot.status == RobotStatus.NEEDS_ATTENTION.value
                and wafer.status == WaferStatus.COMPLETE.value
            ):
                wafers.check_reopenable(
                    session,
                    wafer,
                    what=f"{label} cannot be returned; add its result as a manual trial instead",
                    code="wafer_not_testing",
                )
                withdrawn = wafers.reopen(
                    session, wafer, now, f"{label} was returned to service", principal.actor
                )
            before = {"attempts": robot.attempts, "failures": robot.failures}
            robot.return_to_service(now)
        repository.add_robot_event(
            session,
            robot,
            "robot_returned",
            at=now,
            actor=principal.actor,
            reason=body.reason,
            withdrawn_wafers=withdrawn,
            **before,
        )
        return views.robot_public(robot)

    return ctx.db.write(write)


def mark_broken(ctx: ServiceContext, principal: Principal, robot_id: int, body: RobotBroken) -> RobotPublic:
    """Staff mark a robot of a wafer under test broken: its active claim ends (the worker's next write
    is refused), its trials are kept, it becomes ``failed``, and the wafer's planning goes on without
    it (the wafer completes if this was its last unfinished robot). Recorded as a
    ``robot_marked_broken`` event with who and why.

    Raises:
        RobotNotFound, CampaignClosed, InvalidTransition (code ``robot_not_in_test``: the robot is not
        ready, claimed or ``needs_attention`` on a fabricated or testing wafer).
    """

    def write(session: Session) -> tuple[RobotPublic, bool]:
        now = ctx.clock.now()
        wafer_id = repository.get(session, Robot, robot_id).wafer_id
        wafer = wafers.lock_for_staff(session, wafer_id)
        robot = repository.get(session, Robot, robot_id, lock=True)
        testable = (RobotStatus.READY.value, RobotStatus.CLAIMED.value, RobotStatus.NEEDS_ATTENTION.value)
        in_test = wafer.status in (WaferStatus.FABRICATED.value, WaferStatus.TESTING.value)
        if robot.status not in testable or not in_test:
            raise InvalidTransition(
                f"{robot_label(session, robot)} is {robot.status} "
                f"(wafer {wafer.status}); only a robot of a wafer under test can be marked broken",
                detail={
                    "wafer_index": wafer.index,
                    "slot": robot.slot,
                    "robot_status": robot.status,
                    "wafer_status": wafer.status,
                },
                code="robot_not_in_test",
            )
        before = robot.status
        claim = repository.active_claim_of_robot(session, robot.id)
        if claim is not None:
            claim.release(now, f"marked broken by staff: {body.reason}")
        robot.fail(now)
        repository.add_robot_event(
            session,
            robot,
            "robot_marked_broken",
            at=now,
            actor=principal.actor,
            reason=body.reason,
            status_before=before,
            n_trials=robot.n_trials,
        )
        session.flush()
        ended = wafers.complete_if_finished(session, wafer.id, now, principal.actor)
        return views.robot_public(robot), ended

    return ctx.write_then_plan(write)
