"""Staff actions of the campaign page: read the form fields as typed, then call the service's use cases.

Nothing here decides what is allowed: ordering, fabrication, cancellation and manual trials are
``service.wafers`` / ``service.campaigns`` / ``service.robots`` calls, whose errors (an illegal transition, an unknown slot,
a controller outside its space...) reach the page as their own messages. This module only turns
``"1, 3"`` into ``[1, 3]`` and says clearly when it cannot.
"""

from __future__ import annotations

import math
import re
from typing import Any, TypeVar

from pydantic import BaseModel, ValidationError

from service import campaigns, repository, robots, wafers
from service.context import ServiceContext
from service.dashboard.errors import FormInvalid
from service.dashboard.schemas import (
    ActionResult,
    CancelCampaignForm,
    CancelWaferForm,
    FabricationForm,
    ManualTrialForm,
    OrderForm,
)
from service.dashboard.sessions import DashboardUser
from service.models import Campaign, Robot
from service.schemas import FabricationReport, ManualTrial, TrialPhase, WaferCancel, WaferOrder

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


def order(ctx: ServiceContext, user: DashboardUser, wafer_id: int, form: OrderForm) -> ActionResult:
    """Place the order of a proposed wafer."""
    wafer = wafers.order_wafer(ctx, wafer_id, _build(WaferOrder, notes=form.notes), user.require_staff())
    return ActionResult(message=f"Wafer {wafer.index} ordered.")


def fabricated(
    ctx: ServiceContext, user: DashboardUser, wafer_id: int, form: FabricationForm
) -> ActionResult:
    """Record the arrival of an ordered wafer with its defective slots."""
    report = _build(FabricationReport, defective_slots=parse_slots(form.defective_slots), notes=form.notes)
    wafer = wafers.record_fabrication(ctx, wafer_id, report, user.require_staff())
    bad = report.defective_slots
    tail = (
        f"; defective: slot{'s' if len(bad) > 1 else ''} {', '.join(map(str, bad))}" if bad else "; all good"
    )
    return ActionResult(message=f"Wafer {wafer.index} recorded as fabricated{tail}.")


def cancel_wafer(
    ctx: ServiceContext, user: DashboardUser, wafer_id: int, form: CancelWaferForm
) -> ActionResult:
    """Cancel a wafer that is not complete."""
    wafer = wafers.cancel_wafer(ctx, wafer_id, _build(WaferCancel, reason=form.reason), user.require_staff())
    return ActionResult(
        message=f"Wafer {wafer.index} cancelled; the next wafer will be proposed from the data so far."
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
    ctx: ServiceContext, user: DashboardUser, robot_id: int, form: ManualTrialForm
) -> ActionResult:
    """Enter a trial run by hand on a real stand; a blank controller reuses the robot's best one."""
    principal = user.require_staff()
    reward = parse_number(form.reward, "reward")
    if not form.operator.strip():
        raise FormInvalid("operator: enter who ran the trial")
    controller = parse_numbers(form.controller, "controller")
    if not controller:
        controller = ctx.db.read(lambda s: _best_controller(s, robot_id))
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
        message=f"Trial {trial.index} of robot {robot_id} recorded (reward {trial.reward:g})."
    )


def _best_controller(session: Any, robot_id: int) -> list[float]:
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
        f"controller: robot {robot_id} has no trial to reuse; enter {len(campaign.controller_space)} numbers ({names})"
    )
