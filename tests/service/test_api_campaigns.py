"""Campaign and wafer API: validation, the lifecycle to completion, defects, order sheets, cancel."""

from __future__ import annotations

import csv
import io

import pytest
from service_helpers import Api, run_worker, small_campaign, tune_robot


@pytest.mark.parametrize(
    ("patch", "field"),
    [
        ({"wafer_capacity": 0}, "wafer_capacity"),
        ({"strategy": "genetic"}, "strategy"),
        ({"morphology_space": [{"name": "a", "low": 2.0, "high": 1.0}]}, "morphology_space"),
        (
            {"morphology_space": [{"name": "a", "low": 0, "high": 1}, {"name": "a", "low": 0, "high": 1}]},
            "morphology_space",
        ),
        ({"morphology_space": []}, "morphology_space"),
        ({"n_init_controllers": 9, "trials_per_robot": 4}, "n_init_controllers"),
        ({"status": "complete"}, "status"),
        ({"name": ""}, "name"),
    ],
)
def test_create_rejects_bad_input_with_422_and_writes_nothing(api: Api, patch: dict, field: str) -> None:
    r = api.post("/api/v1/campaigns", small_campaign(**patch))
    assert r.status_code == 422, r.text
    body = r.json()
    assert set(body) >= {"code", "message"}
    assert field in r.text
    assert api.get("/api/v1/campaigns").json()["items"] == []


def test_create_proposes_wafer_zero_with_paper_defaults(api: Api) -> None:
    r = api.post("/api/v1/campaigns", {"name": "defaults"})
    assert r.status_code == 201, r.text
    c = r.json()
    assert c["status"] == "active" and c["wafer_capacity"] == 5 and c["wafer_budget"] == 6
    assert [p["name"] for p in c["morphology_space"]] == [
        "leg_scale_front",
        "leg_scale_mid",
        "leg_scale_rear",
    ]
    assert len(c["controller_space"]) == 8 and c["counts"]["wafers"] == 1 and c["counts"]["robots"] == 5
    wafers = api.get(f"/api/v1/campaigns/{c['id']}/wafers").json()["items"]
    assert len(wafers) == 1 and wafers[0]["index"] == 0 and wafers[0]["status"] == "proposed"
    for robot in wafers[0]["robots"]:
        assert robot["status"] == "awaiting_fabrication"
        assert all(0.7 <= v <= 1.4 for v in robot["morphology"])
    # nothing is claimable before fabrication
    assert api.post("/api/v1/claims", {}, role="worker").status_code == 204


def test_same_seed_same_first_wafer(api: Api) -> None:
    a = api.post("/api/v1/campaigns", small_campaign(seed=11)).json()
    b = api.post("/api/v1/campaigns", small_campaign(seed=11)).json()
    c = api.post("/api/v1/campaigns", small_campaign(seed=12)).json()

    def morph(cid: int) -> list:
        return [
            r["morphology"] for r in api.get(f"/api/v1/campaigns/{cid}/wafers").json()["items"][0]["robots"]
        ]

    assert morph(a["id"]) == morph(b["id"]) != morph(c["id"])


def test_lifecycle_to_completion_reports_best_robot(api: Api) -> None:
    c = api.post("/api/v1/campaigns", small_campaign(wafer_budget=3)).json()
    tuned = run_worker(api)
    assert tuned == 9
    c = api.get(f"/api/v1/campaigns/{c['id']}").json()
    assert c["status"] == "complete" and c["completed_at"] is not None
    wafers = api.get(f"/api/v1/campaigns/{c['id']}/wafers").json()["items"]
    assert [w["index"] for w in wafers] == [0, 1, 2]
    assert all(w["status"] == "complete" for w in wafers)
    robots = [r for w in wafers for r in w["robots"]]
    assert all(r["status"] == "done" and r["n_trials"] == 4 and r["attempts"] == 1 for r in robots)
    # best_reward is over bo trials: morph + 0.1 * 3 (index 3 is the last bo trial)
    for r in robots:
        assert r["best_reward"] == pytest.approx(sum(r["morphology"]) + 0.3)
    best = max(robots, key=lambda r: r["best_reward"])
    assert c["best"]["robot_id"] == best["id"]
    assert c["best"]["reward"] == best["best_reward"]
    assert len(c["best"]["controller"]) == 8
    assert c["counts"] == {"wafers": 3, "robots": 9, "robots_done": 9, "trials": 36}
    # later wafers come from the GP, not another initial draw: they differ from wafer 0
    assert wafers[1]["robots"][0]["morphology"] != wafers[0]["robots"][0]["morphology"]
    assert api.post("/api/v1/claims", {}, role="worker").status_code == 204


def test_manual_flow_order_fabricate_with_defects(api: Api) -> None:
    c = api.post("/api/v1/campaigns", small_campaign(auto_fabricate=False, wafer_budget=2)).json()
    w0 = api.get(f"/api/v1/campaigns/{c['id']}/wafers").json()["items"][0]
    # fabrication before ordering is an illegal transition
    r = api.post(f"/api/v1/wafers/{w0['id']}/fabricated", {"defective_slots": []})
    assert r.status_code == 409 and r.json()["code"] == "invalid_transition"
    r = api.post(f"/api/v1/wafers/{w0['id']}/order", {"notes": "PO 1"})
    assert r.status_code == 200 and r.json()["status"] == "ordered"
    assert api.post(f"/api/v1/wafers/{w0['id']}/order", {}).json()["code"] == "invalid_transition"
    r = api.post(f"/api/v1/wafers/{w0['id']}/fabricated", {"defective_slots": [7]})
    assert r.status_code == 422 and r.json()["code"] == "slot_out_of_range"
    r = api.post(f"/api/v1/wafers/{w0['id']}/fabricated", {"defective_slots": [1]})
    assert r.status_code == 200, r.text
    statuses = [rb["status"] for rb in r.json()["robots"]]
    assert statuses == ["ready", "defective", "ready"]
    assert run_worker(api) == 2
    wafers = api.get(f"/api/v1/campaigns/{c['id']}/wafers").json()["items"]
    assert wafers[0]["status"] == "complete" and len(wafers) == 2 and wafers[1]["status"] == "proposed"
    # the defective robot is left out: the planner saw 2 observations (checked via the done set)
    done = [rb for rb in wafers[0]["robots"] if rb["status"] == "done"]
    assert len(done) == 2 and wafers[0]["robots"][1]["best_reward"] is None


def test_all_defective_wafer_completes_and_next_is_proposed(api: Api) -> None:
    c = api.post("/api/v1/campaigns", small_campaign(auto_fabricate=False, wafer_budget=2)).json()
    w0 = api.get(f"/api/v1/campaigns/{c['id']}/wafers").json()["items"][0]
    api.post(f"/api/v1/wafers/{w0['id']}/order")
    r = api.post(f"/api/v1/wafers/{w0['id']}/fabricated", {"defective_slots": [0, 1, 2]})
    assert r.json()["status"] == "complete"
    assert api.plan() == 1
    wafers = api.get(f"/api/v1/campaigns/{c['id']}/wafers").json()["items"]
    assert [w["status"] for w in wafers] == ["complete", "proposed"]


def test_order_sheet_csv_and_json(api: Api) -> None:
    c = api.post("/api/v1/campaigns", small_campaign(auto_fabricate=False)).json()
    w0 = api.get(f"/api/v1/campaigns/{c['id']}/wafers").json()["items"][0]
    r = api.get(f"/api/v1/wafers/{w0['id']}/order-sheet?format=csv")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    rows = list(csv.DictReader(io.StringIO(r.text)))
    assert len(rows) == 3 and [int(x["slot"]) for x in rows] == [0, 1, 2]
    assert float(rows[0]["leg_scale_front [ratio]"]) == pytest.approx(
        w0["robots"][0]["morphology"][0], rel=1e-5
    )
    j = api.get(f"/api/v1/wafers/{w0['id']}/order-sheet?format=json").json()
    assert j["wafer_index"] == 0 and j["slots"][2]["values"]["leg_scale_rear"] == pytest.approx(
        w0["robots"][2]["morphology"][2], rel=1e-5
    )
    assert api.get(f"/api/v1/wafers/{w0['id']}/order-sheet?format=xml").status_code == 422


def test_cancel_wafer_fails_robots_ends_claims_and_proposes_replacement(api: Api) -> None:
    c = api.post("/api/v1/campaigns", small_campaign()).json()
    grant = api.post("/api/v1/claims", {}, role="worker").json()
    w0 = grant["robot"]["wafer_id"]
    r = api.post(f"/api/v1/wafers/{w0}/cancel", {"reason": "fab line down"})
    assert r.status_code == 200 and r.json()["status"] == "cancelled"
    assert all(rb["status"] == "failed" for rb in r.json()["robots"])
    hb = api.post(f"/api/v1/claims/{grant['claim_id']}/heartbeat", {"epoch": grant["epoch"]}, role="worker")
    assert hb.status_code == 409 and hb.json()["code"] == "claim_not_active"
    assert api.plan() == 1
    wafers = api.get(f"/api/v1/campaigns/{c['id']}/wafers").json()["items"]
    assert [w["status"] for w in wafers] == ["cancelled", "fabricated"]
    assert api.post(f"/api/v1/wafers/{w0}/cancel", {}).json()["code"] == "invalid_transition"


def test_cancel_campaign(api: Api) -> None:
    c = api.post("/api/v1/campaigns", small_campaign()).json()
    r = api.post(f"/api/v1/campaigns/{c['id']}/cancel")
    assert r.status_code == 200 and r.json()["status"] == "cancelled"
    assert api.post("/api/v1/claims", {}, role="worker").status_code == 204
    assert api.post(f"/api/v1/campaigns/{c['id']}/cancel").status_code == 409


def test_random_strategy_wafers_are_uniform_draws(api: Api) -> None:
    c = api.post("/api/v1/campaigns", small_campaign(strategy="random", wafer_budget=2)).json()
    grant = api.post("/api/v1/claims", {}, role="worker").json()
    assert grant["campaign"]["contextual"] is False
    tune_robot(api, grant)
    run_worker(api)
    c = api.get(f"/api/v1/campaigns/{c['id']}").json()
    assert c["status"] == "complete" and c["counts"]["robots_done"] == 6


def test_list_campaigns_paginates(api: Api) -> None:
    ids = [api.post("/api/v1/campaigns", small_campaign(name=f"c{i}")).json()["id"] for i in range(3)]
    page = api.get("/api/v1/campaigns?limit=2").json()
    assert [c["id"] for c in page["items"]] == ids[::-1][:2] and page["next_cursor"] == ids[1]
    page2 = api.get(f"/api/v1/campaigns?limit=2&after={page['next_cursor']}").json()
    assert [c["id"] for c in page2["items"]] == [ids[0]] and page2["next_cursor"] is None
    assert api.get("/api/v1/campaigns?limit=5000").status_code == 422


def test_unknown_ids_are_404_with_codes(api: Api) -> None:
    assert api.get("/api/v1/campaigns/999").json()["code"] == "campaign_not_found"
    assert api.get("/api/v1/wafers/999").json()["code"] == "wafer_not_found"
    assert api.get("/api/v1/robots/999").json()["code"] == "robot_not_found"
    r = api.post("/api/v1/claims/999/heartbeat", {"epoch": 1}, role="worker")
    assert r.status_code == 404 and r.json()["code"] == "claim_not_found"
    assert api.get("/api/v1/campaigns/abc").status_code == 422
    assert api.get(f"/api/v1/campaigns/{2**63}").status_code == 422


def test_a_short_campaign_is_accepted_with_the_default_initial_controllers(api: Api) -> None:
    """3 trials per robot on a test stand: the default of 5 random controllers becomes 3, not a 422."""
    body = small_campaign(trials_per_robot=3)
    del body["n_init_controllers"]
    r = api.post("/api/v1/campaigns", body)
    assert r.status_code == 201, r.text
    assert r.json()["n_init_controllers"] == 3
    body = small_campaign(trials_per_robot=30)
    del body["n_init_controllers"]
    assert api.post("/api/v1/campaigns", body).json()["n_init_controllers"] == 5
    # asked for explicitly, more than the trials is still refused
    assert (
        api.post("/api/v1/campaigns", small_campaign(trials_per_robot=3, n_init_controllers=5)).status_code
        == 422
    )
