"""S1: the auth matrix. Every route of the app's route table × every kind of caller.

The expected outcome of each (route, caller) pair is declared once, in ``ROUTES`` below. A route the
app serves that the table does not declare fails the test, and so does a declared route the app no
longer serves. Every refused request (401/403, or the dashboard's redirect to its sign-in page) must
leave the database exactly as it was (all rows of all tables compared, not just counts).

Two authentication schemes share the app: ``/api/v1`` takes a bearer token in the Authorization
header only, the dashboard (``/dashboard``) takes its session cookie only. So a signed-in staff
browser session (caller ``staff_session``) gets 401 from the API, and every bearer caller is "not
signed in" for the dashboard (pages redirect to sign-in, its JSON routes answer 401).
"""

from __future__ import annotations

import base64
import io
import re
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from datetime import timedelta
from enum import Enum
from typing import Any

import pytest
from contract_helpers import Seeded, db_snapshot, route_table, seed, snapshot_diff
from service_helpers import Api, controller_for, small_campaign, trial_body

from service import auth
from service.dashboard.sessions import COOKIE_NAME
from service.schemas import Role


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
    #: The worker holding the claim (the fenced claim writes; an admin needs X-Fabloop-Override, which
    #: tests/service/test_claims.py covers).
    OWNER = "owner"
    #: Staff, admin, or the worker holding the robot's claim (gait uploads).
    STAFF_OR_HOLDER = "staff_or_holder"
    #: Admin only (tokens).
    ADMIN = "admin"
    #: A dashboard page: the session cookie, else a 303 to the sign-in page.
    SESSION_PAGE = "session_page"
    #: A dashboard JSON route or staff action: the session cookie (and CSRF token), else 401.
    SESSION_API = "session_api"


#: Callers without a valid token, and the 401 code each must get.
UNAUTHENTICATED: dict[str, str] = {
    "anonymous": "unauthenticated",
    "malformed": "invalid_token",
    "wrong_scheme": "invalid_token",
    "unknown": "invalid_token",
    "revoked": "token_revoked",
    # A token (admin, the strongest role) whose expires_at has passed by the service's clock.
    "expired": "token_expired",
    # A valid worker token in the query string (and a cookie), no header: tokens only count in the header.
    "query_string": "unauthenticated",
}
#: Callers with a valid token.
AUTHENTICATED = ("worker_a", "worker_b", "staff", "admin")
#: A browser signed in to the dashboard with the staff token (cookie + CSRF header, no bearer header).
SESSION = "staff_session"
CALLERS = (*UNAUTHENTICATED, *AUTHENTICATED, SESSION)

#: Valid callers each access level lets through; the others get 403.
ALLOWED: dict[Access, frozenset[str]] = {
    Access.PUBLIC: frozenset(CALLERS),
    Access.ANY: frozenset(AUTHENTICATED),
    Access.STAFF: frozenset({"staff", "admin"}),
    Access.WORKER: frozenset({"worker_a", "worker_b", "admin"}),
    Access.OWNER: frozenset({"worker_a"}),
    Access.STAFF_OR_HOLDER: frozenset({"worker_a", "staff", "admin"}),
    Access.ADMIN: frozenset({"admin"}),
    Access.SESSION_PAGE: frozenset({SESSION}),
    Access.SESSION_API: frozenset({SESSION}),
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


def _fresh_claim_with_budget(ctx: Ctx) -> dict[str, Any]:
    """A claim on a campaign whose budget has an index for every caller (a worker's index must be below
    ``trials_per_robot``)."""
    campaign = _fresh_campaign(ctx, trials_per_robot=len(CALLERS) + 1)["campaign"]
    body = {"worker_name": "worker-a", "campaign_id": campaign["id"]}
    r = ctx.api.post("/api/v1/claims", body, role="worker")
    assert r.status_code == 201, r.text
    return {"grant": r.json()}


def _fabricated_wafer(ctx: Ctx) -> dict[str, Any]:
    out = _ordered_wafer(ctx)
    r = ctx.api.post(f"/api/v1/wafers/{out['wafer_id']}/fabricated", {"defective_slots": [0]})
    assert r.status_code == 200, r.text
    return out


def _ready_robot_of_a_fabricated_wafer(ctx: Ctx) -> dict[str, Any]:
    out = _fabricated_wafer(ctx)
    wafer = ctx.api.get(f"/api/v1/wafers/{out['wafer_id']}").json()
    return {"robot_id": next(r["id"] for r in wafer["robots"] if r["status"] == "ready")}


def _robot_needing_attention(ctx: Ctx) -> dict[str, Any]:
    """A robot whose one allowed evaluation failed (``max_failures`` 1), in a wafer still being tested."""
    campaign = _fresh_campaign(ctx, max_failures=1, wafer_capacity=2)["campaign"]
    body = {"worker_name": "worker-a", "campaign_id": campaign["id"]}
    grant = ctx.api.post("/api/v1/claims", body, role="worker").json()
    release = {"epoch": grant["epoch"], "reason": "driver exited 4", "evaluation_failed": True}
    r = ctx.api.post(f"/api/v1/claims/{grant['claim_id']}/release", release, role="worker")
    assert r.status_code == 200 and r.json()["status"] == "needs_attention", r.text
    return {"robot_id": grant["robot"]["id"]}


def _dash_wafer(ctx: Ctx) -> str:
    """The dashboard's path of wafer 0 of the prepared campaign (the lab's names: campaign, index)."""
    return f"/dashboard/api/campaigns/{ctx.extra['campaign']['id']}/wafers/0"


def _dashboard_robot(ctx: Ctx, robot_id: int) -> dict[str, Any]:
    """The dashboard's path of a robot: its campaign, wafer index and slot."""
    robot = ctx.api.get(f"/api/v1/robots/{robot_id}").json()
    wafer = ctx.api.get(f"/api/v1/wafers/{robot['wafer_id']}").json()
    path = f"/dashboard/api/campaigns/{robot['campaign_id']}/wafers/{wafer['index']}/robots/{robot['slot']}"
    return {"robot_id": robot_id, "robot_path": path}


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


def _put(
    path: Callable[[Ctx], str], body: Callable[[Ctx, int], Any]
) -> Callable[[Ctx, int], tuple[str, Any, dict]]:
    return lambda ctx, n: (path(ctx), body(ctx, n), {})


def _gait_body() -> dict[str, Any]:
    from PIL import Image

    buf = io.BytesIO()
    Image.new("RGB", (4, 3), (200, 40, 40)).save(buf, format="PNG")
    return {"media_type": "image/png", "data_base64": base64.b64encode(buf.getvalue()).decode()}


def _upload_gait(ctx: Ctx) -> dict[str, Any]:
    r = ctx.api.client.put(
        f"/api/v1/robots/{ctx.seeded.robot_id}/gait", json=_gait_body(), headers=ctx.api.h("staff")
    )
    assert r.status_code == 200, r.text
    return {}


def _cross_evaluation(ctx: Ctx, n: int) -> dict[str, Any]:
    wafers = ctx.api.get(f"/api/v1/campaigns/{ctx.seeded.auto_campaign['id']}/wafers").json()["items"]
    ids = [r["id"] for r in wafers[0]["robots"][:2]]
    return {"robot_ids": ids, "rewards": [[1.0, 0.5 + n], [0.25, 2.0]], "notes": "matrix"}


def _upload_cross_evaluation(ctx: Ctx) -> dict[str, Any]:
    path = f"/api/v1/campaigns/{ctx.seeded.auto_campaign['id']}/cross-evaluation"
    r = ctx.api.client.put(path, json=_cross_evaluation(ctx, 0), headers=ctx.api.h("staff"))
    assert r.status_code == 200, r.text
    return {}


def _static_name() -> str:
    from service.dashboard.routes import STATIC_DIR

    return sorted(p.name for p in STATIC_DIR.iterdir() if p.suffix in (".js", ".css"))[0]


@dataclass(frozen=True)
class Session:
    """A signed-in dashboard session: its cookie and CSRF token."""

    cookie: str
    csrf: str


def sign_in(api: Api, token: str) -> Session:
    """Sign in to the dashboard with an API token; return the session's cookie and CSRF token."""
    r = api.client.post("/dashboard/login", json={"token": token})
    assert r.status_code == 200, r.text
    cookie = r.cookies.get(COOKIE_NAME)
    assert cookie, r.headers
    api.client.cookies.clear()
    page = api.client.get(
        "/dashboard/", headers={"Cookie": f"{COOKIE_NAME}={cookie}"}, follow_redirects=False
    )
    assert page.status_code == 200, page.text[:300]
    found = re.search(r'<meta name="csrf-token" content="([^"]+)">', page.text)
    assert found, "no CSRF token in the page"
    return Session(cookie=cookie, csrf=found.group(1))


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
    ("GET", "/docs/assets/{name}"): Rule(
        Access.PUBLIC,
        _get(lambda ctx: "/docs/assets/swagger-ui.css"),
        reason="the Swagger UI files of /docs, served here (no CDN)",
    ),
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
    ("POST", "/api/v1/wafers/{wafer_id}/fabrication"): Rule(
        Access.STAFF,
        _post(
            lambda ctx: f"/api/v1/wafers/{ctx.extra['wafer_id']}/fabrication",
            lambda ctx, n: {"defective_slots": [1], "reason": "typed the wrong slot"},
        ),
        prepare=_fabricated_wafer,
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
    ("POST", "/api/v1/robots/{robot_id}/return"): Rule(
        Access.STAFF,
        _post(
            lambda ctx: f"/api/v1/robots/{ctx.extra['robot_id']}/return", lambda ctx, n: {"reason": "fixed"}
        ),
        prepare=_robot_needing_attention,
    ),
    ("POST", "/api/v1/robots/{robot_id}/broken"): Rule(
        Access.STAFF,
        _post(
            lambda ctx: f"/api/v1/robots/{ctx.extra['robot_id']}/broken", lambda ctx, n: {"reason": "leg off"}
        ),
        prepare=_ready_robot_of_a_fabricated_wafer,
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
        Access.OWNER, _post(_claim_path("trials"), _claim_trial), prepare=_fresh_claim_with_budget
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
    # the dashboard's /api/v1 additions (bearer tokens)
    ("PUT", "/api/v1/robots/{robot_id}/gait"): Rule(
        Access.STAFF_OR_HOLDER,
        _put(
            lambda ctx: f"/api/v1/robots/{ctx.extra['grant']['robot']['id']}/gait",
            lambda ctx, n: _gait_body(),
        ),
        prepare=_fresh_claim,
    ),
    ("GET", "/api/v1/robots/{robot_id}/gait"): Rule(
        Access.ANY, _get(lambda ctx: _ROBOT(ctx) + "/gait"), prepare=lambda ctx: _upload_gait(ctx)
    ),
    ("DELETE", "/api/v1/robots/{robot_id}/gait"): Rule(
        Access.STAFF,
        lambda ctx, n: (_ROBOT(ctx) + "/gait", None, {}),
        prepare=lambda ctx: _upload_gait(ctx),
    ),
    ("PUT", "/api/v1/campaigns/{campaign_id}/cross-evaluation"): Rule(
        Access.STAFF, _put(lambda ctx: _CAMPAIGN(ctx) + "/cross-evaluation", _cross_evaluation)
    ),
    ("GET", "/api/v1/campaigns/{campaign_id}/cross-evaluation"): Rule(
        Access.ANY, _get(lambda ctx: _CAMPAIGN(ctx) + "/cross-evaluation"), prepare=_upload_cross_evaluation
    ),
    # the dashboard (session cookie)
    ("GET", "/"): Rule(Access.PUBLIC, _get(lambda ctx: "/"), reason="redirects to the dashboard"),
    ("GET", "/dashboard"): Rule(
        Access.PUBLIC, _get(lambda ctx: "/dashboard"), reason="redirects to /dashboard/"
    ),
    ("GET", "/dashboard/login"): Rule(
        Access.PUBLIC, _get(lambda ctx: "/dashboard/login"), reason="the sign-in form"
    ),
    ("POST", "/dashboard/login"): Rule(
        Access.PUBLIC,
        _post(lambda ctx: "/dashboard/login", lambda ctx, n: {"token": ctx.api.tokens["staff"]}),
        reason="signing in: the credential is the token in the body, checked by test_dashboard_sign_in",
    ),
    ("GET", "/dashboard/static/{name}"): Rule(
        Access.PUBLIC, _get(lambda ctx: f"/dashboard/static/{_static_name()}"), reason="scripts and styles"
    ),
    ("GET", "/dashboard/"): Rule(Access.SESSION_PAGE, _get(lambda ctx: "/dashboard/")),
    ("GET", "/dashboard/campaigns/{campaign_id}"): Rule(
        Access.SESSION_PAGE, _get(lambda ctx: f"/dashboard/campaigns/{ctx.seeded.auto_campaign['id']}")
    ),
    ("GET", "/dashboard/campaigns/{campaign_id}/export.json"): Rule(
        Access.SESSION_PAGE,
        _get(lambda ctx: f"/dashboard/campaigns/{ctx.seeded.auto_campaign['id']}/export.json"),
    ),
    ("GET", "/dashboard/campaigns/{campaign_id}/export.csv"): Rule(
        Access.SESSION_PAGE,
        _get(lambda ctx: f"/dashboard/campaigns/{ctx.seeded.auto_campaign['id']}/export.csv", level="trials"),
    ),
    ("GET", "/dashboard/campaigns/{campaign_id}/wafers/{index}/order-sheet.{fmt}"): Rule(
        Access.SESSION_PAGE,
        _get(lambda ctx: f"/dashboard/campaigns/{ctx.seeded.manual_campaign['id']}/wafers/0/order-sheet.csv"),
    ),
    ("GET", "/dashboard/robots/{robot_id}/gait"): Rule(
        Access.SESSION_PAGE,
        _get(lambda ctx: f"/dashboard/robots/{ctx.seeded.robot_id}/gait"),
        prepare=lambda ctx: _upload_gait(ctx),
    ),
    ("GET", "/dashboard/api/campaigns/{campaign_id}/data"): Rule(
        Access.SESSION_API,
        _get(lambda ctx: f"/dashboard/api/campaigns/{ctx.seeded.auto_campaign['id']}/data"),
    ),
    ("POST", "/dashboard/api/campaigns/{campaign_id}/wafers/{index}/order"): Rule(
        Access.SESSION_API,
        _post(lambda ctx: _dash_wafer(ctx) + "/order", lambda ctx, n: {"notes": "x"}),
        prepare=lambda ctx: _fresh_campaign(ctx, auto_fabricate=False),
    ),
    ("POST", "/dashboard/api/campaigns/{campaign_id}/wafers/{index}/fabricated"): Rule(
        Access.SESSION_API,
        _post(lambda ctx: _dash_wafer(ctx) + "/fabricated", lambda ctx, n: {"defective_slots": "1"}),
        prepare=_ordered_wafer,
    ),
    ("POST", "/dashboard/api/campaigns/{campaign_id}/wafers/{index}/fabrication"): Rule(
        Access.SESSION_API,
        _post(
            lambda ctx: _dash_wafer(ctx) + "/fabrication",
            lambda ctx, n: {"defective_slots": "1", "reason": "typo"},
        ),
        prepare=_fabricated_wafer,
    ),
    ("POST", "/dashboard/api/campaigns/{campaign_id}/wafers/{index}/cancel"): Rule(
        Access.SESSION_API,
        _post(lambda ctx: _dash_wafer(ctx) + "/cancel", lambda ctx, n: {"reason": "x", "confirm": True}),
        prepare=lambda ctx: _fresh_campaign(ctx, auto_fabricate=False),
    ),
    ("POST", "/dashboard/api/campaigns/{campaign_id}/wafers/{index}/robots/{slot}/return"): Rule(
        Access.SESSION_API,
        _post(lambda ctx: ctx.extra["robot_path"] + "/return", lambda ctx, n: {"reason": "fixed"}),
        prepare=lambda ctx: _dashboard_robot(ctx, _robot_needing_attention(ctx)["robot_id"]),
    ),
    ("POST", "/dashboard/api/campaigns/{campaign_id}/wafers/{index}/robots/{slot}/broken"): Rule(
        Access.SESSION_API,
        _post(lambda ctx: ctx.extra["robot_path"] + "/broken", lambda ctx, n: {"reason": "leg off"}),
        prepare=lambda ctx: _dashboard_robot(ctx, _ready_robot_of_a_fabricated_wafer(ctx)["robot_id"]),
    ),
    ("POST", "/dashboard/api/campaigns/{campaign_id}/cancel"): Rule(
        Access.SESSION_API,
        _post(
            lambda ctx: f"/dashboard/api/campaigns/{ctx.extra['campaign']['id']}/cancel",
            lambda ctx, n: {"confirm": True},
        ),
        prepare=_fresh_campaign,
    ),
    ("POST", "/dashboard/api/campaigns/{campaign_id}/wafers/{index}/robots/{slot}/trials"): Rule(
        Access.SESSION_API,
        _post(
            lambda ctx: ctx.extra["robot_path"] + "/trials",
            lambda ctx, n: {
                "controller": ", ".join(str(v) for v in controller_for(ctx.seeded.grant["campaign"], 0.4)),
                "reward": "0.5",
                "operator": "A. Liao",
            },
        ),
        prepare=lambda ctx: _dashboard_robot(ctx, _ready_robot(ctx)),
    ),
    ("POST", "/dashboard/logout"): Rule(
        Access.SESSION_API,
        _post(lambda ctx: "/dashboard/logout", lambda ctx, n: {}),
        # its own session: signing out must not end the one the other routes use
        prepare=lambda ctx: {"session": sign_in(ctx.api, ctx.api.tokens["staff"])},
    ),
}


def _ready_robot(ctx: Ctx) -> int:
    wafers = ctx.api.get(f"/api/v1/campaigns/{ctx.seeded.auto_campaign['id']}/wafers").json()["items"]
    return next(r["id"] for w in wafers for r in w["robots"] if r["status"] == "ready")


def _credentials(
    api: Api, caller: str, revoked: str, session: Session, expired: str = ""
) -> tuple[dict[str, str], dict[str, str], dict[str, str]]:
    """``(headers, query params, cookies)`` of a caller."""
    worker = api.tokens["worker"]
    match caller:
        case "staff_session":
            return {"Cookie": f"{COOKIE_NAME}={session.cookie}", "X-CSRF-Token": session.csrf}, {}, {}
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
        case "expired":
            assert expired
            return {"Authorization": f"Bearer {expired}"}, {}, {}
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


def _expired_token(api: Api, *, role: Role = Role.STAFF, ago_s: float = 1.0) -> str:
    """A token of ``role`` that expired ``ago_s`` seconds ago by the app's (fake) clock.

    Written straight to the database: the API only creates tokens that expire in the future, and
    moving the shared fake clock a day ahead would also lapse the leases and sessions of the test.
    """
    ctx = api.ctx
    expires_at = ctx.clock.now() - timedelta(seconds=ago_s)
    return ctx.db.write(
        lambda s: auth.create_token(
            s, role=role, name="expired", now=expires_at - timedelta(days=1), expires_at=expires_at
        )[1]
    )


def _expected_denial(rule: Rule, caller: str) -> tuple[int, str | None] | None:
    """``(status, code)`` a caller must get, or ``None`` if it is let through (code ``None``: a redirect)."""
    if caller in ALLOWED[rule.access]:
        return None
    if rule.access is Access.SESSION_PAGE:
        return 303, None
    if rule.access is Access.SESSION_API:
        return 401, "sign_in_required"
    if caller == SESSION:
        return 401, "unauthenticated"  # a dashboard cookie is not an API credential
    if caller in UNAUTHENTICATED:
        return 401, UNAUTHENTICATED[caller]
    if rule.access is Access.OWNER and caller == "admin":
        return 403, "override_required"
    if rule.access in (Access.OWNER, Access.STAFF_OR_HOLDER) and caller == "worker_b":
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
    assert all(method == "GET" or path == "/dashboard/login" for method, path in public)


def test_auth_matrix(api: Api) -> None:
    revoked = _revoked_token(api)
    expired = _expired_token(api, role=Role.ADMIN)
    seeded = seed(api)
    shared_session = sign_in(api, api.tokens["staff"])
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
            session = ctx.extra.get("session", shared_session)
            headers, auth_params, cookies = _credentials(api, caller, revoked, session, expired)
            expected = _expected_denial(rule, caller)
            before = db_snapshot(api) if expected is not None else None
            api.client.cookies.clear()
            for name, value in cookies.items():
                api.client.cookies.set(name, value)
            r = api.client.request(
                method,
                path,
                json=body,
                params={**params, **auth_params},
                headers=headers,
                follow_redirects=False,
            )
            api.client.cookies.clear()
            cells += 1
            where = f"{method} {template} as {caller}: {r.status_code} {r.text[:200]}"
            if r.status_code >= 500:
                failures.append(f"5xx: {where}")
                continue
            if expected is None:
                if r.status_code in (401, 403) or (
                    r.status_code == 303 and r.headers.get("location", "").startswith("/dashboard/login")
                ):
                    failures.append(f"refused an allowed caller: {where}")
                elif r.is_success or (rule.access is Access.PUBLIC and r.is_redirect):
                    got_through.append(caller)
                continue
            status, code = expected
            if code is None:  # a dashboard page: redirected to the sign-in page, back to this page
                location = r.headers.get("location", "")
                if r.status_code != 303 or not location.startswith("/dashboard/login?next="):
                    failures.append(f"expected a 303 to the sign-in page: {where} {location}")
            elif r.status_code != status or r.json().get("code") != code:
                failures.append(f"expected {status} {code}: {where}")
            bearer_api = rule.access not in (Access.SESSION_PAGE, Access.SESSION_API)
            if status == 401 and bearer_api and r.headers.get("www-authenticate", "").lower() != "bearer":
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


def test_dashboard_sign_in_and_session_rules(api: Api) -> None:
    seeded = seed(api)
    refused = [
        (api.tokens["worker"], 403, "forbidden"),  # worker tokens are for daemons
        ("fbl_" + "C" * 43, 401, "invalid_token"),
        ("not-a-token", 401, "invalid_token"),
        (_revoked_token(api), 401, "token_revoked"),
        (_expired_token(api), 401, "token_expired"),
    ]
    before = db_snapshot(api)
    for token, status, code in refused:
        r = api.client.post("/dashboard/login", json={"token": token})
        assert (r.status_code, r.json()["code"]) == (status, code), r.text
        assert COOKIE_NAME not in r.cookies
    assert snapshot_diff(before, db_snapshot(api)) == {}

    # a staff action needs this session's CSRF token; a read-only session may not act
    r = api.post("/api/v1/tokens", {"role": "staff", "name": "browser"}, role="admin")
    token = r.json()
    session = sign_in(api, token["token"])
    wafer = f"/dashboard/api/campaigns/{seeded.manual_campaign['id']}/wafers/0/order"
    cookie = {"Cookie": f"{COOKIE_NAME}={session.cookie}"}
    before = db_snapshot(api)
    for extra in (
        {},
        {"X-CSRF-Token": "wrong"},
        {"X-CSRF-Token": session.csrf, "Origin": "https://evil.example"},
    ):
        r = api.client.post(wafer, json={"notes": "x"}, headers=cookie | extra)
        assert (r.status_code, r.json()["code"]) == (403, "csrf_failed"), (extra, r.text)
    r = api.client.post("/dashboard/login", json={"token": token["token"], "read_only": True})
    ro_cookie = {"Cookie": f"{COOKIE_NAME}={r.cookies.get(COOKIE_NAME)}"}
    api.client.cookies.clear()
    page = api.client.get("/dashboard/", headers=ro_cookie)
    ro_csrf = re.search(r'<meta name="csrf-token" content="([^"]+)">', page.text).group(1)
    after_login = db_snapshot(api)
    r = api.client.post(wafer, json={"notes": "x"}, headers=ro_cookie | {"X-CSRF-Token": ro_csrf})
    assert (r.status_code, r.json()["code"]) == (403, "read_only_session"), r.text
    assert snapshot_diff(after_login, db_snapshot(api)).keys() <= {"dashboard_session"}
    assert snapshot_diff(before, after_login).keys() <= {"dashboard_session"}

    # revoking the token ends its sessions on the next request
    page = f"/dashboard/campaigns/{seeded.auto_campaign['id']}"
    assert api.client.get(page, headers=cookie, follow_redirects=False).status_code == 200
    assert api.post(f"/api/v1/tokens/{token['id']}/revoke", role="admin").status_code == 200
    r = api.client.get(page, headers=cookie, follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"].startswith("/dashboard/login?next=")
    r = api.client.get(f"/dashboard/api/campaigns/{seeded.auto_campaign['id']}/data", headers=cookie)
    assert (r.status_code, r.json()["code"]) == (401, "sign_in_required")
