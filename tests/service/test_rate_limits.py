"""Limits: the per-token request rate (429 ``rate_limited``) and the claim-abandon throttle (429
``claim_throttled``), on SQLite and PostgreSQL, with hand-moved clocks (no sleeping).

The limits are off in the other service tests (``service_helpers.NO_LIMITS``); here they are on, at
small values for the rate and at the server's defaults for the abandon throttle, so the legitimate
patterns are tested against what production runs.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest
from fastapi.testclient import TestClient
from service_helpers import Api, add_tokens, make_settings, small_campaign, trial_body, tune_robot
from sqlalchemy import func, select

from service import claims as claim_cases
from service.clock import FakeClock
from service.config import Settings
from service.main import create_app
from service.models import Claim, Robot, Worker


class Ticks:
    """A monotonic clock moved by hand (the rate limiter's)."""

    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t

    def advance(self, seconds: float) -> None:
        self.t += seconds


@pytest.fixture
def ticks() -> Ticks:
    return Ticks()


def _limited(db_url: str, ticks: Ticks, **limits: Any) -> Iterator[Api]:
    clock = FakeClock()
    app = create_app(make_settings(db_url, **limits), clock=clock, rate_clock=ticks)
    with TestClient(app, base_url="http://127.0.0.1") as client:
        yield Api(client=client, app=app, clock=clock, tokens=add_tokens(app))


@pytest.fixture
def rated(db_url: str, ticks: Ticks) -> Iterator[Api]:
    """Rate limit 0.5 request/s, bursts of 3, refusals sent at once (not held); no abandon throttle."""
    yield from _limited(db_url, ticks, rate_limit_per_s=0.5, rate_limit_burst=3, rate_limit_hold_s=0.0)


#: The server's defaults for the abandon throttle (what production runs).
DEFAULTS = Settings.model_fields


@pytest.fixture
def throttled(db_url: str, ticks: Ticks) -> Iterator[Api]:
    """The abandon throttle at the server's defaults; no rate limit."""
    yield from _limited(
        db_url,
        ticks,
        rate_limit_per_s=0.0,
        claim_abandon_limit=DEFAULTS["claim_abandon_limit"].default,
        max_active_claims=DEFAULTS["max_active_claims"].default,
    )


def _rows(api: Api) -> tuple[int, int]:
    return api.ctx.db.read(
        lambda s: (
            s.scalar(select(func.count()).select_from(Claim)),
            s.scalar(select(func.count()).select_from(Worker)),
        )
    )


def _claim(api: Api, role: str = "worker", **body: Any) -> Any:
    return api.post("/api/v1/claims", {"worker_name": role, **body}, role=role)


# ----------------------------------------------------------------------------- the rate limit


def test_rate_limit_answers_429_with_retry_after_and_writes_nothing(rated: Api, ticks: Ticks) -> None:
    rated.post("/api/v1/campaigns", small_campaign(wafer_capacity=6))  # staff: a bucket of its own
    for _ in range(3):
        assert _claim(rated).status_code == 201
    before = _rows(rated)
    r = _claim(rated)
    assert r.status_code == 429, r.text
    body = r.json()
    assert body["code"] == "rate_limited"
    assert "requests/s" in body["message"] and "retry after 2 s" in body["message"]
    assert r.headers["Retry-After"] == "2"  # one request at 0.5/s
    assert body["detail"] == {"rate_per_s": 0.5, "burst": 3, "retry_after_s": 2}
    assert _rows(rated) == before  # the route never ran
    # The same answer whether the guard in front of the app refuses it (the token resolved in the last
    # second, as above) or the authentication dependency does (the token not in the process cache).
    rated.ctx.cache.clear()
    again = _claim(rated)
    assert again.status_code == 429 and again.json() == body and again.headers["Retry-After"] == "2"
    assert _rows(rated) == before
    # Every route of that token is limited, not only claims.
    assert rated.get("/api/v1/campaigns", role="worker").status_code == 429
    # Another token is not.
    assert _claim(rated, "worker_b").status_code == 201
    assert rated.get("/api/v1/campaigns", role="staff").status_code == 200


def test_the_bucket_refills_at_its_rate_up_to_its_burst(rated: Api, ticks: Ticks) -> None:
    for _ in range(3):
        assert rated.get("/api/v1/campaigns", role="worker").status_code == 200
    assert rated.get("/api/v1/campaigns", role="worker").status_code == 429
    ticks.advance(1.0)  # half a request
    r = rated.get("/api/v1/campaigns", role="worker")
    assert r.status_code == 429 and r.headers["Retry-After"] == "1"
    ticks.advance(1.0)
    assert rated.get("/api/v1/campaigns", role="worker").status_code == 200
    assert rated.get("/api/v1/campaigns", role="worker").status_code == 429
    ticks.advance(3600.0)  # a long quiet spell fills it to the burst, no more
    assert [rated.get("/api/v1/campaigns", role="worker").status_code for _ in range(4)] == [200] * 3 + [429]


def test_health_unknown_tokens_and_dashboard_sessions_are_not_limited(rated: Api, ticks: Ticks) -> None:
    limiter = rated.app.state.rate_limiter
    for _ in range(10):
        assert rated.client.get("/health").status_code == 200
        r = rated.client.get("/api/v1/campaigns", headers={"Authorization": "Bearer fbl_unknown"})
        assert r.status_code == 401
    assert len(limiter) == 0  # no bucket for a request without a valid token
    # A dashboard session (the staff member's browser polling its pages) is not a bearer token.
    r = rated.client.post("/dashboard/login", json={"token": rated.tokens["staff"], "read_only": True})
    assert r.status_code == 200, r.text
    for _ in range(10):
        assert rated.client.get("/dashboard/").status_code == 200
    assert len(limiter) == 0


# ----------------------------------------------------------------------------- the abandon throttle


def _lapse_round(api: Api) -> int:
    """The probe's attack: claim every ready robot, let every lease lapse, reap; returns the grants."""
    granted = 0
    while (r := _claim(api)).status_code == 201:
        granted += 1
    assert r.status_code in (204, 429), r.text
    api.clock.advance(2.0)
    claim_cases.reap_expired(api.ctx)
    return granted


def _statuses(api: Api) -> list[str]:
    return api.ctx.db.read(lambda s: sorted(s.scalars(select(Robot.status)).all()))


def test_claim_and_lapse_is_throttled_before_any_robot_needs_attention(throttled: Api) -> None:
    throttled.post(
        "/api/v1/campaigns",
        small_campaign(wafer_capacity=5, wafer_budget=1, lease_s=1.0, max_attempts=3),
    )
    assert _lapse_round(throttled) == 5
    assert _lapse_round(throttled) == 5  # 10 abandoned: the default limit
    before = _rows(throttled)
    r = _claim(throttled)
    assert r.status_code == 429, r.text
    body = r.json()
    assert body["code"] == "claim_throttled"
    assert "abandoned 10 claims" in body["message"] and "FABLOOP_CLAIM_ABANDON_LIMIT" in body["message"]
    assert r.headers["Retry-After"] == "10" and body["detail"]["retry_after_s"] == 10
    assert _rows(throttled) == before  # nothing claimed, the worker row not touched
    assert "needs_attention" not in _statuses(throttled)  # the third round never happened
    # Its other requests work, and another token claims.
    assert throttled.get("/api/v1/campaigns", role="worker").status_code == 200
    other = _claim(throttled, "worker_b")
    assert other.status_code == 201, other.text
    # After the wait: one robot at a time, and each further abandon doubles the wait.
    throttled.clock.advance(10.0)
    assert _claim(throttled).status_code == 201
    r = _claim(throttled)
    assert r.status_code == 429 and r.json()["code"] == "claim_throttled"
    throttled.clock.advance(2.0)
    claim_cases.reap_expired(throttled.ctx)  # 11 abandoned (worker_b's lease lapsed too: its own)
    r = _claim(throttled)
    assert r.status_code == 429 and r.headers["Retry-After"] == "20", r.text
    throttled.clock.advance(19.0)
    assert _claim(throttled).json()["detail"]["retry_after_s"] == 1
    # Abandons older than the window no longer count: full speed again.
    throttled.clock.advance(3600.0)
    assert _claim(throttled).status_code == 201
    assert _claim(throttled).status_code == 201


def test_releases_with_trials_and_completions_are_not_abandons(throttled: Api) -> None:
    """A worker that tunes robots, or stops mid-robot after posting trials, is never throttled."""
    throttled.post(
        "/api/v1/campaigns", small_campaign(wafer_capacity=16, wafer_budget=1, trials_per_robot=20)
    )
    for _ in range(4):  # tuned to the end
        tune_robot(throttled, _claim(throttled).json())
    for _ in range(12):  # stopped after a trial: released, given back with its trial
        g = _claim(throttled).json()
        r = throttled.post(
            f"/api/v1/claims/{g['claim_id']}/trials", trial_body(g, len(g["trials"]), 1.0), role="worker"
        )
        assert r.status_code == 201, r.text
        r = throttled.post(f"/api/v1/claims/{g['claim_id']}/release", {"epoch": g["epoch"]}, role="worker")
        assert r.status_code == 200, r.text
    assert _claim(throttled).status_code == 201


def test_shutdown_releases_and_an_operators_skips_are_not_throttled(throttled: Api) -> None:
    """Legitimate give-backs without trials: a 4-robot worker restarted twice within the hour, each
    time releasing the robots it had just claimed, and an operator at a stand who skips one robot in
    three over the same hour."""
    throttled.post(
        "/api/v1/campaigns",
        small_campaign(wafer_capacity=40, wafer_budget=1, trials_per_robot=2, n_init_controllers=1),
    )
    for _ in range(2):  # worker shutting down, then started again
        grants = [_claim(throttled).json() for _ in range(4)]
        for g in grants:
            r = throttled.post(
                f"/api/v1/claims/{g['claim_id']}/release",
                {"epoch": g["epoch"], "reason": "worker shutting down"},
                role="worker",
            )
            assert r.status_code == 200, r.text
        throttled.clock.advance(60.0)
    started_again = [_claim(throttled) for _ in range(4)]  # at its full concurrency
    assert [r.status_code for r in started_again] == [201] * 4
    for r in started_again:
        tune_robot(throttled, r.json())
    skipped: list[int] = []
    for n in range(3 * 5):  # the operator: five skips among fifteen robots, a few minutes each
        r = _claim(throttled, exclude_robot_ids=skipped)
        assert r.status_code == 201, r.text
        g = r.json()
        if n % 3 == 0:
            skipped.append(g["robot"]["id"])
            r = throttled.post(
                f"/api/v1/claims/{g['claim_id']}/release",
                {"epoch": g["epoch"], "reason": "skipped"},
                role="worker",
            )
            assert r.status_code == 200, r.text
        else:
            tune_robot(throttled, g)
        throttled.clock.advance(180.0)
    # 13 given back without a trial in 50 minutes, but spread: the next claim still passes.
    assert _claim(throttled, exclude_robot_ids=skipped).status_code == 201


def test_one_tokens_requests_in_flight_are_capped_and_the_rest_wait() -> None:
    """The guard runs at most ``in_flight`` requests of one token at once; the others wait their turn
    (none is refused), and another token's requests do not wait behind them."""
    import asyncio
    import time
    from types import SimpleNamespace

    from service import auth
    from service.auth import Principal
    from service.ratelimit import RateGuard, TokenBuckets
    from service.schemas import Role

    cache: dict[Any, Any] = {}
    for token_id, token in ((1, "fbl_flooder"), (2, "fbl_victim")):
        principal = Principal(token_id=token_id, name=token, role=Role.WORKER)
        cache[("token", auth.hash_token(token))] = (principal, time.monotonic() + 3600)
    ctx = SimpleNamespace(cache=cache, clock=FakeClock())
    running: dict[str, int] = {"fbl_flooder": 0, "fbl_victim": 0}
    most = dict(running)
    gate = asyncio.Event()

    async def app(scope: dict[str, Any], receive: Any, send: Any) -> None:
        who = scope["who"]
        running[who] += 1
        most[who] = max(most[who], running[who])
        if who == "fbl_flooder":
            await gate.wait()
        running[who] -= 1

    guard = RateGuard(app, ctx=ctx, buckets=TokenBuckets(1000, 1000), in_flight=2)  # type: ignore[arg-type]

    def call(token: str) -> Any:
        scope = {"type": "http", "path": "/api/v1/claims", "who": token}
        scope["headers"] = [(b"authorization", f"Bearer {token}".encode())]
        return guard(scope, None, None)  # type: ignore[arg-type]

    async def main() -> None:
        flood = [asyncio.create_task(call("fbl_flooder")) for _ in range(6)]
        for _ in range(10):
            await asyncio.sleep(0)
        assert most["fbl_flooder"] == 2 and running["fbl_flooder"] == 2  # four wait
        await asyncio.wait_for(call("fbl_victim"), timeout=5)  # not behind the flooder's queue
        gate.set()
        await asyncio.wait_for(asyncio.gather(*flood), timeout=5)
        assert running["fbl_flooder"] == 0 and most["fbl_flooder"] == 2

    asyncio.run(main())
