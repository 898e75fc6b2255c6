"""Staff actions of the campaign page: read the form fields as typed, then call the service's use cases.

The service decides what is allowed: ordering, fabrication and its correction, cancellation, returning a
robot to service, marking it broken and manual trials are ``service.wafers`` / ``service.campaigns`` /
``service.robots`` calls, whose errors (an unknown slot, a controller outside its space...) reach the
page as their own messages. This module turns ``"1, 3"`` into ``[1, 3]``, finds the wafer or robot by
the lab's name (wafer index, slot: :mod:`service.dashboard.lab_names`), refuses up front, naming it that
way, what :mod:`service.dashboard.todo` says the form would not offer, and asks for a confirmation before
an action that spends a wafer (cancelling it, or recording every slot defective).
"""

from __future__ import annotations

import math
import re
from typing import Any, TypeVar

from pydantic import BaseModel, ValidationError

from service import campaigns, repository, robots, wafers
from service.context import ServiceContext
from service.dashboard import todo
from service.dashboard.errors import ConfirmRequired, FormInvalid
from service.dashboard.lab_names import RobotAt, WaferAt, robot_at, wafer_at
from service.dashboard.schemas import (
    ActionResult,
    AmendFabricationForm,
    CancelCampaignForm,
    CancelWaferForm,
    FabricationForm,
    ManualTrialForm,
    OrderForm,
    RobotReasonForm,
)
from service.dashboard.sessions import DashboardUser
from service.errors import CampaignClosed, InvalidTransition, SlotOutOfRange
from service.models import Campaign, Robot
from service.schemas import (
    CampaignStatus,
    FabricationAmend,
    FabricationReport,
    ManualTrial,
    RobotBroken,
    RobotReturn,
    TrialPhase,
    WaferCancel,
    WaferOrder,
)

M = TypeVar("M", bound=BaseModel)
_SPLIT = re.compile(r"[,;\s]+")


def _build(model: type[M], **fields: Any) -> M:
    """Validate a service request model, turning the first error into one readable sentence."""
    try:
        return model(**fields)
    except ValidationError as exc:
        err = exc.errors()[0]
        where = ".".join(str(p) for p in err.get("loc", ())) or "input"
        raise FormInvalid(f"{where.replace('_', ' ')}: {err.get('msg', 'invalid')}") from None


def parse_slots(text: str) -> list[int]:
    """``"1, 3"`` → ``[1, 3]``; blank → ``[]``.

    Raises:
        FormInvalid: for anything but whole numbers ≥ 0, or a repeated slot.
    """
    items = [t for t in _SPLIT.split(text.strip()) if t]
    slots = []
    for item in items:
        if not item.isdigit():
            raise FormInvalid(
                f"defective slots must be whole numbers separated by commas (e.g. '0, 3'); {item[:20]!r} is not"
            )
        slots.append(int(item))
    if len(set(slots)) != len(slots):
        raise FormInvalid("defective slots: a slot is listed twice")
    return slots


def parse_number(text: str, what: str) -> float:
    """A finite number typed in a form.

    Raises:
        FormInvalid: if ``text`` is blank, not a number, or not finite.
    """
    text = text.strip()
    if not text:
        raise FormInvalid(f"{what}: enter a number")
    try:
        value = float(text)
    except ValueError:
        raise FormInvalid(f"{what}: {text[:30]!r} is not a number") from None
    if not math.isfinite(value):
        raise FormInvalid(f"{what}: must be a finite number")
    return value


def parse_numbers(text: str, what: str) -> list[float]:
    """Numbers separated by commas, semicolons or spaces.

    Raises:
        FormInvalid: if one of them is not a finite number.
    """
    return [parse_number(t, f"{what} value {k + 1}") for k, t in enumerate(_SPLIT.split(text.strip())) if t]


def _slot_list(slots: list[int]) -> str:
    return f"slot{'s' if len(slots) > 1 else ''} {', '.join(map(str, slots))}"


def _wafer(ctx: ServiceContext, campaign_id: int, index: int, allowed: frozenset[str], what: str) -> WaferAt:
    """The wafer by its index, if its campaign is active and its state in ``allowed``.

    Raises:
        CampaignNotFound, WaferNotFound, CampaignClosed, InvalidTransition.
    """
    wafer = ctx.db.read(lambda s: wafer_at(s, campaign_id, index))
    if wafer.campaign_status != CampaignStatus.ACTIVE.value:
        raise CampaignClosed(f"campaign {wafer.campaign_name!r} is {wafer.campaign_status}")
    if wafer.status not in allowed:
        raise InvalidTransition(
            f"{wafer.label} is {wafer.status}; it can be {what} only when {' or '.join(sorted(allowed))}",
            detail={"wafer_index": wafer.index, "wafer_status": wafer.status},
        )
    return wafer


def _robot(ctx: ServiceContext, campaign_id: int, wafer_index: int, slot: int) -> RobotAt:
    return ctx.db.read(lambda s: robot_at(s, campaign_id, wafer_index, slot))


def _defective(wafer: WaferAt, text: str, confirm: bool, verb: str) -> list[int]:
    """The defective slots typed for ``wafer``, checked against its slots; all of them needs ``confirm``.

    Raises:
        FormInvalid, SlotOutOfRange, ConfirmRequired.
    """
    slots = parse_slots(text)
    unknown = sorted(set(slots) - set(wafer.slots))
    if unknown:
        raise SlotOutOfRange(
            f"{wafer.label} has slots {', '.join(map(str, wafer.slots))}; {', '.join(map(str, unknown))} "
            f"{'is' if len(unknown) == 1 else 'are'} not among them",
            detail={"unknown_slots": unknown},
        )
    if wafer.slots and set(slots) == set(wafer.slots) and not confirm:
        raise ConfirmRequired(
            f"Every slot of wafer {wafer.index} defective: {verb} completes wafer {wafer.index} with no "
            "robot to test, spends it, and the next wafer is proposed without it. Tick the confirmation "
            "and submit again if that is right."
        )
    return sorted(slots)


def _reason(text: str, what: str) -> str:
    if not text.strip():
        raise FormInvalid(f"reason: say why {what}")
    return text.strip()


def order(
    ctx: ServiceContext, user: DashboardUser, campaign_id: int, index: int, form: OrderForm
) -> ActionResult:
    """Place the order of a proposed wafer."""
    principal = user.require_staff()
    wafer = _wafer(ctx, campaign_id, index, todo.ORDERABLE, "ordered")
    wafers.order_wafer(
        ctx, wafer.wafer_id, _build(WaferOrder, po=form.po.strip(), notes=form.notes), principal
    )
    return ActionResult(message=f"Wafer {index} ordered. Record its fabrication when it arrives.")


def fabricated(
    ctx: ServiceContext, user: DashboardUser, campaign_id: int, index: int, form: FabricationForm
) -> ActionResult:
    """Record the arrival of an ordered wafer with its defective slots."""
    principal = user.require_staff()
    wafer = _wafer(ctx, campaign_id, index, todo.RECORDABLE, "recorded as fabricated")
    bad = _defective(wafer, form.defective_slots, form.confirm, "recording this")
    report = _build(FabricationReport, defective_slots=bad, notes=form.notes)
    wafers.record_fabrication(ctx, wafer.wafer_id, report, principal)
    tail = f"; defective: {_slot_list(bad)}" if bad else "; all good"
    return ActionResult(message=f"Wafer {index} recorded as fabricated{tail}.")


def amend_fabrication(
    ctx: ServiceContext, user: DashboardUser, campaign_id: int, index: int, form: AmendFabricationForm
) -> ActionResult:
    """Correct which slots of a wafer are defective, while none of its robots has a trial."""
    principal = user.require_staff()
    wafer = _wafer(ctx, campaign_id, index, todo.AMENDABLE, "amended")
    bad = _defective(wafer, form.defective_slots, form.confirm, "this record")
    reason = _reason(form.reason, "the record is corrected")
    body = _build(FabricationAmend, defective_slots=bad, reason=reason)
    wafers.amend_fabrication(ctx, wafer.wafer_id, body, principal)
    now = f"defective: {_slot_list(bad)}" if bad else "all good"
    return ActionResult(message=f"Fabrication record of wafer {index} corrected ({now}).")


def cancel_wafer(
    ctx: ServiceContext, user: DashboardUser, campaign_id: int, index: int, form: CancelWaferForm
) -> ActionResult:
    """Cancel a wafer that is not complete (after a confirmation)."""
    principal = user.require_staff()
    wafer = _wafer(ctx, campaign_id, index, todo.CANCELLABLE, "cancelled")
    if not form.confirm:
        lost = {
            "proposed": "it will not be ordered",
            "ordered": "the order placed with the fab is given up",
        }.get(wafer.status, "its robots not yet tuned are given up (tuned ones are kept)")
        raise ConfirmRequired(
            f"Cancel wafer {index}? {lost[0].upper()}{lost[1:]}, and the next wafer is proposed from the data "
            "so far. Tick the confirmation and submit again if that is right."
        )
    wafers.cancel_wafer(ctx, wafer.wafer_id, _build(WaferCancel, reason=form.reason), principal)
    return ActionResult(
        message=f"Wafer {index} cancelled; the next wafer will be proposed from the data so far."
    )


def return_robot(
    ctx: ServiceContext,
    user: DashboardUser,
    campaign_id: int,
    wafer_index: int,
    slot: int,
    form: RobotReasonForm,
) -> ActionResult:
    """Return a ``needs_attention`` robot to service."""
    principal = user.require_staff()
    robot = _robot(ctx, campaign_id, wafer_index, slot)
    if robot.status != "needs_attention":
        raise InvalidTransition(
            f"{robot.label} is {robot.status.replace('_', ' ')}; only a robot that needs attention can be "
            "returned to service",
            detail={"wafer_index": wafer_index, "slot": slot, "robot_status": robot.status},
            code="robot_not_needs_attention",
        )
    body = _build(RobotReturn, reason=_reason(form.reason, "it can go back into service"))
    robots.return_to_service(ctx, principal, robot.robot_id, body)
    return ActionResult(message=f"Robot {wafer_index}·{slot} is back in service; a worker will pick it up.")


def mark_broken(
    ctx: ServiceContext,
    user: DashboardUser,
    campaign_id: int,
    wafer_index: int,
    slot: int,
    form: RobotReasonForm,
) -> ActionResult:
    """Mark a robot of a wafer under test broken (its trials are kept)."""
    principal = user.require_staff()
    robot = _robot(ctx, campaign_id, wafer_index, slot)
    body = _build(RobotBroken, reason=_reason(form.reason, "it is broken"))
    robots.mark_broken(ctx, principal, robot.robot_id, body)
    return ActionResult(
        message=f"Robot {wafer_index}·{slot} marked broken; its trials are kept and the wafer goes on without it."
    )


def cancel_campaign(
    ctx: ServiceContext, user: DashboardUser, campaign_id: int, form: CancelCampaignForm
) -> ActionResult:
    """Cancel the campaign and its open wafers (the form's box must be ticked)."""
    principal = user.require_staff()
    if not form.confirm:
        raise FormInvalid("tick 'yes, cancel this campaign' to confirm")
    campaign = campaigns.cancel_campaign(ctx, campaign_id, principal)
    return ActionResult(message=f"Campaign {campaign.name!r} cancelled.")


def manual_trial(
    ctx: ServiceContext,
    user: DashboardUser,
    campaign_id: int,
    wafer_index: int,
    slot: int,
    form: ManualTrialForm,
) -> ActionResult:
    """Enter a trial run by hand on a real stand; a blank controller reuses the robot's best one."""
    principal = user.require_staff()
    robot = _robot(ctx, campaign_id, wafer_index, slot)
    robot_id = robot.robot_id
    reward = parse_number(form.reward, "reward")
    if not form.operator.strip():
        raise FormInvalid("operator: enter who ran the trial")
    controller = parse_numbers(form.controller, "controller")
    if not controller:
        controller = ctx.db.read(lambda s: _best_controller(s, robot))
    body = _build(
        ManualTrial,
        controller=controller,
        reward=reward,
        phase=TrialPhase(form.phase),
        operator=form.operator.strip(),
        station=form.station.strip(),
        notes=form.notes,
    )
    trial, _ = robots.record_manual_trial(ctx, principal, robot_id, body)
    return ActionResult(
        message=f"Trial {trial.index} of robot {wafer_index}·{slot} recorded (reward {trial.reward:g} m)."
    )


def _best_controller(session: Any, at: RobotAt) -> list[float]:
    robot_id = at.robot_id
    robot = repository.get(session, Robot, robot_id)
    if robot.best_trial_id is not None:
        trial = repository.find_trial(session, robot.best_trial_id)
        if trial is not None:
            return [float(v) for v in trial.controller]
    trials = repository.robot_trials(session, robot_id)
    if trials:
        return [float(v) for v in max(trials, key=lambda t: (t.reward, -t.index)).controller]
    campaign = repository.get(session, Campaign, robot.campaign_id)
    names = ", ".join(p["name"] for p in campaign.controller_space)
    raise FormInvalid(
        f"controller: {at.label} has no trial to reuse; enter {len(campaign.controller_space)} numbers ({names})"
    )
