"""The campaign page's data: cards, Fig. 3 series, Fig. 4 GP slices, learning curves, ETags, lists,
downloads."""

from __future__ import annotations

import csv
import io
import itertools
import json
from typing import Any

import numpy as np
import pytest
from dash_helpers import ScriptedWorker, campaign_body, sign_in, wafers_of

from optimizer.gp import GaussianProcess
from optimizer.space import Space
from service import order_sheet
from service.dashboard import routes
from service.dashboard.gp_slices import GRID, SLICES


def _campaign(dash: Any, **overrides: Any) -> int:
    r = dash.client.post("/api/v1/campaigns", json=campaign_body(**overrides), headers=dash.h())
    assert r.status_code == 201, r.text
    return r.json()["id"]


def _data(dash: Any, cid: int, **headers: str) -> Any:
    return dash.client.get(f"/dashboard/api/campaigns/{cid}/data", headers=headers)


def _all_trials(dash: Any, cid: int) -> list[dict[str, Any]]:
    return dash.client.get(f"/api/v1/campaigns/{cid}/trials?limit=1000", headers=dash.h()).json()["items"]


def test_cards_follow_the_worker_and_mark_defective_slots(dash: Any) -> None:
    cid = _campaign(dash, auto_fabricate=False, wafer_capacity=3, trials_per_robot=4)
    csrf = sign_in(dash.client, dash.tokens["staff"])
    wafer = _data(dash, cid).json()["wafers"][0]
    assert [r["status"] for r in wafer["robots"]] == ["awaiting_fabrication"] * 3
    post = {"X-CSRF-Token": csrf}
    assert (
        dash.client.post(f"/dashboard/api/campaigns/{cid}/wafers/0/order", json={}, headers=post).status_code
        == 200
    )
    r = dash.client.post(
        f"/dashboard/api/campaigns/{cid}/wafers/0/fabricated", json={"defective_slots": "1"}, headers=post
    )
    assert r.status_code == 200 and "defective: slot 1" in r.json()["message"]

    worker = ScriptedWorker(dash.client, dash.tokens["worker"], plan=dash.plan, name="lab-pc-3/1")
    grant = worker.claim(cid)
    worker.post_trial()
    worker.post_trial()
    card = _data(dash, cid).json()["wafers"][0]
    robots = {r["slot"]: r for r in card["robots"]}
    assert card["status"] == "testing"
    assert robots[1]["status"] == "defective"
    claimed = next(r for r in card["robots"] if r["id"] == grant["robot"]["id"])
    assert (
        claimed["status"] == "claimed" and claimed["claimed_by"] == "lab-pc-3/1" and claimed["n_trials"] == 2
    )
    best_any = max(t["reward"] for t in _all_trials(dash, cid))
    assert claimed["best_reward_any"] == pytest.approx(best_any, rel=1e-5)


def test_fig3_series_and_learning_curves_match_the_trials(dash: Any) -> None:
    cid = _campaign(dash, wafer_capacity=3, wafer_budget=3, trials_per_robot=4)
    worker = ScriptedWorker(dash.client, dash.tokens["worker"], plan=dash.plan)
    for _ in range(7):  # wafers 0 and 1, and one robot of wafer 2
        worker.tune(cid, 4)
    sign_in(dash.client, dash.tokens["staff"])
    data = _data(dash, cid).json()
    wafers = wafers_of(dash.client, cid, dash.tokens["staff"])
    trials = _all_trials(dash, cid)

    best, expected = None, []
    for k, w in enumerate(wafers, start=1):
        tuned = [r["best_reward"] for r in w["robots"] if r["status"] == "done"]
        if tuned:
            best = max([*tuned, best] if best is not None else tuned)
            expected.append([k, best])
    got = data["progress"]["cycles"]
    assert [p[0] for p in got] == [p[0] for p in expected] == [1, 2, 3]
    assert np.allclose([p[1] for p in got], [p[1] for p in expected], rtol=1e-5)

    experiments = data["progress"]["experiments"]
    running = np.maximum.accumulate([t["reward"] for t in trials])
    assert experiments[-1][0] == len(trials) == 28
    for x, y in experiments:
        assert y == pytest.approx(running[x - 1], rel=1e-5)
    assert all(b[1] > a[1] for a, b in itertools.pairwise(experiments[:-1]))  # change points only

    morph = data["progress"]["morphologies"]
    assert morph[-1][0] == 7 and morph[-1][1] == pytest.approx(data["campaign"]["best"]["reward"], rel=1e-5)

    assert len(data["curves"]) == 7
    for curve in data["curves"]:
        mine = [t["reward"] for t in trials if t["robot_id"] == curve["robot_id"]]
        assert curve["points"][-1] == [3, pytest.approx(max(mine), rel=1e-5)]
        ys = [p[1] for p in curve["points"]]
        assert ys == sorted(ys)
    assert data["campaign"]["wafers_complete"] == 2 and data["campaign"]["trials"] == 28
    assert data["order_sheet"]["wafer_index"] == 2 and len(data["order_sheet"]["rows"]) == 3


def test_gp_slices_are_the_optimizers_gp_through_the_best_morphology(dash: Any, monkeypatch: Any) -> None:
    # A request never waits for the fit here, as on a loaded machine where it takes longer than
    # GP_WAIT_S: the test waits for it itself (it once failed under load).
    monkeypatch.setattr(routes, "GP_WAIT_S", 0.0)
    cid = _campaign(dash, wafer_capacity=3, trials_per_robot=3)
    worker = ScriptedWorker(dash.client, dash.tokens["worker"], plan=dash.plan)
    sign_in(dash.client, dash.tokens["staff"])
    worker.tune(cid, 3)
    worker.tune(cid, 3)
    gp = _data(dash, cid).json()["gp"]
    assert not gp["available"] and "3 robots" in gp["reason"]
    for _ in range(4):
        worker.tune(cid, 3)
    assert _data(dash, cid).json()["gp"]["pending"]  # the request started the fit of this state
    assert SLICES.wait(60)
    gp = _data(dash, cid).json()["gp"]
    assert gp["available"] and gp["fresh"] and gp["n"] == 6
    robots = [
        r
        for w in wafers_of(dash.client, cid, dash.tokens["staff"])
        for r in w["robots"]
        if r["status"] == "done"
    ]
    robots.sort(key=lambda r: r["id"])
    best = max(robots, key=lambda r: r["best_reward"])
    assert np.allclose(gp["best"], best["morphology"])
    assert len(gp["slices"]) == 3
    assert [(s["x"], s["y"]) for s in gp["slices"]] == [(0, 1), (0, 2), (1, 2)]
    s = gp["slices"][0]
    assert np.asarray(s["mean"]).shape == (GRID, GRID) and np.asarray(s["std"]).shape == (GRID, GRID)
    assert s["fixed"] == {"2": pytest.approx(best["morphology"][2])}
    assert np.min(s["std"]) >= 0

    # Refit independently with optimizer.GaussianProcess: the same numbers at a grid point.
    space = Space.from_dicts(
        dash.client.get(f"/api/v1/campaigns/{cid}", headers=dash.h()).json()["morphology_space"]
    )
    X = np.array([r["morphology"] for r in robots])
    y = np.array([r["best_reward"] for r in robots])
    model = GaussianProcess().fit(space.to_unit(X), y, rng=np.random.default_rng(0))
    ix, iy = 7, 18
    q = np.array([[s["xs"][ix], s["ys"][iy], best["morphology"][2]]])
    mean, std = model.predict(space.to_unit(q))
    assert s["mean"][iy][ix] == pytest.approx(mean[0], rel=1e-3, abs=1e-4)
    assert s["std"][iy][ix] == pytest.approx(std[0], rel=1e-3, abs=1e-4)


def test_polls_get_304_until_something_changes_and_pending_fits_are_not_frozen(
    dash: Any, monkeypatch: Any
) -> None:
    cid = _campaign(dash, wafer_capacity=3, trials_per_robot=3)
    worker = ScriptedWorker(dash.client, dash.tokens["worker"], plan=dash.plan)
    for _ in range(3):
        worker.tune(cid, 3)
    sign_in(dash.client, dash.tokens["staff"])
    monkeypatch.setattr(routes, "GP_WAIT_S", 0.0)
    SLICES.clear()
    first = _data(dash, cid)
    assert first.status_code == 200 and first.headers["etag"].endswith(
        '.p"'
    )  # the fit runs in the background
    assert first.json()["gp"]["pending"]
    SLICES.wait(60)
    second = _data(dash, cid, **{"If-None-Match": first.headers["etag"]})
    assert (
        second.status_code == 200
        and second.headers["etag"].endswith('.f"')
        and second.json()["gp"]["available"]
    )
    assert second.headers["content-security-policy"].startswith("default-src 'self'")
    third = _data(dash, cid, **{"If-None-Match": second.headers["etag"]})
    assert third.status_code == 304 and third.content == b""

    worker.claim(cid)
    worker.post_trial()
    fourth = _data(dash, cid, **{"If-None-Match": second.headers["etag"]})
    assert fourth.status_code == 200 and fourth.headers["etag"] != second.headers["etag"]
    assert fourth.json()["campaign"]["trials"] == 10


def test_campaign_list_shows_progress_and_best(dash: Any) -> None:
    a = _campaign(dash, name="alpha", wafer_capacity=2, wafer_budget=2, trials_per_robot=2)
    _campaign(dash, name="beta", strategy="random")
    worker = ScriptedWorker(dash.client, dash.tokens["worker"], plan=dash.plan)
    worker.tune(a, 2)
    worker.tune(a, 2)
    sign_in(dash.client, dash.tokens["staff"])
    page = dash.client.get("/dashboard/")
    assert page.status_code == 200
    text = page.text
    assert text.index(">beta<") < text.index(">alpha<")  # newest first
    best = dash.client.get(f"/api/v1/campaigns/{a}", headers=dash.h()).json()["best"]["reward"]
    assert f"{best:.4g}" in text
    assert "1 / 2" in text and "0 / 4" in text and "random" in text


def test_a_mixed_fidelity_campaign_marks_simulated_trials_and_plots_physical_results(dash: Any) -> None:
    body = campaign_body(name="mixed", wafer_capacity=2, trials_per_robot=4, evaluators=["sim", "command"])
    body.pop("results_fidelity")  # the default of a campaign with a stand: physical
    r = dash.client.post("/api/v1/campaigns", json=body, headers=dash.h())
    assert r.status_code == 201 and r.json()["results_fidelity"] == "physical", r.text
    cid = r.json()["id"]
    # The stand's driver runs the simulator first (a sim *worker* is given no robot here: the campaign
    # counts physical trials only and has no sim pass), then gives the robot back.
    sim = ScriptedWorker(
        dash.client,
        dash.tokens["worker"],
        plan=dash.plan,
        name="stand-1",
        evaluator="command",
        provenance={"kind": "sim", "config_hash": "dashboard-test"},
    )
    grant = sim.claim(cid)
    sim.post_trial()
    sim.post_trial()
    r = dash.client.post(
        f"/api/v1/claims/{grant['claim_id']}/release", json={"epoch": grant["epoch"]}, headers=sim.headers
    )
    assert r.status_code == 200, r.text
    stand = ScriptedWorker(
        dash.client, dash.tokens["worker"], plan=dash.plan, name="stand-1", evaluator="command"
    )
    stand.claim(cid)
    physical = [stand.post_trial()["reward"], stand.post_trial()["reward"]]
    robot = stand.complete()
    sign_in(dash.client, dash.tokens["staff"])
    data = _data(dash, cid).json()
    c = data["campaign"]
    assert c["results_fidelity"] == "physical" and c["mixed_fidelity"] is True and c["trials"] == 4
    assert c["best"]["fidelity"] == "physical" and c["best"]["reward"] == robot["best_reward"]
    (card,) = [r for w in data["wafers"] for r in w["robots"] if r["id"] == robot["id"]]
    assert card["n_simulated"] == 2 and card["n_trials"] == 4
    # the plotted results are the physical trials only
    assert [p[1] for p in data["progress"]["experiments"]][-1] == max(physical)
    (curve,) = data["curves"]
    assert curve["points"][0][0] == 2  # the stand's first trial, index 2
    page = dash.client.get(f"/dashboard/campaigns/{cid}")
    assert page.status_code == 200 and 'id="stat-results-fidelity"' in page.text
    assert "physical trials" in page.text


def test_downloads_reuse_the_service_exports(dash: Any) -> None:
    cid = _campaign(dash, wafer_capacity=2, trials_per_robot=2)
    ScriptedWorker(dash.client, dash.tokens["worker"], plan=dash.plan).tune(cid, 2)
    sign_in(dash.client, dash.tokens["staff"])
    doc = dash.client.get(f"/dashboard/campaigns/{cid}/export.json")
    assert doc.status_code == 200 and "attachment" in doc.headers["content-disposition"]
    api = dash.client.get(f"/api/v1/campaigns/{cid}/export", headers=dash.h()).json()
    mine = json.loads(doc.text)
    assert mine["format"] == api["format"] and len(mine["wafers"]) == len(api["wafers"])
    rows = list(
        csv.DictReader(
            io.StringIO(dash.client.get(f"/dashboard/campaigns/{cid}/export.csv?level=trials").text)
        )
    )
    assert len(rows) == 2
    assert dash.client.get(f"/dashboard/campaigns/{cid}/export.csv?level=bogus").status_code == 422
    wafer = wafers_of(dash.client, cid, dash.tokens["staff"])[0]["id"]
    sheet = dash.client.get(f"/dashboard/campaigns/{cid}/wafers/0/order-sheet.csv")
    assert sheet.status_code == 200 and sheet.headers["content-type"].startswith("text/csv")
    name = order_sheet.file_name("dashboard test", 0, "csv")
    assert f'attachment; filename="{name}"' == sheet.headers["content-disposition"]
    sheet_json = dash.client.get(f"/dashboard/campaigns/{cid}/wafers/0/order-sheet.json")
    assert sheet_json.status_code == 200 and sheet_json.json()["wafer_id"] == wafer
    printable = dash.client.get(f"/dashboard/campaigns/{cid}/wafers/0/order-sheet.html")
    assert printable.status_code == 200 and printable.headers["content-type"].startswith("text/html")
    assert printable.headers["content-security-policy"].startswith("default-src 'none'")
    assert dash.client.get(f"/dashboard/campaigns/{cid}/wafers/0/order-sheet.pdf").status_code == 422
    missing = dash.client.get(f"/dashboard/campaigns/{cid}/wafers/9/order-sheet.csv")
    assert missing.status_code == 404 and "has no wafer 9 (it has wafers 0–" in missing.text
    missing = dash.client.get("/dashboard/campaigns/999/export.json")
    assert missing.status_code == 404 and "campaign 999 does not exist" in missing.text
    assert missing.headers["content-type"].startswith("text/html")


def test_static_files_are_a_fixed_list(dash: Any) -> None:
    js = dash.client.get("/dashboard/static/campaign.js")
    assert js.status_code == 200 and js.headers["content-type"].startswith("text/javascript")
    assert js.headers["cache-control"] == "no-cache"
    versioned = dash.client.get(routes.static_url("campaign.js"))
    assert "immutable" in versioned.headers["cache-control"]
    assert (
        dash.client.get(
            "/dashboard/static/campaign.js", headers={"If-None-Match": js.headers["etag"]}
        ).status_code
        == 304
    )
    for name in ("..%2Froutes.py", "routes.py", "nope.js", "%2e%2e%2fschemas.py"):
        assert dash.client.get(f"/dashboard/static/{name}").status_code == 404, name
