"""The dashboard in a real browser: headless Chromium on a live uvicorn server, with a scripted worker
posting trials over HTTP while the page is open."""

from __future__ import annotations

import os
import re
import shutil
import time
from pathlib import Path
from typing import Any

import pytest
from dash_helpers import ScriptedWorker, campaign_body, gait_body, wafers_of

pytestmark = [pytest.mark.browser, pytest.mark.slow, pytest.mark.timeout(300)]

HOSTILE_NAME = '<img src=x onerror="window.__xss=1"> Hexapod & "co"'
HOSTILE_WORKER = "<script>window.__xss=2</script>"
DOCS_SCREENSHOT = "docs/results/dashboard.png"


def _fill_campaign(http: Any, tokens: dict[str, str]) -> dict[str, Any]:
    staff = {"Authorization": f"Bearer {tokens['staff']}"}
    r = http.post(
        "/api/v1/campaigns",
        json=campaign_body(name=HOSTILE_NAME, notes="bench run <b>not bold</b>", wafer_budget=5),
        headers=staff,
    )
    assert r.status_code == 201, r.text
    campaign_id = r.json()["id"]
    worker = ScriptedWorker(http, tokens["worker"], name=HOSTILE_WORKER, wait_s=30.0)
    for _ in range(15):  # wafers 0-2 fully tuned
        assert worker.tune(campaign_id, 8) is not None
    best = http.get(f"/api/v1/campaigns/{campaign_id}", headers=staff).json()["best"]
    r = http.put(f"/api/v1/robots/{best['robot_id']}/gait", json=gait_body(), headers=staff)
    assert r.status_code == 200, r.text
    done = [
        rb
        for w in wafers_of(http, campaign_id, tokens["staff"])
        for rb in w["robots"]
        if rb["status"] == "done"
    ]
    top = sorted(done, key=lambda rb: -rb["best_reward"])[:3]
    rewards = [
        [rb["best_reward"] * (1.0 if i == j else 0.7 + 0.1 * i) for j, rb in enumerate(top)] for i in range(3)
    ]
    r = http.put(
        f"/api/v1/campaigns/{campaign_id}/cross-evaluation",
        json={"robot_ids": [rb["id"] for rb in top], "rewards": rewards, "notes": "sim, 1 seed"},
        headers=staff,
    )
    assert r.status_code == 200, r.text
    grant = worker.claim(campaign_id)  # a robot of wafer 3, being tuned
    assert grant is not None
    worker.post_trial()
    worker.post_trial()
    return {"campaign_id": campaign_id, "worker": worker, "robot_id": grant["robot"]["id"], "best": best}


def _console(problems: list[str], message: Any) -> None:
    """Keep console errors, except the network log of the 4xx answers the test provokes on purpose."""
    if message.type == "error" and not re.search(r"status of 4(01|09|22)", message.text):
        problems.append(f"console.error: {message.text}")


def _chart_counts(page: Any) -> dict[str, int]:
    return page.evaluate(
        """() => {
          const out = {};
          for (const id of ["chart-cycles", "chart-morphologies", "chart-experiments", "chart-curves"]) {
            out[id] = document.querySelectorAll(`#${id} path.line`).length;
          }
          out.heatmaps = document.querySelectorAll("#gp-slices svg.heat").length;
          out.heat_cells = document.querySelectorAll("#gp-slices svg.heat .cells rect").length;
          return out;
        }"""
    )


def test_campaign_page_live_in_chromium(live_server: Any, browser: Any, artifacts_dir: Any) -> None:
    with live_server.client() as http:
        state = _fill_campaign(http, live_server.tokens)
        campaign_id, robot_id, worker = state["campaign_id"], state["robot_id"], state["worker"]

        context = browser.new_context(viewport={"width": 1400, "height": 1000})
        page = context.new_page()
        problems: list[str] = []
        page.on("pageerror", lambda exc: problems.append(f"pageerror: {exc}"))
        page.on("console", lambda m: _console(problems, m))

        # Not signed in: the page sends us to the sign-in form, which brings us back.
        page.goto(f"{live_server.url}/dashboard/campaigns/{campaign_id}", timeout=30_000)
        assert "/dashboard/login" in page.url
        page.fill("input[name=token]", "fbl_not-a-real-token")
        page.click("button[type=submit]")
        page.wait_for_selector("#login-message.error", timeout=10_000)
        assert "unknown token" in page.text_content("#login-message")
        page.fill("input[name=token]", live_server.tokens["staff"])
        page.click("button[type=submit]")
        target = f"{live_server.url}/dashboard/campaigns/{campaign_id}"
        page.wait_for_url(lambda url: url == target, timeout=15_000)
        cookie = next(c for c in context.cookies() if c["name"] == "fabloop_session")
        assert cookie["httpOnly"] and cookie["sameSite"] == "Strict"

        # The card of the robot being tuned shows its trials, then follows the worker's posts.
        trials = f'#wafer-cards tr[data-robot-id="{robot_id}"] .trials'
        page.wait_for_function(
            "([sel, want]) => document.querySelector(sel)?.textContent === want",
            arg=[trials, "2/8"],
            timeout=15_000,
        )
        assert page.text_content(f'#wafer-cards tr[data-robot-id="{robot_id}"] .worker') == HOSTILE_WORKER
        worker.post_trial()
        started = time.monotonic()
        page.wait_for_function(
            "([sel, want]) => document.querySelector(sel)?.textContent === want",
            arg=[trials, "3/8"],
            timeout=10_000,
        )
        lag_s = time.monotonic() - started
        experiments_before = page.text_content("#stat-trials")
        worker.post_trial()
        page.wait_for_function(
            "([before]) => document.querySelector('#stat-trials').textContent !== before",
            arg=[experiments_before],
            timeout=10_000,
        )

        # Every chart has drawn: the three Fig. 3 panels, the learning curves, six GP heatmaps.
        page.wait_for_function(
            "() => document.querySelectorAll('#gp-slices svg.heat').length === 6", timeout=30_000
        )
        counts = _chart_counts(page)
        assert all(counts[k] >= 1 for k in ("chart-cycles", "chart-morphologies", "chart-experiments")), (
            counts
        )
        assert counts["chart-curves"] >= 15, counts
        assert counts["heat_cells"] >= 6 * 25 * 25, counts

        # The best robot's gait animation loaded; Table I and the order sheet are shown.
        page.wait_for_function(
            "() => { const i = document.getElementById('gait-img'); return i.src.includes('/gait') && i.complete && i.naturalWidth > 0; }",
            timeout=10_000,
        )
        assert page.locator("#cross-eval table.cross td.diag").count() == 3
        assert page.locator("#order-sheet table tbody tr").count() == 5

        # Hostile names render as text and run nothing.
        assert page.text_content("#campaign-name") == HOSTILE_NAME
        assert page.evaluate("() => window.__xss") is None
        assert page.locator("img[src=x]").count() == 0
        assert "<b>not bold</b>" in page.text_content("#campaign-notes")

        # Forms offer only where they apply (no wafer to order or record here, all auto-fabricated);
        # staff actions answer clearly on bad input, and work on good input.
        for kind in ("order", "fabricate"):
            form = page.locator(f"form:has(select[data-choices={kind}])")
            assert form.locator("select option").count() == 1 and form.locator("select").input_value() == ""
            assert form.locator("button[type=submit]").is_disabled()
        best = state["best"]
        target = next(
            f"{w['index']}:{r['slot']}"
            for w in wafers_of(http, campaign_id, live_server.tokens["staff"])
            for r in w["robots"]
            if r["id"] == best["robot_id"]
        )
        trial = page.locator("form[data-action=trial]")
        trial.locator("select[name=target]").select_option(target)
        trial.locator("input[name=reward]").fill("abc")
        trial.locator("input[name=operator]").fill("A. Liao")
        trial.locator("button[type=submit]").click()
        page.wait_for_function(
            "() => document.querySelector('form[data-action=trial] .message.error')", timeout=10_000
        )
        assert "'abc' is not a number" in trial.locator(".message").text_content()
        trial.locator("input[name=reward]").fill("0.5")
        trial.locator("input[name=operator]").fill("A. Liao")
        trial.locator("button[type=submit]").click()
        page.wait_for_function(
            "() => document.querySelector('form[data-action=trial] .message.ok')", timeout=10_000
        )
        assert "recorded" in trial.locator(".message").text_content()

        page.screenshot(path=str(artifacts_dir / "campaign-full.png"), full_page=True)
        page.evaluate("() => window.scrollTo(0, 0)")
        page.screenshot(path=str(artifacts_dir / "campaign.png"))
        if os.environ.get("FABLOOP_UPDATE_SCREENSHOT") == "1":  # refresh the committed picture
            dest = Path(__file__).resolve().parents[2] / DOCS_SCREENSHOT
            dest.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(artifacts_dir / "campaign.png", dest)
        assert not problems, problems
        assert lag_s < 8.0
        context.close()
