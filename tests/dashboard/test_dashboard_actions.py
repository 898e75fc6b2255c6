"""Staff actions from the page: each goes through the service's use case and answers a clear message."""

from __future__ import annotations

from typing import Any

import pytest
from dash_helpers import ScriptedWorker, campaign_body, staff_poster, wafers_of

from service.dashboard.actions import parse_numbers, parse_slots
from service.dashboard.errors import FormInvalid


@pytest.fixture
def staff(dash: Any) -> Any:
    """(dash, post) with a signed-in staff session; ``post(path, body)`` sends the CSRF header."""
    return dash, staff_poster(dash)


def _manual_campaign(dash: Any) -> tuple[int, dict[str, Any]]:
    r = dash.client.post(
        "/api/v1/campaigns", json=campaign_body(auto_fabricate=False, wafer_capacity=3), headers=dash.h()
    )
    cid = r.json()["id"]
    return cid, wafers_of(dash.client, cid, dash.tokens["staff"])[0]


def test_parsers_say_what_is_wrong() -> None:
    assert parse_slots("") == [] and parse_slots(" 0, 3;4 ") == [0, 3, 4]
    with pytest.raises(FormInvalid, match="'x' is not"):
        parse_slots("1, x")
    with pytest.raises(FormInvalid, match="listed twice"):
        parse_slots("2, 2")
    with pytest.raises(FormInvalid, match="whole numbers"):
        parse_slots("-1")
    assert parse_numbers("1, 2.5 -3e-1", "controller") == [1.0, 2.5, -0.3]
    with pytest.raises(FormInvalid, match="controller value 2"):
        parse_numbers("1, abc", "controller")
    with pytest.raises(FormInvalid, match="finite"):
        parse_numbers("inf", "controller")


def test_order_then_fabricate_with_defects(staff: Any) -> None:
    dash, post = staff
    cid, wafer = _manual_campaign(dash)
    url = f"/dashboard/api/campaigns/{cid}/wafers/{wafer['index']}"
    r = post(f"{url}/fabricated", {"defective_slots": ""})
    assert r.status_code == 409 and r.json()["message"] == (
        "wafer 0 of 'dashboard test' is proposed; it can be recorded as fabricated only when ordered"
    )
    r = post(f"{url}/order", {"notes": "PO 4411"})
    assert r.status_code == 200 and r.json() == {
        "ok": True,
        "message": "Wafer 0 ordered. Record its fabrication when it arrives.",
    }
    r = post(f"{url}/order", {"notes": ""})
    assert r.status_code == 409 and r.json()["code"] == "invalid_transition"
    for slots, code, text in (
        ("0, x", "form_invalid", "whole numbers"),
        ("7", "slot_out_of_range", "wafer 0 of 'dashboard test' has slots 0, 1, 2; 7 is not among them"),
        ("1, 1", "form_invalid", "listed twice"),
    ):
        r = post(f"{url}/fabricated", {"defective_slots": slots})
        assert r.status_code == 422 and r.json()["code"] == code and text in r.json()["message"], r.text
    assert wafers_of(dash.client, cid, dash.tokens["staff"])[0]["status"] == "ordered"  # nothing written
    r = post(f"{url}/fabricated", {"defective_slots": "0, 2", "notes": "two legs snapped"})
    assert r.status_code == 200 and "slots 0, 2" in r.json()["message"]
    w = wafers_of(dash.client, cid, dash.tokens["staff"])[0]
    assert [r["status"] for r in w["robots"]] == ["defective", "ready", "defective"]
    assert "PO 4411" in w["notes"] and "two legs snapped" in w["notes"]
    r = post(f"{url}/order", {"notes": "x" * 5000})
    assert r.status_code == 422 and "notes" in r.json()["message"]


def test_cancel_wafer_proposes_the_next_and_cancel_campaign_needs_confirmation(staff: Any) -> None:
    dash, post = staff
    cid, _ = _manual_campaign(dash)
    url = f"/dashboard/api/campaigns/{cid}/wafers/0/cancel"
    r = post(url, {"reason": "fab line down"})
    assert r.status_code == 409 and r.json()["code"] == "confirm_required"
    assert "Cancel wafer 0? It will not be ordered" in r.json()["message"]
    assert wafers_of(dash.client, cid, dash.tokens["staff"])[0]["status"] == "proposed"  # nothing written
    r = post(url, {"reason": "fab line down", "confirm": True})
    assert r.status_code == 200 and "cancelled" in r.json()["message"]
    assert dash.plan() == 1
    wafers = wafers_of(dash.client, cid, dash.tokens["staff"])
    assert [w["status"] for w in wafers] == ["cancelled", "proposed"]
    r = post(f"/dashboard/api/campaigns/{cid}/cancel", {"confirm": False})
    assert r.status_code == 422 and "tick" in r.json()["message"]
    r = post(f"/dashboard/api/campaigns/{cid}/cancel", {"confirm": True})
    assert r.status_code == 200
    assert dash.client.get(f"/api/v1/campaigns/{cid}", headers=dash.h()).json()["status"] == "cancelled"
    r = post(f"/dashboard/api/campaigns/{cid}/cancel", {"confirm": True})
    assert r.status_code == 409
    r = post("/dashboard/api/campaigns/999/cancel", {"confirm": True})
    assert r.status_code == 404 and r.json()["code"] == "campaign_not_found"


def test_manual_trials_check_every_field_and_reuse_the_best_controller(staff: Any) -> None:
    dash, post = staff
    r = dash.client.post(
        "/api/v1/campaigns", json=campaign_body(wafer_capacity=2, trials_per_robot=3), headers=dash.h()
    )
    cid = r.json()["id"]
    worker = ScriptedWorker(dash.client, dash.tokens["worker"], plan=dash.plan)
    done = worker.tune(cid, 3)
    ready = next(
        r for r in wafers_of(dash.client, cid, dash.tokens["staff"])[0]["robots"] if r["status"] == "ready"
    )

    def at(robot: dict[str, Any]) -> str:
        return f"/dashboard/api/campaigns/{cid}/wafers/0/robots/{robot['slot']}/trials"

    url = at(done)
    good = {"reward": "0.41", "operator": "A. Liao", "station": "stand-2", "controller": ""}
    for body, code, text in (
        ({**good, "reward": "abc"}, "form_invalid", "reward: 'abc' is not a number"),
        ({**good, "reward": ""}, "form_invalid", "reward: enter a number"),
        ({**good, "operator": "  "}, "form_invalid", "operator"),
        ({**good, "controller": "1, 2"}, "controller_out_of_space", "controller has 2 values"),
        (
            {**good, "controller": "99, 0, 0, 0, 0, 0, 0.5, 0.5"},
            "controller_out_of_space",
            "'cpg_freq' is 99",
        ),
        ({**good, "phase": "warmup"}, "literal_error", "phase"),
    ):
        r = post(url, body)
        assert r.status_code == 422 and r.json()["code"] == code and text in r.json()["message"], (
            body,
            r.text,
        )
    r = post(at(ready), good)
    assert r.status_code == 422 and "no trial to reuse" in r.json()["message"]
    assert f"robot 0·{ready['slot']} of 'dashboard test'" in r.json()["message"]

    r = post(url, good)
    assert (
        r.status_code == 200
        and r.json()["message"] == f"Trial 3 of robot 0·{done['slot']} recorded (reward 0.41 m)."
    )
    trials = dash.client.get(f"/api/v1/robots/{done['id']}/trials", headers=dash.h()).json()["items"]
    best = max(trials[:3], key=lambda t: t["reward"])
    manual = trials[3]
    assert manual["controller"] == best["controller"] and manual["provenance"]["kind"] == "real"
    assert manual["provenance"]["operator"] == "A. Liao" and manual["worker"] == "staff"
    r = post(url, {**good, "controller": "20 0.5 0.1 0.1 0.05 0.05 0.8 0.8", "reward": "9.5"})
    assert r.status_code == 200
    robot = dash.client.get(f"/api/v1/robots/{done['id']}", headers=dash.h()).json()
    assert robot["best_reward"] == 9.5 and robot["n_trials"] == 5

    worker.claim(cid)  # the other robot, now claimed: the service refuses a manual trial on it
    r = post(at(ready), {**good, "controller": "20 0.5 0.1 0.1 0.05 0.05 0.8 0.8"})
    assert r.status_code == 409 and "claimed by" in r.json()["message"]
