"""Staff corrections of a physical campaign (issue 12, item 3), on SQLite and PostgreSQL.

A fabrication record can be amended while no robot of the wafer has a trial (even after a mistaken
"all defective" completed the wafer, as long as the next wafer was only proposed); a robot can be marked
broken mid-test, keeping its trials, and the wafer goes on without it. Each correction is an event with
who and why; refused ones write nothing.
"""

from __future__ import annotations

from typing import Any

import pytest
from service_helpers import Api, db_session, small_campaign, trial_body, tune_robot
from sqlalchemy import func, select

from service.models import Claim, ControllerTrial, Event, Robot, Wafer


def _rows(api: Api) -> tuple[int, ...]:
    """(events, trials, claims) and every robot/wafer status, to compare before and after a refusal."""
    with db_session(api) as s:
        counts = tuple(
            s.scalar(select(func.count()).select_from(m)) or 0 for m in (Event, ControllerTrial, Claim)
        )
        robots = tuple(s.scalars(select(Robot.status).order_by(Robot.id)))
        wafers = tuple(s.scalars(select(Wafer.status).order_by(Wafer.id)))
        return counts + robots + wafers  # type: ignore[operator]


def _events(api: Api, kind: str) -> list[Event]:
    with db_session(api) as s:
        return list(s.scalars(select(Event).where(Event.kind == kind).order_by(Event.id)))


def _campaign(api: Api, **overrides: Any) -> dict[str, Any]:
    body = small_campaign(**{"name": "stand-7", "auto_fabricate": False, "wafer_capacity": 3} | overrides)
    r = api.post("/api/v1/campaigns", body)
    assert r.status_code == 201, r.text
    return r.json()


def _wafers(api: Api, campaign: dict[str, Any]) -> list[dict[str, Any]]:
    return api.get(f"/api/v1/campaigns/{campaign['id']}/wafers").json()["items"]


def _fabricated(api: Api, campaign: dict[str, Any], defective: list[int]) -> dict[str, Any]:
    wafer = _wafers(api, campaign)[-1]
    assert api.post(f"/api/v1/wafers/{wafer['id']}/order", {}).status_code == 200
    r = api.post(f"/api/v1/wafers/{wafer['id']}/fabricated", {"defective_slots": defective})
    assert r.status_code == 200, r.text
    return r.json()


def _claim(api: Api, campaign: dict[str, Any]) -> dict[str, Any]:
    r = api.post("/api/v1/claims", {"worker_name": "rig-1", "campaign_id": campaign["id"]}, role="worker")
    assert r.status_code == 201, r.text
    return r.json()


def _statuses(wafer: dict[str, Any]) -> list[str]:
    return [r["status"] for r in sorted(wafer["robots"], key=lambda r: r["slot"])]


def test_amend_corrects_the_defective_slots_of_an_untested_wafer(api: Api) -> None:
    campaign = _campaign(api)
    wafer = _fabricated(api, campaign, [0])
    grant = _claim(api, campaign)  # a claim without trials does not make the record final
    r = api.post(f"/api/v1/wafers/{wafer['id']}/fabrication", {"defective_slots": [1, 2], "reason": "typo"})
    assert r.status_code == 200, r.text
    amended = r.json()
    assert _statuses(amended) == ["ready", "defective", "defective"]
    # the claimed robot became defective: its claim ended, the worker's next write is refused
    r = api.post(f"/api/v1/claims/{grant['claim_id']}/heartbeat", {"epoch": grant["epoch"]}, role="worker")
    assert r.status_code == 409, r.text
    (event,) = _events(api, "wafer_fabrication_amended")
    assert event.actor == "staff" or "staff" in event.actor
    assert event.data["reason"] == "typo"
    assert event.data["defective_slots_before"] == [0] and event.data["defective_slots"] == [1, 2]


def test_amend_reopens_a_wafer_completed_by_a_mistaken_all_defective_record(api: Api) -> None:
    campaign = _campaign(api)
    wafer = _fabricated(api, campaign, [0, 1, 2])  # every slot by mistake: the wafer completes at once
    assert wafer["status"] == "complete"
    assert api.plan() == 1  # the planner proposes wafer 1 from the data without wafer 0
    wafers = _wafers(api, campaign)
    assert [w["status"] for w in wafers] == ["complete", "proposed"]

    body = {"defective_slots": [2], "reason": "only slot 2 is cracked; all five were typed by mistake"}
    r = api.post(f"/api/v1/wafers/{wafer['id']}/fabrication", body)
    assert r.status_code == 200, r.text
    assert r.json()["status"] == "fabricated" and _statuses(r.json()) == ["ready", "ready", "defective"]
    wafers = _wafers(api, campaign)
    assert [w["status"] for w in wafers] == ["fabricated", "cancelled"]  # the early proposal withdrawn
    (event,) = _events(api, "wafer_fabrication_amended")
    assert event.data["withdrawn_wafers"] == [1]
    assert api.plan() == 0  # wafer 0 is open again: nothing new is proposed until it completes

    # the withdrawn wafer does not count against the budget: after wafer 0, the next is proposed
    for _ in range(2):
        tune_robot(api, _claim(api, campaign))
    assert api.plan() == 1
    wafers = _wafers(api, campaign)
    assert [w["status"] for w in wafers] == ["complete", "cancelled", "proposed"]


def test_amend_to_all_defective_completes_the_wafer_and_wakes_the_planner(api: Api) -> None:
    campaign = _campaign(api)
    wafer = _fabricated(api, campaign, [])
    r = api.post(f"/api/v1/wafers/{wafer['id']}/fabrication", {"defective_slots": [0, 1, 2], "reason": "x"})
    assert r.status_code == 200 and r.json()["status"] == "complete", r.text
    assert api.plan() == 1


def test_amend_is_refused_once_a_robot_has_a_trial(api: Api) -> None:
    campaign = _campaign(api)
    wafer = _fabricated(api, campaign, [])
    grant = _claim(api, campaign)
    r = api.post(f"/api/v1/claims/{grant['claim_id']}/trials", trial_body(grant, 0, 1.0), role="worker")
    assert r.status_code == 201, r.text
    before = _rows(api)
    r = api.post(f"/api/v1/wafers/{wafer['id']}/fabrication", {"defective_slots": [1], "reason": "late"})
    assert r.status_code == 409 and r.json()["code"] == "fabrication_final", r.text
    message = r.json()["message"]
    assert "wafer 0 of 'stand-7'" in message and "slots [0]" in message
    assert _rows(api) == before


def test_amend_is_refused_once_the_next_wafer_was_ordered(api: Api) -> None:
    campaign = _campaign(api)
    wafer = _fabricated(api, campaign, [0, 1, 2])
    api.plan()
    nxt = _wafers(api, campaign)[1]
    assert api.post(f"/api/v1/wafers/{nxt['id']}/order", {}).status_code == 200
    before = _rows(api)
    r = api.post(f"/api/v1/wafers/{wafer['id']}/fabrication", {"defective_slots": [], "reason": "too late"})
    assert r.status_code == 409 and r.json()["code"] == "fabrication_final", r.text
    assert "wafer 1 of 'stand-7' was already ordered" in r.json()["message"]
    assert _rows(api) == before


@pytest.mark.parametrize(
    ("body", "status", "fragment"),
    [
        ({"defective_slots": [7], "reason": "x"}, 422, "[7] are not among them"),
        ({"defective_slots": [1, 1], "reason": "x"}, 422, "must not repeat"),
        ({"defective_slots": [-1], "reason": "x"}, 422, "defective_slots"),
        ({"defective_slots": [1]}, 422, "reason"),
        ({"defective_slots": [1], "reason": "   "}, 422, "reason"),
        ({"defective_slots": "1", "reason": "x"}, 422, "defective_slots"),
    ],
)
def test_amend_bad_input_is_refused_with_a_message_and_nothing_written(
    api: Api, body: dict[str, Any], status: int, fragment: str
) -> None:
    campaign = _campaign(api)
    wafer = _fabricated(api, campaign, [0])
    before = _rows(api)
    r = api.post(f"/api/v1/wafers/{wafer['id']}/fabrication", body)
    assert r.status_code == status, r.text
    assert fragment in r.text
    assert _rows(api) == before


def test_amend_of_an_unfabricated_or_unknown_wafer_or_by_a_worker_is_refused(api: Api) -> None:
    campaign = _campaign(api)
    wafer = _wafers(api, campaign)[0]  # proposed
    before = _rows(api)
    body = {"defective_slots": [], "reason": "x"}
    r = api.post(f"/api/v1/wafers/{wafer['id']}/fabrication", body)
    assert r.status_code == 409 and r.json()["code"] == "fabrication_final", r.text
    assert "wafer 0 of 'stand-7' is proposed" in r.json()["message"]
    assert api.post("/api/v1/wafers/999999/fabrication", body).status_code == 404
    assert api.post(f"/api/v1/wafers/{wafer['id']}/fabrication", body, role="worker").status_code == 403
    assert _rows(api) == before


def test_mark_broken_mid_test_keeps_trials_and_the_wafer_goes_on(api: Api) -> None:
    campaign = _campaign(api)
    _fabricated(api, campaign, [2])
    grant = _claim(api, campaign)
    for i in range(2):
        r = api.post(
            f"/api/v1/claims/{grant['claim_id']}/trials", trial_body(grant, i, 1.0 + i), role="worker"
        )
        assert r.status_code == 201
    robot_id = grant["robot"]["id"]
    r = api.post(f"/api/v1/robots/{robot_id}/broken", {"reason": "front-left leg snapped"})
    assert r.status_code == 200, r.text
    assert r.json()["status"] == "failed" and r.json()["n_trials"] == 2
    assert api.get(f"/api/v1/robots/{robot_id}/trials").json()["items"][1]["reward"] == 2.0
    # the worker's lease ended: its next trial is refused and nothing is written
    before = _rows(api)
    r = api.post(f"/api/v1/claims/{grant['claim_id']}/trials", trial_body(grant, 2, 3.0), role="worker")
    assert r.status_code == 409, r.text
    assert _rows(api) == before
    (event,) = _events(api, "robot_marked_broken")
    assert event.data["reason"] == "front-left leg snapped" and event.data["status_before"] == "claimed"
    # the other good robot finishes the wafer, and the next wafer is proposed without the broken one
    tune_robot(api, _claim(api, campaign))
    wafer = _wafers(api, campaign)[0]
    assert wafer["status"] == "complete"
    assert api.plan() == 1


def test_marking_the_last_unfinished_robot_broken_completes_the_wafer(api: Api) -> None:
    campaign = _campaign(api, wafer_capacity=2)
    wafer = _fabricated(api, campaign, [1])
    robot = next(r for r in wafer["robots"] if r["status"] == "ready")
    r = api.post(f"/api/v1/robots/{robot['id']}/broken", {"reason": "cracked at release"})
    assert r.status_code == 200, r.text
    assert _wafers(api, campaign)[0]["status"] == "complete"
    assert api.plan() == 1


def test_mark_broken_is_refused_outside_testing_with_a_message_and_nothing_written(api: Api) -> None:
    campaign = _campaign(api)
    proposed = _wafers(api, campaign)[0]
    before = _rows(api)
    robot_id = proposed["robots"][0]["id"]
    r = api.post(f"/api/v1/robots/{robot_id}/broken", {"reason": "x"})
    assert r.status_code == 409 and r.json()["code"] == "robot_not_in_test", r.text
    assert "robot at wafer 0 slot 0 of 'stand-7' is awaiting_fabrication" in r.json()["message"]
    for body in ({}, {"reason": ""}, {"reason": "  "}, {"reason": 3}):
        r = api.post(f"/api/v1/robots/{robot_id}/broken", body)
        assert r.status_code == 422 and "reason" in r.text, r.text
    assert api.post("/api/v1/robots/999999/broken", {"reason": "x"}).status_code == 404
    assert api.post(f"/api/v1/robots/{robot_id}/broken", {"reason": "x"}, role="worker").status_code == 403
    wafer = _fabricated(api, campaign, [0])
    defective = next(r for r in wafer["robots"] if r["status"] == "defective")
    r = api.post(f"/api/v1/robots/{defective['id']}/broken", {"reason": "x"})
    assert r.status_code == 409 and r.json()["code"] == "robot_not_in_test"
    after_fab = _rows(api)
    assert api.post(f"/api/v1/robots/{defective['id']}/broken", {"reason": "x"}).status_code == 409
    assert _rows(api) == after_fab
    assert before != after_fab  # (the fabrication itself was written)
