"""A campaign's evaluator policy and failure budget (issue 12, items 1 and 2), on SQLite and PostgreSQL.

A physical campaign's robots go only to workers that claim as ``manual`` or ``command``; a sim trial on
one is refused, as a stand's trial on a simulated campaign is, with nothing written. A robot whose
evaluation fails ``max_failures`` times needs attention instead of being offered again, and a robot that
failed goes behind the ready robots that have not.
"""

from __future__ import annotations

from typing import Any

import pytest
from service_helpers import Api, db_session, small_campaign, trial_body
from sqlalchemy import func, select

from service.models import Campaign, ControllerTrial, Event


def _counts(api: Api) -> tuple[int, int, int]:
    """(campaigns, trials, events) in the database."""
    with db_session(api) as s:
        return (
            s.scalar(select(func.count()).select_from(Campaign)) or 0,
            s.scalar(select(func.count()).select_from(ControllerTrial)) or 0,
            s.scalar(select(func.count()).select_from(Event)) or 0,
        )


def _events(api: Api, campaign_id: int) -> list[Event]:
    with db_session(api) as s:
        return list(s.scalars(select(Event).where(Event.campaign_id == campaign_id).order_by(Event.id)))


def _physical(api: Api, **overrides: Any) -> dict[str, Any]:
    """A staff-fabricated campaign with the default policy, its wafer 0 ordered and fabricated."""
    body = small_campaign(
        **{"name": "stand campaign", "auto_fabricate": False, "wafer_capacity": 2} | overrides
    )
    body.pop("evaluators")  # the default policy
    r = api.post("/api/v1/campaigns", body)
    assert r.status_code == 201, r.text
    campaign = r.json()
    wafer = api.get(f"/api/v1/campaigns/{campaign['id']}/wafers").json()["items"][0]
    assert api.post(f"/api/v1/wafers/{wafer['id']}/order", {}).status_code == 200
    assert api.post(f"/api/v1/wafers/{wafer['id']}/fabricated", {}).status_code == 200
    return campaign


def _claim(api: Api, evaluator: str | None, **extra: Any) -> Any:
    body = {"worker_name": f"rig-{evaluator}"} | extra
    if evaluator is not None:
        body["evaluator"] = evaluator
    return api.post("/api/v1/claims", body, role="worker")


def test_default_policy_follows_auto_fabricate(api: Api) -> None:
    sim = small_campaign(name="sim")
    sim.pop("evaluators")
    r = api.post("/api/v1/campaigns", sim)
    assert r.status_code == 201 and r.json()["evaluators"] == ["sim"], r.text
    physical = _physical(api)
    assert physical["evaluators"] == ["manual", "command"] and physical["max_failures"] == 3
    r = api.post("/api/v1/campaigns", small_campaign(name="mixed", evaluators=["command", "sim"]))
    assert r.json()["evaluators"] == ["sim", "command"]  # in the one canonical order


def test_a_sim_worker_gets_nothing_of_a_physical_campaign(api: Api) -> None:
    campaign = _physical(api)
    before = _counts(api)
    assert _claim(api, "sim").status_code == 204  # the only campaign admits no sim worker
    assert _claim(api, None).status_code == 204  # a worker that states no kind is a sim worker
    r = _claim(api, "sim", campaign_id=campaign["id"])
    assert r.status_code == 409 and r.json()["code"] == "evaluator_not_admitted", r.text
    assert "manual, command" in r.json()["message"] and "'sim'" in r.json()["message"]
    assert _counts(api) == before  # nothing written, not even an event

    grant = _claim(api, "command").json()
    assert grant["robot"]["campaign_id"] == campaign["id"]
    assert grant["campaign"]["evaluators"] == ["manual", "command"]
    sim_trial = trial_body(grant, 0, 1.0)  # provenance sim
    before = _counts(api)
    r = api.post(f"/api/v1/claims/{grant['claim_id']}/trials", sim_trial, role="worker")
    assert r.status_code == 409 and r.json()["code"] == "evaluator_not_admitted", r.text
    assert r.json()["detail"] == {"provenance": "sim", "evaluators": ["manual", "command"]}
    assert _counts(api) == before
    real = sim_trial | {"provenance": {"kind": "real", "station": "stand-1", "operator": "ana"}}
    assert api.post(f"/api/v1/claims/{grant['claim_id']}/trials", real, role="worker").status_code == 201


def test_a_stand_trial_on_a_simulated_campaign_is_refused(api: Api) -> None:
    body = small_campaign(name="sim only", evaluators=["sim"])
    campaign = api.post("/api/v1/campaigns", body).json()
    assert _claim(api, "manual").status_code == 204
    r = _claim(api, "manual", campaign_id=campaign["id"])
    assert r.status_code == 409 and r.json()["code"] == "evaluator_not_admitted"
    grant = _claim(api, "sim").json()
    before = _counts(api)
    real = trial_body(grant, 0, 1.0) | {"provenance": {"kind": "real", "station": "stand-1"}}
    r = api.post(f"/api/v1/claims/{grant['claim_id']}/trials", real, role="worker")
    assert r.status_code == 409 and r.json()["code"] == "evaluator_not_admitted"
    manual = {"controller": real["controller"], "reward": 0.4, "operator": "ana"}
    r = api.post(f"/api/v1/robots/{grant['robot']['id']}/trials", manual)  # staff, by hand
    assert r.status_code == 409 and r.json()["code"] == "evaluator_not_admitted", r.text
    assert _counts(api) == before


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"evaluators": []}, "at least 1"),
        ({"evaluators": ["sim", "sim"]}, "must not repeat"),
        ({"evaluators": ["laser"]}, "sim"),
        ({"evaluators": "sim"}, "list"),
        ({"max_failures": 0}, "greater than or equal to 1"),
        ({"max_failures": 101}, "less than or equal to 100"),
    ],
)
def test_bad_policies_are_422_and_write_nothing(api: Api, change: dict[str, Any], message: str) -> None:
    before = _counts(api)
    r = api.post("/api/v1/campaigns", small_campaign(**change))
    assert r.status_code == 422, r.text
    assert message in r.text
    assert _counts(api) == before


def test_bad_claim_and_release_bodies_are_422(api: Api) -> None:
    api.post("/api/v1/campaigns", small_campaign())
    assert _claim(api, "laser").status_code == 422
    grant = _claim(api, "sim").json()
    both = {"epoch": grant["epoch"], "failed": True, "evaluation_failed": True}
    r = api.post(f"/api/v1/claims/{grant['claim_id']}/release", both, role="worker")
    assert r.status_code == 422 and "exclude each other" in r.text
    robot = api.get(f"/api/v1/robots/{grant['robot']['id']}").json()
    assert robot["status"] == "claimed" and robot["failures"] == 0


def _fail(api: Api, grant: dict[str, Any], reason: str) -> dict[str, Any]:
    body = {"epoch": grant["epoch"], "reason": reason, "evaluation_failed": True}
    r = api.post(f"/api/v1/claims/{grant['claim_id']}/release", body, role="worker")
    assert r.status_code == 200, r.text
    return dict(r.json())


def test_failure_budget_sends_the_robot_to_needs_attention(api: Api) -> None:
    campaign = _physical(api, max_failures=2, wafer_budget=1)
    first = _claim(api, "command", campaign_id=campaign["id"]).json()
    robot = _fail(api, first, "driver exited with code 4")
    assert robot["status"] == "ready" and robot["failures"] == 1 and robot["attempts"] == 0
    # the failed robot goes behind the one that has not failed: the worker moves on
    second = _claim(api, "command", campaign_id=campaign["id"]).json()
    assert second["robot"]["id"] != first["robot"]["id"]
    _fail(api, second, "stand e-stop")
    third = _claim(api, "command", campaign_id=campaign["id"]).json()
    assert third["robot"]["id"] == first["robot"]["id"]  # both failed once: oldest first again
    robot = _fail(api, third, "driver exited with code 4")
    assert robot["status"] == "needs_attention" and robot["failures"] == 2
    events = _events(api, campaign["id"])
    kinds = [e.kind for e in events if e.robot_id == first["robot"]["id"]]
    assert kinds.count("evaluation_failed") == 1 and kinds.count("robot_needs_attention") == 1
    attention = next(e for e in events if e.kind == "robot_needs_attention")
    assert attention.data["reason"] == "driver exited with code 4" and attention.actor
    assert attention.data["failures"] == 2 and attention.data["max_failures"] == 2
    # a repeat of the release answers the stored outcome and counts nothing more
    again = _fail(api, third, "driver exited with code 4")
    assert again["failures"] == 2 and again["status"] == "needs_attention"
    # the other robot finishes its budget the same way: the wafer (and the one-wafer campaign) ends
    fourth = _claim(api, "command", campaign_id=campaign["id"]).json()
    assert _fail(api, fourth, "stand e-stop")["status"] == "needs_attention"
    assert _claim(api, "command", campaign_id=campaign["id"]).status_code == 204
    wafer = api.get(f"/api/v1/campaigns/{campaign['id']}/wafers").json()["items"][0]
    assert wafer["status"] == "complete"


def test_staff_return_a_robot_to_service_while_its_wafer_is_tested(api: Api) -> None:
    campaign = _physical(api, max_failures=1)
    grant = _claim(api, "manual", campaign_id=campaign["id"]).json()
    assert _fail(api, grant, "operator: leg 2 jammed")["status"] == "needs_attention"
    path = f"/api/v1/robots/{grant['robot']['id']}/return"
    before = _counts(api)
    for bad in ({}, {"reason": ""}, {"reason": "   "}, {"reason": "x", "extra": 1}):
        assert api.post(path, bad).status_code == 422, bad
    assert api.post(path, {"reason": "fixed"}, role="worker").status_code == 403
    assert api.post("/api/v1/robots/999999/return", {"reason": "fixed"}).status_code == 404
    assert _counts(api) == before
    r = api.post(path, {"reason": "leg 2 freed, stand re-zeroed"})
    assert r.status_code == 200, r.text
    assert (r.json()["status"], r.json()["failures"], r.json()["attempts"]) == ("ready", 0, 0)
    returned = [e for e in _events(api, campaign["id"]) if e.kind == "robot_returned"]
    assert len(returned) == 1 and returned[0].data["reason"] == "leg 2 freed, stand re-zeroed"
    assert returned[0].data["failures"] == 1 and returned[0].actor
    again = api.post(path, {"reason": "twice"})
    assert again.status_code == 409 and again.json()["code"] == "invalid_transition"
    assert _claim(api, "manual", campaign_id=campaign["id"]).json()["robot"]["id"] == grant["robot"]["id"]


def test_returning_the_robot_a_finished_wafer_waited_for_withdraws_the_early_proposal(api: Api) -> None:
    campaign = _physical(api, max_failures=1, wafer_capacity=1, wafer_budget=2)
    grant = _claim(api, "command", campaign_id=campaign["id"]).json()
    _fail(api, grant, "driver exited 4")  # its wafer's only robot: the wafer completes
    assert api.plan() == 1  # wafer 1 is proposed from the data without it
    r = api.post(f"/api/v1/robots/{grant['robot']['id']}/return", {"reason": "driver fixed"})
    assert r.status_code == 200 and r.json()["status"] == "ready", r.text
    wafers = api.get(f"/api/v1/campaigns/{campaign['id']}/wafers").json()["items"]
    assert [w["status"] for w in wafers] == ["testing", "cancelled"]
    (returned,) = [e for e in _events(api, campaign["id"]) if e.kind == "robot_returned"]
    assert returned.data["withdrawn_wafers"] == [1]
    assert api.plan() == 0  # nothing new until wafer 0 is tested


def test_a_robot_is_not_returned_once_the_next_wafer_was_ordered(api: Api) -> None:
    campaign = _physical(api, max_failures=1, wafer_capacity=1, wafer_budget=2)
    grant = _claim(api, "command", campaign_id=campaign["id"]).json()
    _fail(api, grant, "driver exited 4")
    assert api.plan() == 1
    nxt = api.get(f"/api/v1/campaigns/{campaign['id']}/wafers").json()["items"][1]
    assert api.post(f"/api/v1/wafers/{nxt['id']}/order", {}).status_code == 200
    before = _counts(api)
    r = api.post(f"/api/v1/robots/{grant['robot']['id']}/return", {"reason": "fixed"})
    assert r.status_code == 409 and r.json()["code"] == "wafer_not_testing", r.text
    assert "wafer 1 of 'stand campaign' was already ordered" in r.json()["message"]
    assert "manual trial" in r.json()["message"]
    assert _counts(api) == before
