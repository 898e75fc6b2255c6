"""``/docs``: Swagger UI served by this server (no CDN) under a CSP with no inline script."""

from __future__ import annotations

import re
from typing import Any

import pytest


def test_docs_page_and_assets_are_local_and_under_the_csp(dash: Any) -> None:
    r = dash.client.get("/docs")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    csp = r.headers["content-security-policy"]
    assert "script-src 'self'" in csp and "unsafe-inline" not in csp and "frame-ancestors 'none'" in csp
    sources = re.findall(r'(?:src|href)="([^"]+)"', r.text)
    assert sources and all(s.startswith("/") for s in sources), sources  # nothing from another host
    assert "<script>" not in r.text and " on" not in r.text.split("<body>")[1]  # no inline code
    for path in sources:
        asset = dash.client.get(path)
        assert asset.status_code == 200 and asset.content, path
    assert (
        dash.client.get("/docs/assets/swagger-ui-bundle.js")
        .headers["content-type"]
        .startswith("text/javascript")
    )
    r = dash.client.get("/docs/assets/..%2Fcore.py")
    assert r.status_code == 404 and r.json()["code"] == "not_found"
    assert dash.client.get("/redoc").status_code == 404  # one API page, the one we serve


@pytest.mark.browser
@pytest.mark.slow
@pytest.mark.timeout(300)
def test_docs_render_the_operations_in_chromium(live_server: Any, browser: Any) -> None:
    """Swagger UI runs under the CSP: every operation is listed, no CSP violation, no page error."""
    problems: list[str] = []
    page = browser.new_page()
    page.on("pageerror", lambda exc: problems.append(f"pageerror: {exc}"))
    page.on("console", lambda m: problems.append(m.text) if m.type == "error" else None)
    page.goto(f"{live_server.url}/docs", wait_until="load")
    page.wait_for_selector(".opblock", timeout=60_000)
    paths = {el.inner_text().strip() for el in page.query_selector_all(".opblock-summary-path")}
    assert "/api/v1/claims" in paths and "/api/v1/campaigns/{campaign_id}/trials" in paths, sorted(paths)
    assert not [p for p in problems if "Content Security Policy" in p or "pageerror" in p], problems
