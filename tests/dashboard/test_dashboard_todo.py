"""The campaign page's to-do strip, gated form choices and counters (service.dashboard.todo), and the
staff actions by the lab's names: corrections, confirmations, and their bad input on SQLite and
PostgreSQL."""

from __future__ import annotations

from typing import Any

import pytest
from dash_helpers import ScriptedWorker, campaign_body, sign_in, staff_poster, wafers_of

from service import repository
from service.dashboard import todo
from service.dashboard.todo import RobotRow, WaferRow


def _robots(wafer: int, statuses: str, trials: int = 0) -> list[RobotRow]:
    """Robots of one wafer from a status string: r(eady) c(laimed) d(one) x (defective) f(ailed)
    n(eeds attention) a(waiting fabrication)."""
    names = {
        "r": "ready",
        "c": "claimed",
        "d": "done",
        "x": "defective",
        "f": "failed",
        "n": "needs_attention",
        "a": "awaiting_fabrication",
    }
    return [
        RobotRow(wafer_index=wafer, slot=k, status=names[c], n_trials=trials if c in "cdfn" else 0)
        for k, c in enumerate(statuses)
    ]


# ----------------------------------------------------------------------------- the rules, without a database


def test_todo_walks_the_staff_loop_of_one_wafer() -> None:
    proposed = todo.todo("active", [WaferRow(0, "proposed")], _robots(0, "aaaaa"))
    assert [i["title"] for i in proposed["items"]] == ["Place the order for wafer 0"]
    assert proposed["items"][0]["kind"] == "order" and proposed["idle"] is None

    ordered = todo.todo("active", [WaferRow(0, "ordered")], _robots(0, "aaaaa"))
    (item,) = ordered["items"]
    assert item["title"] == "Record fabrication of wafer 0" and item["slots"] == [0, 1, 2, 3, 4]
    assert "slots 0–4" in item["detail"]

    testing = todo.todo("active", [WaferRow(0, "testing")], _robots(0, "dcrrx", trials=2))
    assert testing["items"] == []
    assert testing["idle"] == (
        "Nothing to do for staff: the workers are testing wafer 0 (1 of 4 robots tuned)."
    )


def test_todo_attends_robots_and_names_them_by_wafer_and_slot() -> None:
    robots = [*_robots(0, "ddddd", trials=3), *_robots(1, "rnrdr", trials=1)]
    robots[6] = RobotRow(
        1, 1, "needs_attention", 1, attention="driver exited with code 3 (3 failed evaluations)"
    )
    wafers = [WaferRow(0, "complete"), WaferRow(1, "testing")]
    (item,) = todo.todo("active", wafers, robots)["items"]
    assert item["kind"] == "attend" and item["title"] == "Attend robot 1·1"
    assert (item["wafer_index"], item["slot"], item["can_return"]) == (1, 1, True)
    assert "driver exited with code 3" in item["detail"]
    # A wafer that completed waiting for it: it can be returned while the next wafer is only proposed
    # (the server withdraws that proposal), not once the next wafer was ordered.
    waiting = [WaferRow(0, "complete"), WaferRow(1, "complete"), WaferRow(2, "proposed")]
    items = todo.todo("active", waiting, robots)["items"]
    assert [i["key"] for i in items] == ["order:2", "attend:1:1"]
    ordered = [WaferRow(0, "complete"), WaferRow(1, "complete"), WaferRow(2, "ordered")]
    assert [i["key"] for i in todo.todo("active", ordered, robots)["items"]] == ["fabricate:2"]
    assert todo.choices("active", ordered, robots)["return"] == []


def test_todo_lists_every_wafer_waiting_for_staff_oldest_first() -> None:
    wafers = [WaferRow(0, "cancelled"), WaferRow(1, "ordered"), WaferRow(2, "proposed")]
    robots = [*_robots(0, "fff"), *_robots(1, "aaa"), *_robots(2, "aaa")]
    items = todo.todo("active", wafers, robots)["items"]
    assert [i["key"] for i in items] == ["fabricate:1", "order:2"]
    for status, text in (("complete", "complete"), ("cancelled", "cancelled")):
        finished = todo.todo(status, wafers, robots)
        assert finished["items"] == [] and text in finished["idle"]


def test_form_choices_offer_only_where_the_action_is_allowed() -> None:
    wafers = [
        WaferRow(0, "complete"),
        WaferRow(1, "testing"),
        WaferRow(2, "ordered"),
        WaferRow(3, "proposed"),
    ]
    robots = [*_robots(0, "ddxdd", 3), *_robots(1, "cnrfd", 1), *_robots(2, "aaaaa"), *_robots(3, "aaaaa")]
    c = todo.choices("active", wafers, robots)
    indices = {k: [w["index"] for w in c[k]] for k in ("order", "fabricate", "amend", "cancel")}
    assert indices == {"order": [3], "fabricate": [2], "amend": [], "cancel": [1, 2, 3]}
    assert [r["value"] for r in c["return"]] == ["1:1"]
    assert [r["value"] for r in c["broken"]] == ["1:0", "1:1", "1:2"]
    assert c["return"][0]["label"] == "robot 1·1 — wafer 1, slot 1 (needs attention)"
    assert all(r["status"] in todo.TESTABLE for r in c["trial"])
    closed = todo.choices("complete", wafers, robots)
    assert all(closed[k] == [] for k in ("order", "fabricate", "amend", "cancel", "return", "broken"))
    assert closed["trial"] == c["trial"]  # a manual trial may still be added (the page warns)


def test_amendable_wafers_have_no_trial_and_no_later_order() -> None:
    untested = [*_robots(0, "xxxxx"), *_robots(1, "aaaaa")]
    assert todo.can_amend(
        WaferRow(0, "complete"), untested, [WaferRow(0, "complete"), WaferRow(1, "proposed")]
    )
    assert not todo.can_amend(
        WaferRow(0, "complete"), untested, [WaferRow(0, "complete"), WaferRow(1, "ordered")]
    )
    tested = _robots(0, "crrrr", trials=1)
    assert not todo.can_amend(WaferRow(0, "testing"), tested, [WaferRow(0, "testing")])
    assert todo.can_amend(WaferRow(0, "testing"), _robots(0, "crrrr"), [WaferRow(0, "testing")])
    for status in ("proposed", "ordered", "cancelled"):
        assert not todo.can_amend(WaferRow(0, status), _robots(0, "aaaaa"), [WaferRow(0, status)])


def test_robot_counts_leave_out_defective_broken_and_unfabricated_robots() -> None:
    wafers = [
        WaferRow(0, "complete"),
        WaferRow(1, "cancelled"),
        WaferRow(2, "testing"),
        WaferRow(3, "proposed"),
    ]
    robots = [*_robots(0, "dddxd", 2), *_robots(1, "dffff", 1), *_robots(2, "dnrfx", 1), *_robots(3, "aaaaa")]
    counts = todo.robot_counts(wafers, robots)
    assert counts == {
        "tuned": 6,  # 4 of wafer 0, the one tuned before wafer 1 was cancelled, 1 of wafer 2
        "tunable": 8,  # and the needs_attention and ready robots of wafer 2
        "defective": 2,
        "broken": 1,  # wafer 2's; the robots of the cancelled wafer are not counted
        "awaiting_fabrication": 5,
        "needs_attention": 1,
    }


# ----------------------------------------------------------------------------- through the app


@pytest.fixture
def staff(dash_any: Any) -> Any:
    """(dash, post) with a signed-in staff session on SQLite or PostgreSQL."""
    return dash_any, staff_poster(dash_any)


def _physical(dash: Any, **overrides: Any) -> int:
    body = campaign_body(
        name="stand-A", auto_fabricate=False, wafer_capacity=3, trials_per_robot=2, evaluators=["manual"]
    )
    r = dash.client.post("/api/v1/campaigns", json={**body, **overrides}, headers=dash.h())
    assert r.status_code == 201, r.text
    return r.json()["id"]


def _data(dash: Any, cid: int) -> dict[str, Any]:
    r = dash.client.get(f"/dashboard/api/campaigns/{cid}/data")
    assert r.status_code == 200, r.text
    return r.json()


def _state(dash: Any, cid: int) -> tuple[Any, int]:
    """What an action could write: the wafers with their robots, and the number of events."""
    events = dash.app.state.ctx.db.read(lambda s: len(repository.campaign_events(s, cid)))
    return wafers_of(dash.client, cid, dash.tokens["staff"]), events


def test_the_strip_follows_the_staff_loop_and_an_all_defective_record_needs_confirming(staff: Any) -> None:
    dash, post = staff
    cid = _physical(dash)
    wafer0 = f"/dashboard/api/campaigns/{cid}/wafers/0"
    data = _data(dash, cid)
    assert [i["title"] for i in data["todo"]["items"]] == ["Place the order for wafer 0"]
    assert [w["index"] for w in data["choices"]["order"]] == [0] and data["choices"]["fabricate"] == []
    assert data["campaign"]["robot_counts"]["awaiting_fabrication"] == 3

    assert post(f"{wafer0}/order", {"po": "PO-7", "notes": "fab run 3"}).status_code == 200
    (ordered, *_) = wafers_of(dash.client, cid, dash.tokens["staff"])
    assert (ordered["po"], ordered["notes"]) == ("PO-7", "fab run 3")  # the PO goes on the order sheet
    data = _data(dash, cid)
    assert [i["title"] for i in data["todo"]["items"]] == ["Record fabrication of wafer 0"]
    assert data["choices"]["order"] == [] and [w["index"] for w in data["choices"]["fabricate"]] == [0]

    # Every slot defective spends the wafer: refused until confirmed, with nothing written.
    before = _state(dash, cid)
    r = post(f"{wafer0}/fabricated", {"defective_slots": "0, 1, 2"})
    assert r.status_code == 409 and r.json()["code"] == "confirm_required"
    assert "Every slot of wafer 0 defective" in r.json()["message"]
    assert _state(dash, cid) == before
    r = post(f"{wafer0}/fabricated", {"defective_slots": "0, 1, 2", "confirm": True})
    assert r.status_code == 200, r.text
    assert dash.plan() == 1  # wafer 1 proposed without wafer 0
    data = _data(dash, cid)
    assert [i["title"] for i in data["todo"]["items"]] == ["Place the order for wafer 1"]
    assert [w["index"] for w in data["choices"]["amend"]] == [0]

    # The record is corrected: wafer 0 reopens with slot 1 defective, wafer 1 is withdrawn.
    r = post(f"{wafer0}/fabrication", {"defective_slots": "1", "reason": "typed every slot by mistake"})
    assert r.status_code == 200 and r.json()["message"] == (
        "Fabrication record of wafer 0 corrected (defective: slot 1)."
    )
    data = _data(dash, cid)
    assert [w["status"] for w in data["wafers"]] == ["fabricated", "cancelled"]
    assert data["todo"]["items"] == [] and "testing wafer 0 (0 of 2 robots tuned)" in data["todo"]["idle"]
    counts = data["campaign"]["robot_counts"]
    assert (counts["tuned"], counts["tunable"], counts["defective"]) == (0, 2, 1)


def test_attend_a_robot_return_it_and_mark_another_broken(staff: Any) -> None:
    dash, post = staff
    cid = _physical(dash, max_failures=1)
    wafer0 = f"/dashboard/api/campaigns/{cid}/wafers/0"
    assert post(f"{wafer0}/order", {}).status_code == 200
    assert post(f"{wafer0}/fabricated", {"defective_slots": ""}).status_code == 200
    worker = ScriptedWorker(dash.client, dash.tokens["worker"], name="stand-1", evaluator="manual")
    grant = worker.claim(cid)
    assert grant is not None
    slot = grant["robot"]["slot"]
    r = dash.client.post(
        f"/api/v1/claims/{grant['claim_id']}/release",
        json={"epoch": grant["epoch"], "reason": "driver exited with code 3", "evaluation_failed": True},
        headers=worker.headers,
    )
    assert r.status_code == 200 and r.json()["status"] == "needs_attention", r.text

    data = _data(dash, cid)
    (item,) = data["todo"]["items"]
    assert item["title"] == f"Attend robot 0·{slot}" and "driver exited with code 3" in item["detail"]
    assert [c["value"] for c in data["choices"]["return"]] == [f"0:{slot}"]
    assert data["campaign"]["robot_counts"]["needs_attention"] == 1

    robot = f"{wafer0}/robots/{slot}"
    r = post(f"{robot}/return", {"reason": "re-seated the USB cable"})
    assert r.status_code == 200 and f"Robot 0·{slot} is back in service" in r.json()["message"]
    r = post(f"{robot}/return", {"reason": "again"})
    assert r.status_code == 409 and r.json()["code"] == "robot_not_needs_attention"
    assert f"robot 0·{slot} of 'stand-A' is ready" in r.json()["message"]
    assert _data(dash, cid)["todo"]["items"] == []

    other = (slot + 1) % 3
    r = post(f"{wafer0}/robots/{other}/broken", {"reason": "front-left leg snapped"})
    assert r.status_code == 200 and "marked broken" in r.json()["message"]
    data = _data(dash, cid)
    assert data["wafers"][0]["robots"][other]["status"] == "failed"
    assert data["campaign"]["robot_counts"]["broken"] == 1
    assert f"0:{other}" not in [c["value"] for c in data["choices"]["broken"]]


def test_the_best_robot_carries_its_controller_with_units(dash: Any) -> None:
    r = dash.client.post(
        "/api/v1/campaigns", json=campaign_body(wafer_capacity=2, trials_per_robot=3), headers=dash.h()
    )
    cid = r.json()["id"]
    ScriptedWorker(dash.client, dash.tokens["worker"], plan=dash.plan).tune(cid, 3)
    sign_in(dash.client, dash.tokens["staff"])
    data = _data(dash, cid)
    best = data["campaign"]["best"]
    assert best["reward_unit"] == "m" and data["campaign"]["reward_unit"] == "m"
    assert (best["wafer_index"], best["label"]) == (0, f"0·{best['slot']}")
    trials = dash.client.get(f"/api/v1/robots/{best['id']}/trials", headers=dash.h()).json()["items"]
    top = max((t for t in trials if t["phase"] == "bo"), key=lambda t: t["reward"])
    space = data["campaign"]["controller_space"]
    assert [p["name"] for p in best["controller"]] == [p["name"] for p in space]
    assert [p["unit"] for p in best["controller"]] == [p["unit"] for p in space]
    assert [p["value"] for p in best["controller"]] == pytest.approx(top["controller"], rel=1e-5)


def _all_refused(post: Any, cases: list[tuple[str, dict[str, Any], int, str, str]]) -> None:
    """Each ``(url, body, status, code, text in message)`` is refused as stated."""
    for url, body, status, code, text in cases:
        r = post(url, body)
        assert r.status_code == status and r.json()["code"] == code and text in r.json()["message"], (
            url,
            body,
            r.text,
        )


def test_bad_input_to_the_staff_actions_is_refused_and_writes_nothing(staff: Any) -> None:
    dash, post = staff
    cid = _physical(dash)
    base = f"/dashboard/api/campaigns/{cid}/wafers"
    before = _state(dash, cid)
    cases: list[tuple[str, dict[str, Any], int, str, str]] = [
        ("/dashboard/api/campaigns/999/wafers/0/order", {}, 404, "campaign_not_found", "999"),
        (
            f"{base}/7/order",
            {},
            404,
            "wafer_not_found",
            "campaign 'stand-A' has no wafer 7 (it has wafers 0–0)",
        ),
        (f"{base}/-1/order", {}, 422, "greater_than_equal", "index"),
        (f"{base}/zero/order", {}, 422, "int_parsing", "index"),
        (f"{base}/0/order", {"notes": "x", "purchase": "1"}, 422, "extra_forbidden", "purchase"),
        (f"{base}/0/order", {"po": "P" * 65}, 422, "form_invalid", "po: String should have at most 64"),
        (f"{base}/0/fabricated", {}, 409, "invalid_transition", "wafer 0 of 'stand-A' is proposed"),
        (f"{base}/0/fabrication", {"reason": "x"}, 409, "invalid_transition", "it can be amended only when"),
        (f"{base}/0/cancel", {"reason": "fab down"}, 409, "confirm_required", "Cancel wafer 0?"),
        (f"{base}/0/cancel", {"confirm": "maybe"}, 422, "bool_parsing", "confirm"),
        (
            f"{base}/0/robots/5/return",
            {"reason": "x"},
            404,
            "robot_not_found",
            "has no slot 5 (its slots: 0, 1, 2)",
        ),
        (
            f"{base}/0/robots/0/return",
            {"reason": "x"},
            409,
            "robot_not_needs_attention",
            "robot 0·0 of 'stand-A'",
        ),
        (f"{base}/0/robots/0/broken", {"reason": "x"}, 409, "robot_not_in_test", "wafer 0 slot 0"),
        (f"{base}/0/robots/0/broken", {"reason": "  "}, 422, "form_invalid", "reason: say why"),
        (f"{base}/0/robots/0/trials", {"reward": "abc"}, 422, "form_invalid", "'abc' is not a number"),
    ]
    _all_refused(post, cases)
    assert _state(dash, cid) == before

    assert post(f"{base}/0/order", {}).status_code == 200
    assert post(f"{base}/0/fabricated", {"defective_slots": ""}).status_code == 200
    before = _state(dash, cid)
    _all_refused(
        post,
        [
            (f"{base}/0/fabrication", {"defective_slots": "1"}, 422, "form_invalid", "reason: say why"),
            (
                f"{base}/0/fabrication",
                {"defective_slots": "9", "reason": "x"},
                422,
                "slot_out_of_range",
                "9 is not",
            ),
            (
                f"{base}/0/fabrication",
                {"defective_slots": "0,1,2", "reason": "x"},
                409,
                "confirm_required",
                "Every",
            ),
            (f"{base}/0/fabricated", {"defective_slots": "1"}, 409, "invalid_transition", "is fabricated"),
            (f"{base}/0/order", {}, 409, "invalid_transition", "it can be ordered only when proposed"),
        ],
    )
    assert _state(dash, cid) == before
    sheet = dash.client.get(f"/dashboard/campaigns/{cid}/wafers/3/order-sheet.csv")
    assert sheet.status_code == 404 and "has no wafer 3" in sheet.text
