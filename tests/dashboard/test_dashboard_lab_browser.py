"""The dashboard for the lab in a real browser (headless Chromium on a live uvicorn server): the to-do
strip on a physical campaign, forms that offer only what they apply to, the confirm step before a wafer
is spent, and the page at 390 px wide.

``FABLOOP_UPDATE_SCREENSHOTS=1`` also refreshes :data:`SCREENSHOT` (a physical campaign waiting for
staff), committed for the README.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

import pytest
from dash_helpers import ScriptedWorker, campaign_body, wafers_of

pytestmark = [pytest.mark.browser, pytest.mark.slow, pytest.mark.timeout(300)]

ROOT = Path(__file__).resolve().parents[2]
SCREENSHOT = "docs/screenshots/campaign-waiting-for-staff.png"
WAIT_MS = 15_000


def _physical(http: Any, tokens: dict[str, str], **overrides: Any) -> int:
    body = campaign_body(
        name="hexapod-stand-A",
        notes="physical campaign: manual stand 1, command driver on stand 2",
        auto_fabricate=False,
        wafer_capacity=5,
        wafer_budget=3,
        trials_per_robot=4,
        evaluators=["manual", "command"],
    )
    r = http.post(
        "/api/v1/campaigns",
        json={**body, **overrides},
        headers={"Authorization": f"Bearer {tokens['staff']}"},
    )
    assert r.status_code == 201, r.text
    return r.json()["id"]


def _open(
    browser: Any, live_server: Any, campaign_id: int, width: int = 1280, height: int = 900
) -> tuple[Any, Any, list[str]]:
    """A signed-in staff page on the campaign, collecting page errors."""
    context = browser.new_context(viewport={"width": width, "height": height})
    page = context.new_page()
    problems: list[str] = []
    page.on("pageerror", lambda exc: problems.append(f"pageerror: {exc}"))
    page.on(
        "console",
        lambda m: (
            problems.append(f"console.error: {m.text}")
            if m.type == "error" and not re.search(r"status of 4(01|09|22)", m.text)
            else None
        ),
    )
    target = f"{live_server.url}/dashboard/campaigns/{campaign_id}"
    page.goto(target, timeout=30_000)
    page.fill("input[name=token]", live_server.tokens["staff"])
    page.click("button[type=submit]")
    page.wait_for_url(lambda url: url == target, timeout=WAIT_MS)
    page.wait_for_selector("#live-status.ok", timeout=WAIT_MS)
    return context, page, problems


def _strip_titles(page: Any) -> list[str]:
    return page.eval_on_selector_all("#todo-items .todo-title", "els => els.map(e => e.textContent)")


def _wait_strip(page: Any, title: str) -> None:
    page.wait_for_function(
        "(t) => [...document.querySelectorAll('#todo-items .todo-title')].some(e => e.textContent === t)",
        arg=title,
        timeout=WAIT_MS,
    )


def _options(page: Any, kind: str) -> list[str]:
    return page.eval_on_selector_all(
        f"select[data-choices={kind}] option", "els => els.map(e => e.value + '|' + e.textContent)"
    )


def test_todo_strip_drives_the_staff_loop_with_gated_forms(live_server: Any, browser: Any) -> None:
    with live_server.client() as http:
        cid = _physical(http, live_server.tokens)
        context, page, problems = _open(browser, live_server, cid)

        # Waiting for staff: the strip says what to do, the forms offer only what they apply to.
        _wait_strip(page, "Place the order for wafer 0")
        assert _strip_titles(page) == ["Place the order for wafer 0"]
        assert _options(page, "order") == ["0|wafer 0 (proposed)"]
        assert _options(page, "fabricate") == ["|no ordered wafer"]
        assert page.is_disabled("form[data-action=fabricated] button[type=submit]")
        assert _options(page, "return") == ["|no robot needs attention"]
        assert _options(page, "cancel") == ["0|wafer 0 (proposed)"]

        # Acting on the strip: the order goes in, the strip moves on to the fabrication.
        item = page.locator("#todo-items li.kind-order")
        item.locator("input[name=notes]").fill("PO 4711, fab run FR-12")
        item.locator("button[type=submit]").click()
        _wait_strip(page, "Record fabrication of wafer 0")
        assert _strip_titles(page) == ["Record fabrication of wafer 0"]
        assert "Wafer 0 ordered" in page.text_content("#todo-message")
        page.wait_for_function(
            "() => document.querySelector('select[data-choices=fabricate]').value === '0'", timeout=WAIT_MS
        )
        assert _options(page, "order") == ["|no proposed wafer"]
        assert _options(page, "fabricate") == ["0|wafer 0 (ordered)"]

        # Every slot defective would spend the wafer: the strip asks to confirm first.
        item = page.locator("#todo-items li.kind-fabricate")
        item.locator("input[name=defective_slots]").fill("0, 1, 2, 3, 4")
        item.locator("button[type=submit]").click()
        confirm = item.locator(".confirm")
        confirm.wait_for(state="visible", timeout=WAIT_MS)
        assert "Every slot of wafer 0 defective" in confirm.text_content()
        assert wafers_of(http, cid, live_server.tokens["staff"])[0]["status"] == "ordered"
        # A real record instead: slot 3 only. Nothing to do for staff while the workers test.
        item.locator("input[name=defective_slots]").fill("3")
        item.locator("input[name=defective_slots]").dispatch_event("change")
        assert not confirm.is_visible()
        item.locator("button[type=submit]").click()
        page.wait_for_function(
            "() => document.getElementById('todo-idle').textContent.includes('testing wafer 0')",
            timeout=WAIT_MS,
        )
        assert _strip_titles(page) == []
        assert page.text_content("#todo-idle") == (
            "Nothing to do for staff: the workers are testing wafer 0 (0 of 4 robots tuned)."
        )
        assert page.text_content("#stat-robots") == "0 of 4"
        assert page.text_content("#stat-robots-note") == "1 defective"
        assert _options(page, "amend") == ["0|wafer 0 (fabricated)"]
        broken = [o.split("|")[0] for o in _options(page, "broken")]
        assert broken == ["0:0", "0:1", "0:2", "0:4"]  # not the defective slot 3
        assert not problems, problems
        context.close()


def test_cancelling_a_wafer_needs_a_confirm_step(live_server: Any, browser: Any) -> None:
    with live_server.client() as http:
        cid = _physical(http, live_server.tokens)
        context, page, problems = _open(browser, live_server, cid)
        page.wait_for_function(
            "() => document.querySelector('select[data-choices=cancel]').value === '0'", timeout=WAIT_MS
        )
        form = page.locator("form[data-action=cancel-wafer]")
        form.locator("input[name=reason]").fill("fab line down")
        form.locator("button[type=submit]").click()
        confirm = form.locator(".confirm")
        confirm.wait_for(state="visible", timeout=WAIT_MS)
        assert "Cancel wafer 0? It will not be ordered" in confirm.text_content()
        assert "Confirm above" in form.locator(".message").text_content()
        assert wafers_of(http, cid, live_server.tokens["staff"])[0]["status"] == "proposed"  # not yet

        form.locator(".confirm input[name=confirm]").check()
        form.locator("button[type=submit]").click()
        page.wait_for_function(
            "() => document.querySelector('form[data-action=cancel-wafer] .message.ok')", timeout=WAIT_MS
        )
        assert "Wafer 0 cancelled" in form.locator(".message").text_content()
        assert not confirm.is_visible()
        statuses = [w["status"] for w in wafers_of(http, cid, live_server.tokens["staff"])]
        assert statuses[0] == "cancelled"
        assert not problems, problems
        context.close()


def _tuned_first_wafer(http: Any, tokens: dict[str, str]) -> int:
    """A physical campaign whose wafer 0 (slot 3 defective) was tuned on the stand; wafer 1 proposed."""
    cid = _physical(http, tokens)
    staff = {"Authorization": f"Bearer {tokens['staff']}"}
    wafer = wafers_of(http, cid, tokens["staff"])[0]["id"]
    assert (
        http.post(f"/api/v1/wafers/{wafer}/order", json={"notes": "PO 4711"}, headers=staff).status_code
        == 200
    )
    r = http.post(
        f"/api/v1/wafers/{wafer}/fabricated",
        json={"defective_slots": [3], "notes": "slot 3 leg snapped at release"},
        headers=staff,
    )
    assert r.status_code == 200, r.text
    worker = ScriptedWorker(http, tokens["worker"], name="stand-1/A. Liao", evaluator="manual", wait_s=20.0)
    for _ in range(4):
        assert worker.tune(cid, 4) is not None
    return cid  # the server's planner proposes wafer 1 once wafer 0 completes


def _save_screenshot(page: Any, artifacts_dir: Path) -> None:
    """A viewport picture of the page's top, palette-reduced (small enough to commit)."""
    from PIL import Image

    raw = artifacts_dir / "campaign-waiting-for-staff.png"
    page.evaluate("() => window.scrollTo(0, 0)")
    page.screenshot(path=str(raw))
    if os.environ.get("FABLOOP_UPDATE_SCREENSHOTS") == "1":
        dest = ROOT / SCREENSHOT
        dest.parent.mkdir(parents=True, exist_ok=True)
        with Image.open(raw) as img:
            img.convert("RGB").quantize(colors=128, dither=Image.Dither.NONE).save(dest, optimize=True)
        assert dest.stat().st_size < 300_000


def test_waiting_for_staff_with_the_best_controller_and_the_phone_layout(
    live_server: Any, browser: Any, artifacts_dir: Path
) -> None:
    with live_server.client() as http:
        cid = _tuned_first_wafer(http, live_server.tokens)
        context, page, problems = _open(browser, live_server, cid, width=1280, height=1000)
        _wait_strip(page, "Place the order for wafer 1")
        assert page.text_content("#stat-robots") == "4 of 4"
        assert page.text_content("#stat-robots-note") == "1 defective · 5 awaiting fabrication"
        assert re.fullmatch(r"[-0-9.e]+ m \(robot 0·[0-4]\)", page.text_content("#stat-best"))

        # The best robot with its controller: wafer, slot, reward in m, each parameter with its unit.
        page.wait_for_selector("#best-params table.params", timeout=WAIT_MS)
        caption = page.text_content("#best-caption")
        assert re.search(r"robot 0·\d · wafer 0, slot \d · reward [-0-9.e]+ m", caption), caption
        rows = page.eval_on_selector_all(
            "#best-params table.params:nth-of-type(2) tbody tr",
            "rows => rows.map(r => [...r.children].map(c => c.textContent))",
        )
        assert [r[0] for r in rows][:2] == ["cpg_freq", "phase_offset"] and len(rows) == 8
        assert rows[0][2] == "rad/s" and all(r[1] not in ("", "—") for r in rows)
        # Reward axes carry their unit.
        page.wait_for_function(
            "() => document.querySelectorAll('#chart-cycles path.line').length > 0", timeout=WAIT_MS
        )
        labels = page.eval_on_selector_all("svg.chart .axis-label", "els => els.map(e => e.textContent)")
        assert labels.count("best reward [m]") >= 3, labels
        _save_screenshot(page, artifacts_dir)

        # A phone in the clean room: no sideways scroll, tables scroll in their own box, forms stack.
        page.set_viewport_size({"width": 390, "height": 844})
        widths = page.evaluate(
            """() => ({page: document.scrollingElement.scrollWidth,
                       table: Math.max(...[...document.querySelectorAll('.scroll-x')].map(e => e.scrollWidth)),
                       box: Math.max(...[...document.querySelectorAll('.scroll-x')].map(e => e.clientWidth))})"""
        )
        assert widths["page"] <= 390, widths
        assert widths["box"] <= 390, widths
        page.screenshot(path=str(artifacts_dir / "campaign-390.png"), full_page=True)
        page.goto(f"{live_server.url}/dashboard/", timeout=30_000)
        assert page.evaluate("() => document.scrollingElement.scrollWidth") <= 390
        assert not problems, problems
        context.close()
