"""The dashboard of a mixed-fidelity campaign with a sim pass (issue 15, item 3): each robot's physical
trials and its sim pass progress apart, and the campaign's learned sim-to-physical correlation
(``service.dashboard.correlation``), in the data endpoint, the page, and a real browser."""

from __future__ import annotations

import math
import uuid
from typing import Any

import pytest
from dash_helpers import campaign_body, controller_at, sign_in

from service.dashboard.correlation import CORRELATIONS, MIN_PER_FIDELITY

SIM_BUDGET = 6
PHYSICAL_BUDGET = 6


def _body(**overrides: Any) -> dict[str, Any]:
    return (
        campaign_body(
            name="sim to real",
            wafer_capacity=3,
            trials_per_robot=PHYSICAL_BUDGET,
            n_init_controllers=2,
            evaluators=["sim", "command"],
            results_fidelity="physical",
            sim_trials_per_robot=SIM_BUDGET,
        )
        | overrides
    )


def _bump(u: float) -> float:
    """The simulated reward of a controller at fraction ``u`` of each range."""
    return math.exp(-(((u - 0.6) / 0.2) ** 2))


class _Rig:
    """A worker of one evaluator kind posting trials of a known reward over HTTP."""

    def __init__(self, client: Any, token: str, evaluator: str) -> None:
        self.client, self.evaluator = client, evaluator
        self.headers = {"Authorization": f"Bearer {token}"}

    def claim(self, campaign_id: int) -> dict[str, Any] | None:
        body = {
            "worker_name": f"rig-{self.evaluator}",
            "campaign_id": campaign_id,
            "evaluator": self.evaluator,
        }
        r = self.client.post("/api/v1/claims", json=body, headers=self.headers)
        if r.status_code == 204:
            return None
        assert r.status_code == 201, r.text
        return dict(r.json())

    def run(self, grant: dict[str, Any], n: int) -> None:
        """``n`` trials after the robot's posted ones (a physical reward is 3 x simulated - 1), then
        complete."""
        start = len(grant["trials"])
        for k in range(n):
            u = 0.05 + 0.9 * ((k * 0.37 + 0.11 * grant["robot"]["slot"]) % 1.0)
            reward = _bump(u) if self.evaluator == "sim" else 3.0 * _bump(u) - 1.0
            body = {
                "epoch": grant["epoch"],
                "trial_id": str(uuid.uuid4()),
                "index": start + k,
                "controller": controller_at(grant["campaign"], u),
                "reward": round(reward, 6),
                "phase": "init",
                "provenance": {"kind": "sim"}
                if self.evaluator == "sim"
                else {"kind": "real", "station": "s1"},
            }
            r = self.client.post(
                f"/api/v1/claims/{grant['claim_id']}/trials", json=body, headers=self.headers
            )
            assert r.status_code == 201, r.text
        r = self.client.post(
            f"/api/v1/claims/{grant['claim_id']}/complete",
            json={"epoch": grant["epoch"]},
            headers=self.headers,
        )
        assert r.status_code == 200, r.text


def _fill(client: Any, tokens: dict[str, str], campaign_id: int) -> dict[str, int]:
    """Every robot's sim pass, then two robots on the stand; returns the stand's robots by slot."""
    sim = _Rig(client, tokens["worker"], "sim")
    while (grant := sim.claim(campaign_id)) is not None:
        sim.run(grant, SIM_BUDGET)
    stand = _Rig(client, tokens["worker"], "command")
    tested = {}
    for _ in range(2):
        grant = stand.claim(campaign_id)
        assert grant is not None and len(grant["trials"]) == SIM_BUDGET  # the stand takes pre-tuned ones
        stand.run(grant, PHYSICAL_BUDGET)
        tested[grant["robot"]["slot"]] = grant["robot"]["id"]
    return tested


def _data(dash: Any, cid: int) -> dict[str, Any]:
    r = dash.client.get(f"/dashboard/api/campaigns/{cid}/data")
    assert r.status_code == 200, r.text
    return dict(r.json())


def test_the_data_shows_both_fidelities_the_sim_pass_and_the_learned_correlation(dash: Any) -> None:
    CORRELATIONS.clear()
    r = dash.client.post("/api/v1/campaigns", json=_body(), headers=dash.h())
    assert r.status_code == 201, r.text
    cid = r.json()["id"]
    sign_in(dash.client, dash.tokens["staff"])
    data = _data(dash, cid)
    assert data["campaign"]["sim_trials_per_robot"] == SIM_BUDGET
    assert data["correlation"]["available"] is False
    assert data["correlation"]["reason"].startswith(
        f"not enough data: learned once the campaign has {MIN_PER_FIDELITY}"
    )
    assert [r["sim_pass"] for r in data["wafers"][0]["robots"]] == [{"done": 0, "budget": SIM_BUDGET}] * 3

    # one sim pass: still not enough data (no physical trial), and its progress is shown
    sim = _Rig(dash.client, dash.tokens["worker"], "sim")
    grant = sim.claim(cid)
    assert grant is not None
    sim.run(grant, SIM_BUDGET)
    data = _data(dash, cid)
    (card,) = [r for r in data["wafers"][0]["robots"] if r["id"] == grant["robot"]["id"]]
    assert card["sim_pass"] == {"done": SIM_BUDGET, "budget": SIM_BUDGET}
    assert card["n_simulated"] == SIM_BUDGET and card["n_physical"] == 0 and card["status"] == "ready"
    assert "(6 and 0 so far)" in data["correlation"]["reason"]

    tested = _fill(dash.client, dash.tokens, cid)
    first = _data(dash, cid)["correlation"]  # starts the fit, in the background
    assert CORRELATIONS.wait(60)
    assert first["available"] is False or first["fresh"] is True, first
    data = _data(dash, cid)
    corr = data["correlation"]
    assert corr["available"] is True and corr["fresh"] is True, corr
    assert corr["n_simulated"] == 3 * SIM_BUDGET and corr["n_physical"] == 2 * PHYSICAL_BUDGET
    assert 0.5 < corr["rho"] < 1.0, corr  # physical = 3 x simulated - 1: strongly correlated
    for card in data["wafers"][0]["robots"]:
        assert card["n_simulated"] == SIM_BUDGET and card["sim_pass"]["done"] == SIM_BUDGET
        assert card["n_physical"] == (PHYSICAL_BUDGET if card["id"] in tested.values() else 0)
    # the results are physical: the best is a stand's
    assert data["campaign"]["best"]["fidelity"] == "physical"
    assert data["campaign"]["best"]["reward"] <= 2.0 + 1e-9

    # a campaign of one fidelity has no correlation and no sim pass
    r = dash.client.post(
        "/api/v1/campaigns", json=campaign_body(name="sim only", evaluators=["sim"]), headers=dash.h()
    )
    plain = _data(dash, r.json()["id"])
    assert plain["correlation"] is None and plain["campaign"]["sim_trials_per_robot"] == 0
    assert all(rb["sim_pass"] is None for rb in plain["wafers"][0]["robots"])


def test_the_page_renders_the_sim_pass_and_the_correlation_stats(dash: Any) -> None:
    mixed = dash.client.post("/api/v1/campaigns", json=_body(), headers=dash.h()).json()["id"]
    plain = dash.client.post(
        "/api/v1/campaigns", json=campaign_body(name="plain", evaluators=["sim"]), headers=dash.h()
    ).json()["id"]
    sign_in(dash.client, dash.tokens["staff"])
    page = dash.client.get(f"/dashboard/campaigns/{mixed}")
    assert page.status_code == 200
    assert 'id="stat-sim-pass"' in page.text and f"{SIM_BUDGET} sim + {PHYSICAL_BUDGET} physical" in page.text
    assert 'id="stat-correlation"' in page.text
    page = dash.client.get(f"/dashboard/campaigns/{plain}")
    assert page.status_code == 200
    assert 'id="stat-sim-pass"' not in page.text and 'id="stat-correlation"' not in page.text


@pytest.mark.browser
@pytest.mark.slow
@pytest.mark.timeout(300)
def test_the_sim_pass_and_the_correlation_in_chromium(live_server: Any, browser: Any) -> None:
    with live_server.client() as http:
        staff = {"Authorization": f"Bearer {live_server.tokens['staff']}"}
        r = http.post("/api/v1/campaigns", json=_body(), headers=staff)
        assert r.status_code == 201, r.text
        cid = r.json()["id"]
        tested = _fill(http, live_server.tokens, cid)
        context = browser.new_context(viewport={"width": 1400, "height": 1000})
        page = context.new_page()
        problems: list[str] = []
        page.on("pageerror", lambda exc: problems.append(f"pageerror: {exc}"))
        page.goto(f"{live_server.url}/dashboard/login", timeout=30_000)
        page.fill("input[name=token]", live_server.tokens["staff"])
        page.click("button[type=submit]")
        page.wait_for_url(lambda url: url.endswith("/dashboard/"), timeout=15_000)
        page.goto(f"{live_server.url}/dashboard/campaigns/{cid}", timeout=30_000)
        page.wait_for_function(
            "() => /^ρ = -?[0-9.]+$/.test(document.querySelector('#stat-correlation')?.textContent || '')",
            timeout=60_000,
        )
        rho = float(page.text_content("#stat-correlation").split("=")[1])
        assert 0.5 < rho <= 1.0  # two decimals: 0.996 shows as 1.00
        assert "from 18 simulated and 12 physical trials" in page.text_content("#stat-correlation-note")
        # per robot: physical trials against the stand's budget, the sim pass beside them
        for slot, robot_id in tested.items():
            row = f'#wafer-cards tr[data-robot-id="{robot_id}"]'
            assert page.text_content(f"{row} .trials") == f"{PHYSICAL_BUDGET}/{PHYSICAL_BUDGET}", slot
            assert page.text_content(f"{row} .sim-pass") == f"sim pass {SIM_BUDGET}/{SIM_BUDGET}"
        waiting = page.locator("#wafer-cards tr.robot.status-ready")
        assert waiting.count() == 1
        assert waiting.locator(".trials").text_content() == f"0/{PHYSICAL_BUDGET}"
        assert waiting.locator(".sim-pass.sim-pass-done").count() == 1
        assert not problems, problems
        context.close()
