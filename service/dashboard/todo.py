"""What staff must do next on a campaign, and which wafers and robots each staff action applies to.

The dashboard's one statement of "where a staff action is allowed", following the service's lifecycle
(docs/architecture.md, docs/runbook.md): the campaign page's to-do strip, its forms' choices and its
counters are computed here from the campaign's wafers and robots, and :mod:`service.dashboard.actions`
checks the same rules before it calls the service (which still decides). Wafers are named by index
and robots by wafer index and slot ("robot 0·3"), never by database id.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

from service.schemas import CampaignStatus, RobotStatus, WaferStatus

_W = WaferStatus
_R = RobotStatus

#: Wafer states in which each wafer action is allowed.
ORDERABLE = frozenset({_W.PROPOSED.value})
RECORDABLE = frozenset({_W.ORDERED.value})
CANCELLABLE = frozenset({_W.PROPOSED.value, _W.ORDERED.value, _W.FABRICATED.value, _W.TESTING.value})
#: A wafer whose robots are being tested (a robot of it may be marked broken or returned).
IN_TEST = frozenset({_W.FABRICATED.value, _W.TESTING.value})
#: A wafer whose fabrication record may be amended (while none of its robots has a trial).
AMENDABLE = frozenset({_W.FABRICATED.value, _W.TESTING.value, _W.COMPLETE.value})
#: Later wafers that leave an earlier wafer's record open to amendment (not yet ordered).
UNORDERED = frozenset({_W.PROPOSED.value, _W.CANCELLED.value})
#: Robot states that may be marked broken (on a wafer under test).
BREAKABLE = frozenset({_R.READY.value, _R.CLAIMED.value, _R.NEEDS_ATTENTION.value})
#: Robot states a manual trial may be entered for (the service refuses the others).
TESTABLE = frozenset({_R.READY.value, _R.DONE.value, _R.FAILED.value, _R.NEEDS_ATTENTION.value})
#: Robot states that are or will be tuned (the "of Y" of "robots tuned X of Y").
TUNABLE = frozenset({_R.READY.value, _R.CLAIMED.value, _R.NEEDS_ATTENTION.value, _R.DONE.value})


@dataclass(frozen=True)
class WaferRow:
    """The part of a wafer these rules read."""

    index: int
    status: str


@dataclass(frozen=True)
class RobotRow:
    """The part of a robot these rules read; ``attention`` is why it needs attention (if it does)."""

    wafer_index: int
    slot: int
    status: str
    n_trials: int = 0
    attention: str = ""


def robot_label(wafer_index: int, slot: int) -> str:
    """The lab's name of a robot: ``"0·3"`` (wafer 0, slot 3)."""
    return f"{wafer_index}·{slot}"


def _slots_text(slots: Sequence[int]) -> str:
    if not slots:
        return "none"
    return (
        f"{slots[0]}–{slots[-1]}"
        if list(slots) == list(range(slots[0], slots[-1] + 1))
        else ", ".join(map(str, slots))
    )


# ----------------------------------------------------------------------------- the rules


def can_amend(wafer: WaferRow, robots: Iterable[RobotRow], wafers: Iterable[WaferRow]) -> bool:
    """Whether ``wafer``'s fabrication record may be amended: fabricated, testing or complete, no robot
    of it has a trial, and no later wafer was ordered (``robots``: the wafer's; ``wafers``: all)."""
    if wafer.status not in AMENDABLE:
        return False
    if any(r.n_trials for r in robots if r.wafer_index == wafer.index):
        return False
    return all(w.status in UNORDERED for w in wafers if w.index > wafer.index)


def can_return(robot: RobotRow, wafers: Iterable[WaferRow]) -> bool:
    """Whether a robot may be returned to service: ``needs_attention`` on a wafer under test, or on a
    wafer that completed waiting for it while no later wafer was ordered (the server then withdraws
    the early proposal; ``wafers``: all of the campaign's)."""
    if robot.status != _R.NEEDS_ATTENTION.value:
        return False
    status = {w.index: w.status for w in wafers}
    if status.get(robot.wafer_index) in IN_TEST:
        return True
    later = [s for i, s in status.items() if i > robot.wafer_index]
    return status.get(robot.wafer_index) == _W.COMPLETE.value and all(s in UNORDERED for s in later)


def can_break(robot: RobotRow, wafer_status: str) -> bool:
    """Whether a robot may be marked broken (ready, claimed or ``needs_attention`` on a wafer under test)."""
    return robot.status in BREAKABLE and wafer_status in IN_TEST


# ----------------------------------------------------------------------------- what the page shows


def _wafer_choice(w: WaferRow) -> dict[str, Any]:
    return {"index": w.index, "status": w.status, "label": f"wafer {w.index} ({w.status})"}


def _robot_choice(r: RobotRow) -> dict[str, Any]:
    status = r.status.replace("_", " ")
    return {
        "value": f"{r.wafer_index}:{r.slot}",
        "wafer_index": r.wafer_index,
        "slot": r.slot,
        "status": r.status,
        "label": f"robot {robot_label(r.wafer_index, r.slot)} — wafer {r.wafer_index}, slot {r.slot} ({status})",
    }


def choices(campaign_status: str, wafers: Sequence[WaferRow], robots: Sequence[RobotRow]) -> dict[str, Any]:
    """The wafers and robots each staff form offers: only those where its action is allowed.

    Every action but a manual trial needs an active campaign; a manual trial may be added to a
    finished campaign too (it then changes the campaign's result; the page says so).
    """
    status_of = {w.index: w.status for w in wafers}
    trial = [_robot_choice(r) for r in robots if r.status in TESTABLE][-500:]
    if campaign_status != CampaignStatus.ACTIVE.value:
        empty: list[dict[str, Any]] = []
        return {k: empty for k in ("order", "fabricate", "amend", "cancel", "return", "broken")} | {
            "trial": trial
        }
    return {
        "order": [_wafer_choice(w) for w in wafers if w.status in ORDERABLE],
        "fabricate": [_wafer_choice(w) for w in wafers if w.status in RECORDABLE],
        "amend": [_wafer_choice(w) for w in wafers if can_amend(w, robots, wafers)],
        "cancel": [_wafer_choice(w) for w in wafers if w.status in CANCELLABLE],
        "return": [_robot_choice(r) for r in robots if can_return(r, wafers)],
        "broken": [_robot_choice(r) for r in robots if can_break(r, status_of.get(r.wafer_index, ""))],
        "trial": trial,
    }


def robot_counts(wafers: Sequence[WaferRow], robots: Sequence[RobotRow]) -> dict[str, int]:
    """``tuned`` of ``tunable`` (robots that are or will be tuned: defective, broken and awaiting
    fabrication ones excluded, and those of cancelled wafers unless tuned), with the others counted
    apart."""
    cancelled = {w.index for w in wafers if w.status == _W.CANCELLED.value}
    live = [r for r in robots if r.wafer_index not in cancelled or r.status == _R.DONE.value]

    def count(status: RobotStatus) -> int:
        return sum(1 for r in live if r.status == status.value)

    return {
        "tuned": count(_R.DONE),
        "tunable": sum(1 for r in live if r.status in TUNABLE),
        "defective": count(_R.DEFECTIVE),
        "broken": count(_R.FAILED),
        "awaiting_fabrication": count(_R.AWAITING_FABRICATION),
        "needs_attention": count(_R.NEEDS_ATTENTION),
    }


def todo(campaign_status: str, wafers: Sequence[WaferRow], robots: Sequence[RobotRow]) -> dict[str, Any]:
    """What staff must do next, oldest wafer first: place an order, record a fabrication, attend a
    robot; ``idle`` says why there is nothing to do when ``items`` is empty."""
    if campaign_status == CampaignStatus.COMPLETE.value:
        return {"items": [], "idle": "The campaign is complete: nothing more to do."}
    if campaign_status == CampaignStatus.CANCELLED.value:
        return {"items": [], "idle": "The campaign was cancelled: nothing more to do."}
    slots: dict[int, list[int]] = {}
    for r in robots:
        slots.setdefault(r.wafer_index, []).append(r.slot)
    items: list[dict[str, Any]] = []
    for w in wafers:
        mine = sorted(slots.get(w.index, []))
        if w.status in ORDERABLE:
            items.append(
                {
                    "kind": "order",
                    "key": f"order:{w.index}",
                    "wafer_index": w.index,
                    "title": f"Place the order for wafer {w.index}",
                    "detail": f"Review its order sheet ({len(mine)} robots), send it to the fab, then "
                    "record the order here with the PO number.",
                }
            )
        elif w.status in RECORDABLE:
            items.append(
                {
                    "kind": "fabricate",
                    "key": f"fabricate:{w.index}",
                    "wafer_index": w.index,
                    "slots": mine,
                    "title": f"Record fabrication of wafer {w.index}",
                    "detail": f"When it arrives, list the slots that came out defective "
                    f"(slots {_slots_text(mine)}; blank if all are good).",
                }
            )
    for r in robots:
        if can_return(r, wafers):
            items.append(
                {
                    "kind": "attend",
                    "key": f"attend:{r.wafer_index}:{r.slot}",
                    "wafer_index": r.wafer_index,
                    "slot": r.slot,
                    "can_return": True,
                    "title": f"Attend robot {robot_label(r.wafer_index, r.slot)}",
                    "detail": f"Wafer {r.wafer_index}, slot {r.slot} needs attention"
                    f"{': ' + r.attention if r.attention else ''}. Fix it and return it to service, "
                    "or mark it broken.",
                }
            )
    if items:
        return {"items": items, "idle": None}
    testing = [w.index for w in wafers if w.status in IN_TEST]
    if testing:
        in_test = [r for r in robots if r.wafer_index in testing and r.status in TUNABLE]
        tuned = sum(1 for r in in_test if r.status == _R.DONE.value)
        names = ", ".join(map(str, testing))
        return {
            "items": [],
            "idle": f"Nothing to do for staff: the workers are testing wafer {names} "
            f"({tuned} of {len(in_test)} robots tuned).",
        }
    return {"items": [], "idle": "Nothing to do: the next wafer is being proposed."}
