"""Token expiry (S1 role "expired"): the boundary on the service's clock, the per-process cache, the API
field and the dashboard sessions opened with an expiring token.

The CLI's ``--expires-days`` is covered in ``tests/service/test_cli_serve.py``; the expired caller on
every route in ``test_auth_matrix.py``.
"""

from __future__ import annotations

from datetime import UTC, datetime, timedelta
from typing import Any

import pytest
from contract_helpers import db_snapshot, seed, snapshot_diff
from service_helpers import Api
from sqlalchemy import func, select

from service import auth
from service.dashboard.sessions import COOKIE_NAME
from service.errors import Unauthenticated
from service.models import ApiToken, DashboardSession
from service.schemas import TOKEN_EXPIRY_DAYS_MAX, Role

DAY = timedelta(days=1)


def _at(value: str) -> datetime:
    return datetime.fromisoformat(value.replace("Z", "+00:00"))


def _create(api: Api, **body: Any) -> dict[str, Any]:
    r = api.post("/api/v1/tokens", {"role": "worker", "name": "expiring"} | body, role="admin")
    assert r.status_code == 201, r.text
    return r.json()


def _token_rows(api: Api) -> int:
    return int(api.ctx.db.read(lambda s: s.scalar(select(func.count()).select_from(ApiToken))))


def _cache_holds(api: Api, token: str) -> bool:
    return ("token", auth.hash_token(token)) in api.ctx.cache


def test_expiry_boundary_on_the_fake_clock(api: Api) -> None:
    seeded = seed(api)
    created = _create(api, expires_in_days=1)
    expires_at = _at(created["expires_at"])
    assert expires_at == _at(created["created_at"]) + DAY
    listed = {t["id"]: t for t in api.get("/api/v1/tokens", role="admin").json()}
    assert _at(listed[created["id"]]["expires_at"]) == expires_at
    assert all(listed[t]["expires_at"] is None for t in listed if t != created["id"])  # default: never
    headers = {"Authorization": f"Bearer {created['token']}"}

    assert api.client.get("/api/v1/campaigns", headers=headers).status_code == 200
    assert _cache_holds(api, created["token"])
    # one millisecond before the expiry: still accepted (served from the process cache)
    api.clock.advance((expires_at - api.clock.now()).total_seconds() - 0.001)
    assert api.client.get("/api/v1/campaigns", headers=headers).status_code == 200
    assert _cache_holds(api, created["token"])
    # at the expiry (well within the cache's 1 s TTL of real time): refused, the cached entry too
    api.clock.advance(0.001)
    assert api.clock.now() == expires_at
    before = db_snapshot(api)
    for method, path, body in [
        ("GET", "/api/v1/campaigns", None),
        ("GET", f"/api/v1/campaigns/{seeded.auto_campaign['id']}", None),
        ("POST", "/api/v1/claims", {"campaign_id": seeded.auto_campaign["id"]}),
    ]:
        r = api.client.request(method, path, json=body, headers=headers)
        assert r.status_code == 401, (path, r.text)
        assert r.json()["code"] == "token_expired", (path, r.text)
        assert r.headers["www-authenticate"].lower() == "bearer"
    assert not _cache_holds(api, created["token"])  # failures are never cached
    assert snapshot_diff(before, db_snapshot(api)) == {}
    # the listing still shows it, with its expiry; tokens without one are unaffected, even years later
    assert _at(api.get("/api/v1/tokens", role="admin").json()[-1]["expires_at"]) == expires_at
    api.clock.advance(TOKEN_EXPIRY_DAYS_MAX * DAY.total_seconds())
    for role in ("admin", "staff", "worker", "worker_b"):
        assert api.get("/api/v1/campaigns", role=role).status_code == 200, role
    r = api.client.get("/api/v1/campaigns", headers=headers)
    assert (r.status_code, r.json()["code"]) == (401, "token_expired")


def test_a_revoked_expired_token_reports_revoked(api: Api) -> None:
    created = _create(api, expires_in_days=1)
    revoked = api.post(f"/api/v1/tokens/{created['id']}/revoke", role="admin").json()
    assert _at(revoked["expires_at"]) == _at(created["expires_at"]) and revoked["revoked_at"]
    api.clock.advance(2 * DAY.total_seconds())
    r = api.client.get("/api/v1/campaigns", headers={"Authorization": f"Bearer {created['token']}"})
    assert (r.status_code, r.json()["code"]) == (401, "token_revoked")


def test_cache_entry_does_not_outlive_the_expiry() -> None:
    """Unit test of :func:`auth.authenticate_cached`: a long TTL does not stretch a token's expiry."""
    now = datetime(2027, 1, 1, tzinfo=UTC)
    expires_at = now + timedelta(seconds=30)
    principal = auth.Principal(token_id=7, name="w", role=Role.WORKER, expires_at=expires_at)
    lookups: list[datetime] = []
    cache: dict[Any, Any] = {}
    header = "Bearer " + auth.new_token()

    def call(at: datetime) -> auth.Principal:
        def resolve(h: str | None) -> auth.Principal:
            lookups.append(at)
            if auth.is_expired(principal.expires_at, at):
                raise Unauthenticated("token expired", code="token_expired")
            return principal

        return auth.authenticate_cached(cache, header, resolve, now=at, ttl_s=3600.0)

    assert call(now) is principal and len(lookups) == 1
    assert call(expires_at - timedelta(microseconds=1)) is principal and len(lookups) == 1  # a hit
    with pytest.raises(Unauthenticated) as err:
        call(expires_at)
    assert err.value.code == "token_expired" and len(lookups) == 2  # the hit was not served
    assert cache == {}
    with pytest.raises(Unauthenticated):
        call(expires_at + timedelta(days=1))
    assert len(lookups) == 3
    # a token without an expiry stays cached for the TTL whatever the clock says
    forever = auth.Principal(token_id=8, name="w", role=Role.WORKER)
    other = "Bearer " + auth.new_token()
    assert auth.authenticate_cached(cache, other, lambda h: forever, now=now) is forever
    assert (
        auth.authenticate_cached(cache, other, lambda h: pytest.fail("looked up again"), now=now + 100 * DAY)
        is forever
    )


@pytest.mark.parametrize(
    "value",
    [0, -1, TOKEN_EXPIRY_DAYS_MAX + 1, 10**30, 1.5, "7", True, [], {}, "", float("nan")],
    ids=repr,
)
def test_expires_in_days_is_validated(api: Api, value: Any) -> None:
    rows = _token_rows(api)
    if isinstance(value, float) and value != value:
        r = api.client.post(
            "/api/v1/tokens",
            content=b'{"role": "worker", "name": "x", "expires_in_days": NaN}',
            headers=api.h("admin") | {"Content-Type": "application/json"},
        )
        assert r.status_code in (400, 422), r.text
    else:
        r = api.post(
            "/api/v1/tokens", {"role": "worker", "name": "x", "expires_in_days": value}, role="admin"
        )
        assert r.status_code == 422, r.text
        assert all("expires_in_days" in item["loc"] for item in r.json()["detail"]), r.text
    assert _token_rows(api) == rows


def test_expires_in_days_accepted_values(api: Api) -> None:
    for value, days in [(None, None), (1, 1), (1.0, 1), (TOKEN_EXPIRY_DAYS_MAX, TOKEN_EXPIRY_DAYS_MAX)]:
        created = _create(api, expires_in_days=value)
        if days is None:
            assert created["expires_at"] is None
        else:
            assert _at(created["expires_at"]) == _at(created["created_at"]) + timedelta(days=days)
    assert _create(api)["expires_at"] is None  # omitted: never expires
    # staff may not create tokens, expiring or not
    r = api.post("/api/v1/tokens", {"role": "worker", "name": "x", "expires_in_days": 1}, role="staff")
    assert r.status_code == 403


def _sign_in(api: Api, token: str) -> dict[str, str]:
    r = api.client.post("/dashboard/login", json={"token": token})
    assert r.status_code == 200, r.text
    cookie = r.cookies.get(COOKIE_NAME)
    api.client.cookies.clear()
    return {"Cookie": f"{COOKIE_NAME}={cookie}"}


def test_dashboard_session_ends_with_its_token(api: Api) -> None:
    created = _create(api, role="staff", name="visitor", expires_in_days=1)
    expires_at = _at(created["expires_at"])
    # sign in one hour before the token expires: the session (12 h otherwise) ends with the token
    api.clock.advance((expires_at - api.clock.now()).total_seconds() - 3600)
    cookie = _sign_in(api, created["token"])
    ends = api.ctx.db.read(lambda s: list(s.scalars(select(DashboardSession.expires_at))))
    assert ends == [expires_at]
    assert api.client.get("/dashboard/", headers=cookie, follow_redirects=False).status_code == 200
    api.clock.advance(3600)
    r = api.client.get("/dashboard/", headers=cookie, follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"].startswith("/dashboard/login")
    r = api.client.post("/dashboard/login", json={"token": created["token"]})
    assert (r.status_code, r.json()["code"]) == (401, "token_expired")
    assert COOKIE_NAME not in r.cookies
