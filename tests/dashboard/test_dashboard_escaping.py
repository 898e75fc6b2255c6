"""S7: hostile strings stored through the API render only escaped; CSP everywhere; no raw-HTML sinks."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import markupsafe
from dash_helpers import ScriptedWorker, campaign_body, sign_in
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from service.dashboard import routes

DASHBOARD = Path(routes.__file__).resolve().parent
PAYLOADS = [
    "<script>window.__xss=1</script>",
    '"><img src=x onerror=alert(1)>',
    "javascript:alert(document.cookie)",
    "'><svg onload=alert(1)>",
    "</textarea><script>alert(1)</script>",
    "{{ 7*7 }} {% raw %}",
    "&lt;already&gt; & <b>bold</b>",
]
# Printable text without control characters (the service's name pattern) around a payload.
_text = st.text(
    alphabet=st.characters(min_codepoint=32, max_codepoint=0x2FFF, exclude_characters="\x7f"), max_size=20
)
hostile = st.builds(lambda pre, p, post: (pre + p + post)[:190], _text, st.sampled_from(PAYLOADS), _text)


def _escaped_only(html: str, value: str) -> None:
    """``value`` appears in ``html`` escaped, and never raw if it holds a character HTML cares about.

    The escaped copies are cut out before looking for a raw one: a value ending in ``&`` is a prefix
    of its own escaped form (``...&amp;``), which is not a raw copy. The cut leaves a NUL, a character
    no stored name or note can hold, so no raw copy can be formed across a cut.
    """
    escaped = str(markupsafe.escape(value))
    assert escaped in html, value
    if any(c in value for c in "<>\"'&"):
        assert value not in html.replace(escaped, "\x00"), value


def test_the_escaping_check_is_not_fooled_by_a_trailing_ampersand() -> None:
    value = "javascript:alert(document.cookie)&"
    _escaped_only(f"<p>{markupsafe.escape(value)}</p>", value)  # escaped only: passes
    for raw in (f"<p>{value}</p>", f"<p>{markupsafe.escape(value)}</p><i>{value}x</i>"):
        try:
            _escaped_only(raw, value)
        except AssertionError:
            continue
        raise AssertionError(f"a raw copy went unseen in {raw!r}")


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(name=hostile, notes=hostile, wafer_notes=hostile, worker_name=hostile, operator=hostile)
def test_hostile_strings_render_as_text(
    dash: Any, name: str, notes: str, wafer_notes: str, worker_name: str, operator: str
) -> None:
    dash.app.state.ctx.settings.max_active_claims = 1000  # every example keeps a claim (not a cap test)
    body = campaign_body(name=name, notes=notes, auto_fabricate=False, wafer_capacity=2, trials_per_robot=2)
    r = dash.client.post("/api/v1/campaigns", json=body, headers=dash.h())
    assert r.status_code == 201, r.text
    cid = r.json()["id"]
    wafer = f"/dashboard/api/campaigns/{cid}/wafers/0"
    csrf = sign_in(dash.client, dash.tokens["staff"])
    post = {"X-CSRF-Token": csrf}
    assert dash.client.post(f"{wafer}/order", json={"notes": wafer_notes}, headers=post).status_code == 200
    assert dash.client.post(f"{wafer}/fabricated", json={}, headers=post).status_code == 200
    worker = ScriptedWorker(dash.client, dash.tokens["worker"], plan=dash.plan, name=worker_name)
    done = worker.tune(cid, 2)
    worker.claim(cid)
    worker.post_trial()
    r = dash.client.post(
        f"{wafer}/robots/{done['slot']}/trials",
        json={"reward": "0.3", "operator": operator, "notes": notes},
        headers=post,
    )
    assert r.status_code == 200, r.text

    for page in (dash.client.get("/dashboard/"), dash.client.get(f"/dashboard/campaigns/{cid}")):
        assert page.status_code == 200
        assert page.headers["content-security-policy"].startswith("default-src 'self'")
        assert page.headers["x-content-type-options"] == "nosniff"
        _escaped_only(page.text, name)
    campaign_page = dash.client.get(f"/dashboard/campaigns/{cid}").text
    _escaped_only(campaign_page, notes)
    assert "<script>" not in campaign_page.replace('<script type="module" src="/dashboard/static/', "")

    data = dash.client.get(f"/dashboard/api/campaigns/{cid}/data")
    assert data.headers["content-type"] == "application/json"
    assert "<" not in data.text and ">" not in data.text  # \u003c / \u003e even inside strings
    parsed = json.loads(data.text)
    assert parsed["campaign"]["name"] == name  # the page receives the exact text (shown via textContent)
    assert parsed["wafers"][0]["notes"].startswith(wafer_notes)
    assert {r["claimed_by"] for r in parsed["wafers"][0]["robots"]} >= {worker_name}

    # The sign-in page reflects ``next`` only when it is a plain dashboard path.
    login = dash.client.get("/dashboard/login", params={"next": name}, follow_redirects=False)
    assert login.status_code == 303 and login.headers["location"] == "/dashboard/"


def test_every_dashboard_answer_has_the_csp(dash: Any) -> None:
    for path in (
        "/dashboard/login",
        "/dashboard/",
        "/dashboard/campaigns/5",
        "/dashboard/static/dashboard.css",
    ):
        r = dash.client.get(path, follow_redirects=False)
        assert "default-src 'self'" in r.headers["content-security-policy"], path
        assert "'unsafe-inline'" not in r.headers["content-security-policy"]
    sign_in(dash.client, dash.tokens["staff"])
    for path in ("/dashboard/campaigns/5", "/dashboard/api/campaigns/5/data", "/dashboard/robots/1/gait"):
        r = dash.client.get(path)
        assert r.status_code == 404 and "default-src 'self'" in r.headers["content-security-policy"], path


# ----------------------------------------------------------------------------- the lint


TEMPLATE_SINKS = [
    (re.compile(r"\|\s*safe\b"), "|safe"),
    (re.compile(r"autoescape\s+false", re.I), "autoescape false"),
    (re.compile(r"Markup\s*\("), "Markup("),
    (re.compile(r"<script(?![^>]*\bsrc=)[^>]*>", re.I), "inline <script>"),
    (re.compile(r"\sstyle\s*=", re.I), "inline style attribute"),
    (re.compile(r"<style", re.I), "inline <style>"),
    (re.compile(r"\son[a-z]+\s*=", re.I), "inline event handler"),
    (re.compile(r"(href|src)\s*=\s*\"javascript:", re.I), "javascript: URL"),
]
JS_SINKS = [
    (re.compile(r"\binnerHTML\b"), "innerHTML"),
    (re.compile(r"\bouterHTML\b"), "outerHTML"),
    (re.compile(r"insertAdjacentHTML"), "insertAdjacentHTML"),
    (re.compile(r"document\.write"), "document.write"),
    (re.compile(r"\beval\s*\("), "eval("),
    (re.compile(r"new\s+Function\s*\("), "new Function"),
    (re.compile(r"createContextualFragment|DOMParser|srcdoc"), "HTML parsing"),
    (re.compile(r"setAttribute\(\s*[\"']on", re.I), "event-handler attribute"),
    (re.compile(r"setAttribute\(\s*[\"']style[\"']"), "style attribute"),
    (re.compile(r"\.on[a-z]+\s*=(?!=)"), "on* property"),
]


def sinks(text: str, rules: list[tuple[re.Pattern[str], str]]) -> list[str]:
    """The rules ``text`` breaks, with line numbers."""
    found = []
    for n, line in enumerate(text.splitlines(), start=1):
        for pattern, label in rules:
            if pattern.search(line):
                found.append(f"{n}: {label}: {line.strip()[:80]}")
    return found


def test_the_lint_finds_what_it_looks_for() -> None:
    assert sinks("{{ name|safe }}", TEMPLATE_SINKS) and sinks("<p onclick='x()'>", TEMPLATE_SINKS)
    assert sinks("<script>alert(1)</script>", TEMPLATE_SINKS) and not sinks(
        '<script src="/a.js">', TEMPLATE_SINKS
    )
    assert sinks("node.innerHTML = data.name;", JS_SINKS) and sinks("img.onerror = f;", JS_SINKS)
    assert not sinks("if (a.onload === b) {}", JS_SINKS)


def test_templates_and_scripts_have_no_raw_html_sinks() -> None:
    templates = sorted((DASHBOARD / "templates").glob("*.html"))
    scripts = sorted((DASHBOARD / "static").glob("*.js"))
    assert len(templates) >= 5 and len(scripts) >= 4
    problems = {str(p.name): sinks(p.read_text(), TEMPLATE_SINKS) for p in templates}
    problems |= {str(p.name): sinks(p.read_text(), JS_SINKS) for p in scripts}
    assert not any(problems.values()), problems
    python = (DASHBOARD / "routes.py").read_text()
    assert "autoescape=True" in python and "Markup" not in python
    for path in DASHBOARD.glob("*.py"):
        assert "|safe" not in path.read_text() and "Markup(" not in path.read_text(), path
