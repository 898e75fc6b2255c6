"""Use cases of wafers: read, order, record fabrication, cancel, and completion (the order sheet is
``service.order_sheet``'s).

This module is the one owner of a wafer's transitions after its proposal (``service.planning`` writes a
proposed wafer): ``proposed → ordered → fabricated → testing → complete``, or ``cancelled``. A claim
moves a fabricated wafer to ``testing`` through :meth:`Wafer.start_testing` in the claim's transaction;
the use case that makes a wafer's last robot terminal (a completion, a failed release, the reaper's
``needs_attention``, an all-defective fabrication) calls :func:`complete_if_finished` in its own
transaction, and then wakes the planner, which proposes the next wafer off the request path.
"""

from __future__ import annotations

from contextlib import AbstractContextManager
from datetime import datetime

from sqlalchemy.orm import Session

from service import repository, views
from service.auth import Principal
from service.context import ServiceContext
from service.errors import CampaignClosed, InvalidTransition, SlotOutOfRange, lab_named
from service.models import Campaign, Wafer
from service.schemas import (
    CampaignStatus,
    FabricationAmend,
    FabricationReport,
    RobotStatus,
    WaferCancel,
    WaferOrder,
    WaferPublic,
    WafersPublic,
    WaferStatus,
)

# ----------------------------------------------------------------------------- reads


def wafer_public(session: Session, wafer_id: int) -> WaferPublic:
    """The wafer with its robots.

    Raises:
        WaferNotFound: if there is no such wafer.
    """
    wafer = repository.get(session, Wafer, wafer_id)
    return views.wafer_public(wafer, repository.robots_of_wafers(session, [wafer.id])[wafer.id])


def list_wafers(session: Session, campaign_id: int) -> WafersPublic:
    """Every wafer of the campaign, by index, with robots.

    Raises:
        CampaignNotFound: if there is no such campaign.
    """
    repository.get(session, Campaign, campaign_id)
    wafers = repository.list_wafers(session, campaign_id)
    robots = repository.robots_of_wafers(session, [w.id for w in wafers])
    return WafersPublic(items=[views.wafer_public(w, robots[w.id]) for w in wafers])


# ----------------------------------------------------------------------------- transitions (caller's transaction)


def lock_for_staff(session: Session, wafer_id: int) -> Wafer:
    """Lock a wafer for a staff action: its campaign first (the planning lock), then the wafer.

    Raises:
        WaferNotFound, CampaignClosed: the wafer's campaign is not active.
    """
    campaign_id = repository.get(session, Wafer, wafer_id).campaign_id
    campaign = repository.get(session, Campaign, campaign_id, lock=True)
    if campaign.status != CampaignStatus.ACTIVE.value:
        raise CampaignClosed(f"campaign {campaign.name!r} is {campaign.status}")
    return repository.get(session, Wafer, wafer_id, lock=True)


def wafer_label(session: Session, wafer: Wafer) -> str:
    """The lab's name of a wafer: ``wafer 2 of 'hexa-2'``."""
    return f"wafer {wafer.index} of {repository.get(session, Campaign, wafer.campaign_id).name!r}"


def _named(session: Session, wafer: Wafer) -> AbstractContextManager[None]:
    """:func:`lab_named` for the wafer's transitions."""
    return lab_named(f"wafer {wafer.id}", wafer_label(session, wafer))


def complete_if_finished(session: Session, wafer_id: int, now: datetime, actor: str) -> bool:
    """Complete the wafer if every robot of it is terminal (the caller's transaction).

    Locks the campaign row first, so concurrent completions of a wafer's last robots serialise and
    exactly one of them sees the wafer finished.

    Returns:
        Whether the wafer completed now (the caller then wakes the planner).
    """
    repository.lock_campaign_of_wafer(session, wafer_id)
    wafer = repository.get(session, Wafer, wafer_id, reload=True)  # as committed, now that the lock is ours
    if wafer.status not in (WaferStatus.FABRICATED.value, WaferStatus.TESTING.value):
        return False
    if repository.unfinished_robot_count(session, wafer_id):
        return False
    wafer.complete(now)
    repository.add_wafer_event(session, wafer, "wafer_completed", at=now, actor=actor)
    return True


def cancel_rows(session: Session, wafer: Wafer, now: datetime, reason: str, actor: str) -> None:
    """Cancel a locked wafer: end its active claims, fail its unfinished robots (caller's transaction)."""
    for claim in repository.active_claims_of_wafer(session, wafer.id):
        claim.release(now, f"wafer cancelled: {reason}" if reason else "wafer cancelled")
    for robot in repository.robots_of_wafers(session, [wafer.id])[wafer.id]:
        if robot.status in (RobotStatus.AWAITING_FABRICATION, RobotStatus.READY, RobotStatus.CLAIMED):
            robot.fail(now)
    wafer.cancel(now, reason)
    repository.add_wafer_event(session, wafer, "wafer_cancelled", at=now, actor=actor, reason=reason)


def check_reopenable(session: Session, wafer: Wafer, *, what: str, code: str) -> None:
    """Refuse to reopen ``wafer`` for a correction once a later wafer was ordered from the data without
    it (a proposed one can still be withdrawn).

    Raises:
        InvalidTransition: with ``code``, naming the ordered wafer.
    """
    settled = (WaferStatus.PROPOSED.value, WaferStatus.CANCELLED.value)
    ordered = [
        w.index
        for w in repository.list_wafers(session, wafer.campaign_id)
        if w.index > wafer.index and w.status not in settled
    ]
    if ordered:
        campaign = repository.get(session, Campaign, wafer.campaign_id)
        raise InvalidTransition(
            f"wafer {ordered[0]} of {campaign.name!r} was already ordered from the data without "
            f"wafer {wafer.index}; {what} is final",
            detail={"wafer_index": wafer.index, "later_wafers": ordered},
            code=code,
        )


def reopen(session: Session, wafer: Wafer, now: datetime, why: str, actor: str) -> list[int]:
    """Reopen a completed wafer for a staff correction (caller's transaction, after
    :func:`check_reopenable`): the later wafers proposed from the data without it are withdrawn
    (cancelled, so they do not count against the budget; the planner proposes again when this wafer
    completes). Returns the withdrawn wafers' indices."""
    withdrawn = []
    for later in repository.list_wafers(session, wafer.campaign_id):
        if later.index > wafer.index and later.status == WaferStatus.PROPOSED.value:
            cancel_rows(session, later, now, f"withdrawn: {why}", actor)
            withdrawn.append(later.index)
    wafer.reopen(tested=repository.wafer_was_claimed(session, wafer.id))
    return withdrawn


# ----------------------------------------------------------------------------- staff actions


def order_wafer(ctx: ServiceContext, wafer_id: int, body: WaferOrder, principal: Principal) -> WaferPublic:
    """Staff place the order of a proposed wafer.

    Raises:
        WaferNotFound, CampaignClosed, InvalidTransition.
    """

    def write(session: Session) -> WaferPublic:
        now = ctx.clock.now()
        wafer = lock_for_staff(session, wafer_id)
        with _named(session, wafer):
            wafer.order(now, body.notes, body.po)
        repository.add_wafer_event(
            session, wafer, "wafer_ordered", at=now, actor=principal.actor, notes=body.notes, po=body.po
        )
        return wafer_public(session, wafer_id)

    return ctx.db.write(write)


def record_fabrication(
    ctx: ServiceContext, wafer_id: int, body: FabricationReport, principal: Principal
) -> WaferPublic:
    """Staff record an ordered wafer's arrival; defective slots are left out of the model.

    A wafer whose every slot is defective completes at once (the planner then proposes the next).

    Raises:
        WaferNotFound, CampaignClosed, InvalidTransition, SlotOutOfRange.
    """

    def write(session: Session) -> tuple[WaferPublic, bool]:
        now = ctx.clock.now()
        wafer = lock_for_staff(session, wafer_id)
        robots = repository.robots_of_wafers(session, [wafer.id])[wafer.id]
        slots = {r.slot for r in robots}
        unknown = sorted(set(body.defective_slots) - slots)
        if unknown:
            raise SlotOutOfRange(
                f"{wafer_label(session, wafer)} has slots {sorted(slots)}; {unknown} are not among them",
                detail={"unknown_slots": unknown},
            )
        with _named(session, wafer):
            wafer.fabricate(now, body.notes)
        for robot in robots:
            robot.fabricate(now, defective=robot.slot in body.defective_slots)
        repository.add_wafer_event(
            session,
            wafer,
            "wafer_fabricated",
            at=now,
            actor=principal.actor,
            defective_slots=body.defective_slots,
        )
        session.flush()
        ended = complete_if_finished(session, wafer.id, now, principal.actor)
        return wafer_public(session, wafer_id), ended

    return ctx.write_then_plan(write)


def amend_fabrication(
    ctx: ServiceContext, wafer_id: int, body: FabricationAmend, principal: Principal
) -> WaferPublic:
    """Staff correct which slots of a wafer are defective, while no robot of it has a trial.

    Each robot's status follows the corrected record (a robot now defective loses its active claim; a
    robot now good becomes ready with fresh counts). A wafer that had completed because every slot was
    recorded defective reopens; the next wafer, if it was already proposed from the data without this
    one, is withdrawn (cancelled, so it does not count against the budget) and proposed again when this
    wafer completes. Recorded as a ``wafer_fabrication_amended`` event with who, why, and the record
    before and after.

    Raises:
        WaferNotFound, CampaignClosed, SlotOutOfRange, InvalidTransition (code ``fabrication_final``: the
        wafer is not fabricated yet, a robot of it has a trial, or a later wafer was ordered).
    """

    def write(session: Session) -> tuple[WaferPublic, bool]:
        now = ctx.clock.now()
        wafer = lock_for_staff(session, wafer_id)
        label = wafer_label(session, wafer)
        amendable = (WaferStatus.FABRICATED.value, WaferStatus.TESTING.value, WaferStatus.COMPLETE.value)
        if wafer.status not in amendable:
            raise InvalidTransition(
                f"{label} is {wafer.status}; only a fabricated wafer's record can be amended",
                detail={"wafer_index": wafer.index, "wafer_status": wafer.status},
                code="fabrication_final",
            )
        robots = repository.robots_of_wafers(session, [wafer.id])[wafer.id]
        slots = {r.slot for r in robots}
        unknown = sorted(set(body.defective_slots) - slots)
        if unknown:
            raise SlotOutOfRange(
                f"{label} has slots {sorted(slots)}; {unknown} are not among them",
                detail={"unknown_slots": unknown},
            )
        tested = sorted(r.slot for r in robots if r.n_trials)
        if tested:
            raise InvalidTransition(
                f"{label} has trials on slots {tested}; its fabrication record is final "
                "(mark a broken robot with POST /api/v1/robots/{id}/broken instead)",
                detail={"wafer_index": wafer.index, "tested_slots": tested},
                code="fabrication_final",
            )
        check_reopenable(session, wafer, what="its fabrication record", code="fabrication_final")
        before = sorted(r.slot for r in robots if r.status == RobotStatus.DEFECTIVE.value)
        revived = [r for r in robots if r.slot in before and r.slot not in body.defective_slots]
        for robot in robots:
            defective = robot.slot in body.defective_slots
            if defective and robot.status == RobotStatus.CLAIMED.value:
                claim = repository.active_claim_of_robot(session, robot.id)
                if claim is not None:
                    claim.release(now, "fabrication record amended: the robot is defective")
            robot.amend_fabrication(now, defective=defective)
        withdrawn: list[int] = []
        if wafer.status == WaferStatus.COMPLETE.value and revived:
            withdrawn = reopen(session, wafer, now, f"{label} was amended", principal.actor)
        repository.add_wafer_event(
            session,
            wafer,
            "wafer_fabrication_amended",
            at=now,
            actor=principal.actor,
            reason=body.reason,
            defective_slots_before=before,
            defective_slots=body.defective_slots,
            withdrawn_wafers=withdrawn,
        )
        session.flush()
        ended = complete_if_finished(session, wafer.id, now, principal.actor)
        return wafer_public(session, wafer_id), ended

    return ctx.write_then_plan(write)


def cancel_wafer(ctx: ServiceContext, wafer_id: int, body: WaferCancel, principal: Principal) -> WaferPublic:
    """Staff cancel a wafer that is not complete; its unfinished robots fail, and the planner proposes
    the next wafer from the data so far (a cancelled wafer does not count against the budget).

    Raises:
        WaferNotFound, CampaignClosed, InvalidTransition.
    """

    def write(session: Session) -> WaferPublic:
        wafer = lock_for_staff(session, wafer_id)
        with _named(session, wafer):
            cancel_rows(session, wafer, ctx.clock.now(), body.reason, principal.actor)
        return wafer_public(session, wafer_id)

    wafer = ctx.db.write(write)
    ctx.wake_planner()
    return wafer
