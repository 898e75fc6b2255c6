"""Sign-in sessions: the cookie, sign-out, expiry, revocation, CSRF and origin checks, read-only."""

from __future__ import annotations

import hashlib
from typing import Any

from dash_helpers import campaign_body, sign_in
from sqlalchemy import select

from service.dashboard.sessions import COOKIE_NAME, SESSION_TTL
from service.models import DashboardSession


def _campaign(dash: Any, **overrides: Any) -> int:
    r = dash.client.post("/api/v1/campaigns", json=campaign_body(**overrides), headers=dash.h())
    assert r.status_code == 201, r.text
    return r.json()["id"]


def test_pages_need_a_session_and_redirect_to_sign_in(dash: Any) -> None:
    cid = _campaign(dash)
    r = dash.client.get(f"/dashboard/campaigns/{cid}", follow_redirects=False)
    assert r.status_code == 303
    assert r.headers["location"] == f"/dashboard/login?next=/dashboard/campaigns/{cid}"
    r = dash.client.get(f"/dashboard/api/campaigns/{cid}/data")
    assert r.status_code == 401 and r.json()["code"] == "sign_in_required"
    # A bearer token is not a session: the dashboard routes take the cookie only.
    r = dash.client.get(f"/dashboard/api/campaigns/{cid}/data", headers=dash.h())
    assert r.status_code == 401


def test_sign_in_sets_a_strict_httponly_cookie_holding_an_unstored_secret(dash: Any) -> None:
    r = dash.client.post(
        "/dashboard/login", json={"token": dash.tokens["staff"], "next": "/dashboard/campaigns/1"}
    )
    assert r.status_code == 200 and r.json()["next"] == "/dashboard/campaigns/1"
    cookie = r.headers["set-cookie"]
    assert cookie.startswith(f"{COOKIE_NAME}=")
    for flag in ("HttpOnly", "SameSite=strict", "Path=/", f"Max-Age={int(SESSION_TTL.total_seconds())}"):
        assert flag in cookie
    assert "Secure" not in cookie  # plain HTTP on 127.0.0.1; HTTPS requests get Secure
    secret = dash.client.cookies[COOKIE_NAME]
    rows = dash.app.state.ctx.db.read(lambda s: s.scalars(select(DashboardSession)).all())
    assert len(rows) == 1
    assert rows[0].session_hash == hashlib.sha256(secret.encode()).hexdigest()
    assert secret not in (rows[0].session_hash, rows[0].csrf_token)
    assert dash.client.get("/dashboard/").status_code == 200


def test_https_requests_get_a_secure_cookie(dash: Any) -> None:
    from fastapi.testclient import TestClient

    with TestClient(dash.app, base_url="https://127.0.0.1") as client:
        r = client.post("/dashboard/login", json={"token": dash.tokens["staff"]})
        assert r.status_code == 200 and "Secure" in r.headers["set-cookie"]


def test_bad_tokens_and_worker_tokens_cannot_sign_in(dash: Any) -> None:
    for token, status, code in (
        ("fbl_unknown", 401, "invalid_token"),
        ("not-a-token", 401, "invalid_token"),
        (dash.tokens["worker"], 403, "forbidden"),
    ):
        r = dash.client.post("/dashboard/login", json={"token": token})
        assert r.status_code == status and r.json()["code"] == code, r.text
        assert "set-cookie" not in r.headers
    assert dash.client.post("/dashboard/login", json={"token": ""}).status_code == 422
    assert dash.client.post("/dashboard/login", json={"token": dash.tokens["admin"]}).status_code == 200


def test_sign_out_needs_csrf_and_kills_the_cookie_everywhere(dash: Any) -> None:
    csrf = sign_in(dash.client, dash.tokens["staff"])
    secret = dash.client.cookies[COOKIE_NAME]
    assert dash.client.post("/dashboard/logout", json={}).status_code == 403
    r = dash.client.post("/dashboard/logout", json={}, headers={"X-CSRF-Token": csrf})
    assert r.status_code == 200 and f'{COOKIE_NAME}=""' in r.headers["set-cookie"]
    dash.client.cookies.set(COOKIE_NAME, secret)  # a copy of the cookie replayed after sign-out
    assert dash.client.get("/dashboard/", follow_redirects=False).status_code == 303


def test_sessions_expire_and_die_with_their_token(dash: Any) -> None:
    sign_in(dash.client, dash.tokens["staff"])
    dash.clock.advance(SESSION_TTL.total_seconds() - 60)
    assert dash.client.get("/dashboard/").status_code == 200
    dash.clock.advance(120)
    r = dash.client.get("/dashboard/api/campaigns/1/data")
    assert r.status_code == 401 and "expired" in r.json()["message"]

    sign_in(dash.client, dash.tokens["staff"])
    token_id = next(
        t["id"]
        for t in dash.client.get("/api/v1/tokens", headers=dash.h("admin")).json()
        if t["name"] == "staff"
    )
    assert dash.client.post(f"/api/v1/tokens/{token_id}/revoke", headers=dash.h("admin")).status_code == 200
    r = dash.client.get("/dashboard/api/campaigns/1/data")
    assert r.status_code == 401 and "revoked" in r.json()["message"]


def test_state_changing_requests_need_the_csrf_token_and_this_origin(dash: Any) -> None:
    cid = _campaign(dash, auto_fabricate=False)
    wafer = dash.client.get(f"/api/v1/campaigns/{cid}/wafers", headers=dash.h()).json()["items"][0]["id"]
    csrf = sign_in(dash.client, dash.tokens["staff"])
    url = f"/dashboard/api/campaigns/{cid}/wafers/0/order"
    refused = [
        {},
        {"X-CSRF-Token": "wrong"},
        {"X-CSRF-Token": csrf, "Origin": "http://evil.example"},
        {"X-CSRF-Token": csrf, "Origin": "null"},
        {"X-CSRF-Token": csrf, "Sec-Fetch-Site": "cross-site"},
    ]
    for headers in refused:
        r = dash.client.post(url, json={"notes": ""}, headers=headers)
        assert r.status_code == 403 and r.json()["code"] == "csrf_failed", (headers, r.text)
    status = dash.client.get(f"/api/v1/wafers/{wafer}", headers=dash.h()).json()["status"]
    assert status == "proposed"  # nothing was written
    ok = {"X-CSRF-Token": csrf, "Origin": "http://127.0.0.1", "Sec-Fetch-Site": "same-origin"}
    r = dash.client.post(url, json={"notes": ""}, headers=ok)
    assert r.status_code == 200, r.text
    # A cross-site sign-in (login CSRF) is refused too.
    r = dash.client.post(
        "/dashboard/login", json={"token": dash.tokens["staff"]}, headers={"Origin": "http://evil.example"}
    )
    assert r.status_code == 403


def test_read_only_sessions_see_but_cannot_act(dash: Any) -> None:
    cid = _campaign(dash, auto_fabricate=False)
    csrf = sign_in(dash.client, dash.tokens["staff"], read_only=True)
    page = dash.client.get(f"/dashboard/campaigns/{cid}")
    assert page.status_code == 200
    assert "read-only" in page.text and 'id="staff-actions"' not in page.text
    assert 'id="todo"' in page.text and 'data-can-act="0"' in page.text  # the strip, without its forms
    r = dash.client.post(
        f"/dashboard/api/campaigns/{cid}/wafers/0/order", json={"notes": ""}, headers={"X-CSRF-Token": csrf}
    )
    assert r.status_code == 403 and r.json()["code"] == "read_only_session"
    assert dash.client.get(f"/dashboard/api/campaigns/{cid}/data").status_code == 200


def test_sign_in_page_never_redirects_off_site(dash: Any) -> None:
    for target in (
        "https://evil.example/",
        "//evil.example",
        "/dashboard/../api",
        "javascript:alert(1)",
        "/api/v1/tokens",
    ):
        r = dash.client.post("/dashboard/login", json={"token": dash.tokens["staff"], "next": target})
        assert r.json()["next"] == "/dashboard/", target
        page = dash.client.get(f"/dashboard/login?next={target}", follow_redirects=False)
        assert page.status_code == 303 and page.headers["location"] == "/dashboard/"
