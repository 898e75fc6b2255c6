"""S1: the auth matrix. Every route of the app's route table × every kind of caller.

The expected outcome of each (route, caller) pair is declared once, in ``ROUTES`` below. A route the
app serves that the table does not declare fails the test, and so does a declared route the app no
longer serves. Every refused request (401/403) must leave the database exactly as it was (all rows
of all tables compared, not just counts).
"""

from __future__ import annotations

import uuid
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum
from typing import Any

import pytest
from contract_helpers import Seeded, db_snapshot, route_table, seed, snapshot_diff
from service_helpers import Api, controller_for, small_campaign, trial_body


class Access(Enum):
    """Who may call a route."""

    #: Anyone, without a token (liveness, the API description).
    PUBLIC = "public"
    #: Any valid token (reads).
    ANY = "any"
    #: Staff or admin (campaigns, wafer actions, manual real-stand trials).
    STAFF = "staff"
    #: Worker or admin (ask for a claim).
    WORKER = "worker"
    #: The worker holding the claim, or admin (the fenced claim writes).
    OWNER = "owner"
    #: Admin only (tokens).
    ADMIN = "admin"


#: Callers without a valid token, and the 401 code each must get.
UNAUTHENTICATED: dict[str, str] = {
    "anonymous": "unauthenticated",
    "malformed": "invalid_token",
    "wrong_scheme": "invalid_token",
    "unknown": "invalid_token",
    "revoked": "token_revoked",
    # A valid worker token in the query string (and a cookie), no header: tokens only count in the header.
    "query_string": "unauthenticated",
}
#: Callers with a valid token.
AUTHENTICATED = ("worker_a", "worker_b", "staff", "admin")
CALLERS = (*UNAUTHENTICATED, *AUTHENTICATED)

#: Valid callers each access level lets through; the others get 403.
ALLOWED: dict[Access, frozenset[str]] = {
    Access.PUBLIC: frozenset(CALLERS),
    Access.ANY: frozenset(AUTHENTICATED),
    Access.STAFF: frozenset({"staff", "admin"}),
    Access.WORKER: frozenset({"worker_a", "worker_b", "admin"}),
    Access.OWNER: frozenset({"worker_a", "admin"}),
    Access.ADMIN: frozenset({"admin"}),
}


@dataclass
class Ctx:
    """What a route's requests are built from: the API, the seeded rows and per-route extras."""

    api: Api
    seeded: Seeded
    extra: dict[str, Any]


@dataclass(frozen=True)
class Rule:
    """One declared route: who may call it, and how to build a well-formed request for it.

    Attributes:
        access: Who may call it.
        build: ``(ctx, n) -> (path, json body or None, query params)``; ``n`` counts the requests
            sent so far to this route, so bodies that must be unique (trial ids) can be.
        prepare: Optional ``ctx -> extras`` run once before the route's requests (e.g. a fresh claim).
        reason: Why a route is public.
    """

    access: Access
    build: Callable[[Ctx, int], tuple[str, Any, dict[str, Any]]]
    prepare: Callable[[Ctx], dict[str, Any]] | None = None
    reason: str = ""


def _get(path: Callable[[Ctx], str], **params: Any) -> Callable[[Ctx, int], tuple[str, Any, dict]]:
    return lambda ctx, n: (path(ctx), None, dict(params))


def _post(
    path: Callable[[Ctx], str], body: Callable[[Ctx, int], Any] = lambda ctx, n: None
) -> Callable[[Ctx, int], tuple[str, Any, dict]]:
    return lambda ctx, n: (path(ctx), body(ctx, n), {})


# ----------------------------------------------------------------------------- per-route preparation


def _fresh_campaign(ctx: Ctx, **overrides: Any) -> dict[str, Any]:
    r = ctx.api.post("/api/v1/campaigns", small_campaign(name="matrix", strategy="random", **overrides))
    assert r.status_code == 201, r.text
    campaign = r.json()
    wafers = ctx.api.get(f"/api/v1/campaigns/{campaign['id']}/wafers").json()["items"]
    return {"campaign": campaign, "wafer_id": wafers[0]["id"]}


def _ordered_wafer(ctx: Ctx) -> dict[str, Any]:
    out = _fresh_campaign(ctx, auto_fabricate=False)
    r = ctx.api.post(f"/api/v1/wafers/{out['wafer_id']}/order", {})
    assert r.status_code == 200, r.text
    return out


def _fresh_claim(ctx: Ctx, *, with_trial: bool = False) -> dict[str, Any]:
    body = {"worker_name": "worker-a", "campaign_id": ctx.seeded.auto_campaign["id"]}
    r = ctx.api.post("/api/v1/claims", body, role="worker")
    assert r.status_code == 201, r.text
    grant = r.json()
    if with_trial:
        r = ctx.api.post(
            f"/api/v1/claims/{grant['claim_id']}/trials", trial_body(grant, 0, 0.5), role="worker"
        )
        assert r.status_code == 201, r.text
    return {"grant": grant}


def _export(ctx: Ctx) -> dict[str, Any]:
    r = ctx.api.get(f"/api/v1/campaigns/{ctx.seeded.auto_campaign['id']}/export")
    assert r.status_code == 200, r.text
    return {"document": r.json()}


def _throwaway_token(ctx: Ctx) -> dict[str, Any]:
    r = ctx.api.post("/api/v1/tokens", {"role": "worker", "name": "throwaway"}, role="admin")
    assert r.status_code == 201, r.text
    return {"token_id": r.json()["id"]}


def _manual_trial(ctx: Ctx, n: int) -> dict[str, Any]:
    return {
        "trial_id": str(uuid.uuid4()),
        "controller": controller_for(ctx.seeded.grant["campaign"], 0.3),
        "reward": 0.25 + n,
        "operator": "A. Liao",
        "station": "stand-1",
    }


def _claim_path(action: str) -> Callable[[Ctx], str]:
    return lambda ctx: f"/api/v1/claims/{ctx.extra['grant']['claim_id']}/{action}"


def _epoch(ctx: Ctx, n: int) -> dict[str, Any]:
    return {"epoch": ctx.extra["grant"]["epoch"]}


def _claim_trial(ctx: Ctx, n: int) -> dict[str, Any]:
    grant = ctx.extra["grant"]
    return trial_body(grant, 1 + n, 0.1 * n, phase="bo")


_CAMPAIGN = lambda ctx: f"/api/v1/campaigns/{ctx.seeded.auto_campaign['id']}"  # noqa: E731
_WAFER = lambda ctx: f"/api/v1/wafers/{ctx.seeded.wafer_id}"  # noqa: E731
_ROBOT = lambda ctx: f"/api/v1/robots/{ctx.seeded.robot_id}"  # noqa: E731
_DOCS = "FastAPI's API description: no data; the schema is what Schemathesis (S3) fuzzes from"

#: THE TABLE. One entry per (method, path template) the app serves.
ROUTES: dict[tuple[str, str], Rule] = {
    ("GET", "/health"): Rule(Access.PUBLIC, _get(lambda ctx: "/health"), reason="liveness probe"),
    ("GET", "/openapi.json"): Rule(Access.PUBLIC, _get(lambda ctx: "/openapi.json"), reason=_DOCS),
    ("GET", "/docs"): Rule(Access.PUBLIC, _get(lambda ctx: "/docs"), reason=_DOCS),
    ("GET", "/docs/oauth2-redirect"): Rule(
        Access.PUBLIC, _get(lambda ctx: "/docs/oauth2-redirect"), reason=_DOCS
    ),
    ("GET", "/redoc"): Rule(Access.PUBLIC, _get(lambda ctx: "/redoc"), reason=_DOCS),
    # campaigns
    ("POST", "/api/v1/campaigns"): Rule(
        Access.STAFF,
        _post(
            lambda ctx: "/api/v1/campaigns", lambda ctx, n: small_campaign(name=f"m{n}", strategy="random")
        ),
    ),
    ("GET", "/api/v1/campaigns"): Rule(Access.ANY, _get(lambda ctx: "/api/v1/campaigns", limit=5)),
    ("POST", "/api/v1/campaigns/import"): Rule(
        Access.STAFF,
        _post(lambda ctx: "/api/v1/campaigns/import", lambda ctx, n: ctx.extra["document"]),
        prepare=_export,
    ),
    ("GET", "/api/v1/campaigns/{campaign_id}"): Rule(Access.ANY, _get(_CAMPAIGN)),
    ("POST", "/api/v1/campaigns/{campaign_id}/cancel"): Rule(
        Access.STAFF,
        _post(lambda ctx: f"/api/v1/campaigns/{ctx.extra['campaign']['id']}/cancel"),
        prepare=_fresh_campaign,
    ),
    ("GET", "/api/v1/campaigns/{campaign_id}/wafers"): Rule(
        Access.ANY, _get(lambda ctx: _CAMPAIGN(ctx) + "/wafers")
    ),
    ("GET", "/api/v1/campaigns/{campaign_id}/trials"): Rule(
        Access.ANY, _get(lambda ctx: _CAMPAIGN(ctx) + "/trials", after=0)
    ),
    ("GET", "/api/v1/campaigns/{campaign_id}/export"): Rule(
        Access.ANY, _get(lambda ctx: _CAMPAIGN(ctx) + "/export", format="csv", level="trials")
    ),
    # wafers
    ("GET", "/api/v1/wafers/{wafer_id}"): Rule(Access.ANY, _get(_WAFER)),
    ("POST", "/api/v1/wafers/{wafer_id}/order"): Rule(
        Access.STAFF, _post(lambda ctx: _WAFER(ctx) + "/order", lambda ctx, n: {"notes": "PO 1"})
    ),
    ("POST", "/api/v1/wafers/{wafer_id}/fabricated"): Rule(
        Access.STAFF,
        _post(
            lambda ctx: f"/api/v1/wafers/{ctx.extra['wafer_id']}/fabricated",
            lambda ctx, n: {"defective_slots": [1]},
        ),
        prepare=_ordered_wafer,
    ),
    ("POST", "/api/v1/wafers/{wafer_id}/cancel"): Rule(
        Access.STAFF,
        _post(lambda ctx: f"/api/v1/wafers/{ctx.extra['wafer_id']}/cancel", lambda ctx, n: {"reason": "x"}),
        prepare=lambda ctx: _fresh_campaign(ctx, auto_fabricate=False),
    ),
    ("GET", "/api/v1/wafers/{wafer_id}/order-sheet"): Rule(
        Access.ANY, _get(lambda ctx: _WAFER(ctx) + "/order-sheet", format="json")
    ),
    # robots
    ("GET", "/api/v1/robots/{robot_id}"): Rule(Access.ANY, _get(_ROBOT)),
    ("GET", "/api/v1/robots/{robot_id}/trials"): Rule(Access.ANY, _get(lambda ctx: _ROBOT(ctx) + "/trials")),
    ("POST", "/api/v1/robots/{robot_id}/trials"): Rule(
        Access.STAFF,
        _post(lambda ctx: f"/api/v1/robots/{ctx.extra['robot_id']}/trials", _manual_trial),
        # a ready robot of the manual campaign is not fabricated; use a ready one of the auto campaign
        prepare=lambda ctx: {"robot_id": _ready_robot(ctx)},
    ),
    # the worker protocol
    ("POST", "/api/v1/claims"): Rule(
        Access.WORKER,
        _post(lambda ctx: "/api/v1/claims", lambda ctx, n: {"campaign_id": ctx.seeded.auto_campaign["id"]}),
    ),
    ("POST", "/api/v1/claims/{claim_id}/heartbeat"): Rule(
        Access.OWNER, _post(_claim_path("heartbeat"), _epoch), prepare=_fresh_claim
    ),
    ("POST", "/api/v1/claims/{claim_id}/trials"): Rule(
        Access.OWNER, _post(_claim_path("trials"), _claim_trial), prepare=_fresh_claim
    ),
    ("POST", "/api/v1/claims/{claim_id}/complete"): Rule(
        Access.OWNER,
        _post(_claim_path("complete"), _epoch),
        prepare=lambda ctx: _fresh_claim(ctx, with_trial=True),
    ),
    ("POST", "/api/v1/claims/{claim_id}/release"): Rule(
        Access.OWNER,
        _post(_claim_path("release"), lambda ctx, n: _epoch(ctx, n) | {"reason": "matrix"}),
        prepare=_fresh_claim,
    ),
    # tokens
    ("POST", "/api/v1/tokens"): Rule(
        Access.ADMIN, _post(lambda ctx: "/api/v1/tokens", lambda ctx, n: {"role": "worker", "name": f"t{n}"})
    ),
    ("GET", "/api/v1/tokens"): Rule(Access.ADMIN, _get(lambda ctx: "/api/v1/tokens")),
    ("POST", "/api/v1/tokens/{token_id}/revoke"): Rule(
        Access.ADMIN,
        _post(lambda ctx: f"/api/v1/tokens/{ctx.extra['token_id']}/revoke"),
        prepare=_throwaway_token,
    ),
}


def _ready_robot(ctx: Ctx) -> int:
    wafers = ctx.api.get(f"/api/v1/campaigns/{ctx.seeded.auto_campaign['id']}/wafers").json()["items"]
    return next(r["id"] for w in wafers for r in w["robots"] if r["status"] == "ready")


def _credentials(
    api: Api, caller: str, revoked: str
) -> tuple[dict[str, str], dict[str, str], dict[str, str]]:
    """``(headers, query params, cookies)`` of a caller."""
    worker = api.tokens["worker"]
    match caller:
        case "anonymous":
            return {}, {}, {}
        case "malformed":
            return {"Authorization": "Bearer not-a-fabloop-token"}, {}, {}
        case "wrong_scheme":
            return {"Authorization": f"Basic {worker}"}, {}, {}
        case "unknown":
            return {"Authorization": "Bearer fbl_" + "A" * 43}, {}, {}
        case "revoked":
            return {"Authorization": f"Bearer {revoked}"}, {}, {}
        case "query_string":
            params = {"token": worker, "access_token": worker, "authorization": f"Bearer {worker}"}
            return {}, params, {"token": worker, "Authorization": f"Bearer {worker}"}
        case "worker_a":
            return api.h("worker"), {}, {}
        case "worker_b" | "staff" | "admin":
            return api.h(caller), {}, {}
    raise AssertionError(caller)


def _revoked_token(api: Api) -> str:
    r = api.post("/api/v1/tokens", {"role": "staff", "name": "soon-revoked"}, role="admin")
    assert r.status_code == 201, r.text
    token = r.json()
    assert api.post(f"/api/v1/tokens/{token['id']}/revoke", role="admin").status_code == 200
    return token["token"]


def _expected_denial(rule: Rule, caller: str) -> tuple[int, str] | None:
    """``(status, code)`` a caller must get, or ``None`` if it is let through."""
    if caller in ALLOWED[rule.access]:
        return None
    if caller in UNAUTHENTICATED:
        return 401, UNAUTHENTICATED[caller]
    if rule.access is Access.OWNER and caller == "worker_b":
        return 403, "not_claim_owner"
    return 403, "forbidden"


def test_every_route_is_declared(api: Api) -> None:
    served = route_table(api.app)
    undeclared = sorted(served - ROUTES.keys())
    stale = sorted(ROUTES.keys() - served)
    assert not undeclared, f"routes without an auth rule in ROUTES: {undeclared}"
    assert not stale, f"ROUTES declares routes the app does not serve: {stale}"
    public = sorted(k for k, v in ROUTES.items() if v.access is Access.PUBLIC)
    assert all(ROUTES[k].reason for k in public), "every public route says why"
    assert all(path == "/health" or method == "GET" for method, path in public)


def test_auth_matrix(api: Api) -> None:
    revoked = _revoked_token(api)
    seeded = seed(api)
    failures: list[str] = []
    cells = 0
    for key, rule in sorted(ROUTES.items(), key=lambda kv: kv[0][1]):
        method, template = key
        ctx = Ctx(api=api, seeded=seeded, extra={})
        if rule.prepare is not None:
            ctx.extra = rule.prepare(ctx)
        # refused callers first, while the route's target is still in its initial state
        order = sorted(CALLERS, key=lambda c: (c in ALLOWED[rule.access], c != "worker_a"))
        got_through = []
        for n, caller in enumerate(order):
            path, body, params = rule.build(ctx, n)
            headers, auth_params, cookies = _credentials(api, caller, revoked)
            expected = _expected_denial(rule, caller)
            before = db_snapshot(api) if expected is not None else None
            api.client.cookies.clear()
            for name, value in cookies.items():
                api.client.cookies.set(name, value)
            r = api.client.request(method, path, json=body, params={**params, **auth_params}, headers=headers)
            api.client.cookies.clear()
            cells += 1
            where = f"{method} {template} as {caller}: {r.status_code} {r.text[:200]}"
            if r.status_code >= 500:
                failures.append(f"5xx: {where}")
                continue
            if expected is None:
                if r.status_code in (401, 403):
                    failures.append(f"refused an allowed caller: {where}")
                elif r.is_success:
                    got_through.append(caller)
                continue
            status, code = expected
            if r.status_code != status or r.json().get("code") != code:
                failures.append(f"expected {status} {code}: {where}")
            if status == 401 and r.headers.get("www-authenticate", "").lower() != "bearer":
                failures.append(f"401 without 'WWW-Authenticate: Bearer': {where}")
            assert before is not None
            changed = snapshot_diff(before, db_snapshot(api))
            if changed:
                failures.append(f"refused request changed rows {changed}: {where}")
        if not got_through:
            failures.append(f"{method} {template}: no allowed caller got a 2xx (is the request well formed?)")
    assert cells == len(ROUTES) * len(CALLERS)
    assert not failures, "\n".join(failures)


def test_revocation_is_effective_on_the_next_request(api: Api) -> None:
    seeded = seed(api)
    r = api.post("/api/v1/tokens", {"role": "worker", "name": "worker-c"}, role="admin")
    token = r.json()
    headers = {"Authorization": f"Bearer {token['token']}"}
    r = api.client.post("/api/v1/claims", json={"campaign_id": seeded.auto_campaign["id"]}, headers=headers)
    assert r.status_code == 201, r.text
    grant = r.json()
    hb = f"/api/v1/claims/{grant['claim_id']}/heartbeat"
    assert api.client.post(hb, json={"epoch": grant["epoch"]}, headers=headers).status_code == 200
    assert api.post(f"/api/v1/tokens/{token['id']}/revoke", role="admin").status_code == 200
    before = db_snapshot(api)
    for path, body in [
        (hb, {"epoch": grant["epoch"]}),
        (f"/api/v1/claims/{grant['claim_id']}/trials", trial_body(grant, 0, 1.0)),
        ("/api/v1/claims", {}),
    ]:
        r = api.client.post(path, json=body, headers=headers)
        assert r.status_code == 401 and r.json()["code"] == "token_revoked", (path, r.text)
    assert api.client.get("/api/v1/campaigns", headers=headers).status_code == 401
    assert snapshot_diff(before, db_snapshot(api)) == {}
    # revoking twice keeps the first time; other tokens are unaffected
    again = api.post(f"/api/v1/tokens/{token['id']}/revoke", role="admin").json()
    assert again["revoked_at"] == api.get("/api/v1/tokens", role="admin").json()[-1]["revoked_at"]
    assert api.get("/api/v1/campaigns", role="worker").status_code == 200


@pytest.mark.parametrize(
    "header",
    [
        "Bearer",
        "Bearer ",
        "bearer fbl_",
        "Token {worker}",
        "Bearer {worker} extra",
        "Bearer {worker}\u00e9",
        "Bearer fbl_" + "x" * 5000,
    ],
)
def test_malformed_authorization_headers_are_401(api: Api, header: str) -> None:
    value = header.format(worker=api.tokens["worker"])
    r = api.client.get("/api/v1/campaigns", headers={"Authorization": value.encode("utf-8")})
    assert r.status_code == 401, r.text
    assert r.json()["code"] in {"unauthenticated", "invalid_token"}
