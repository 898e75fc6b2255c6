"""Routes of the dashboard: pages, the polled data JSON, staff actions, downloads and static files.

Every route here authenticates by the session cookie (:mod:`service.dashboard.sessions`), answers with
the headers of :mod:`service.dashboard.security`, and turns service errors into an HTML error page
(pages, downloads) or an ``ErrorBody``-shaped JSON (``/dashboard/api/...`` and every POST). Pages
without a session redirect to the sign-in page. Staff actions are JSON POSTs carrying the session's
CSRF token; the page's script sends them (the service accepts JSON bodies only).
"""

from __future__ import annotations

import hashlib
import json
import logging
import re
from collections.abc import Callable, Coroutine, Iterator
from datetime import datetime
from pathlib import Path
from typing import Annotated, Any, Literal
from urllib.parse import quote

from fastapi import APIRouter, Depends, Query, Request, Response
from fastapi import Path as PathParam
from fastapi.exceptions import RequestValidationError
from fastapi.responses import HTMLResponse, RedirectResponse, StreamingResponse
from fastapi.routing import APIRoute
from jinja2 import Environment, FileSystemLoader, StrictUndefined

from service import exports, order_sheet
from service.api.deps import CampaignId, CtxDep, RobotId
from service.dashboard import actions, api, attachments, sessions, viewmodel
from service.dashboard.errors import SignInRequired
from service.dashboard.lab_names import wafer_at
from service.dashboard.schemas import (
    ActionResult,
    AmendFabricationForm,
    CancelCampaignForm,
    CancelWaferForm,
    FabricationForm,
    LoginRequest,
    ManualTrialForm,
    OrderForm,
    RobotReasonForm,
)
from service.dashboard.security import IMAGE_CSP, secure
from service.dashboard.sessions import COOKIE_NAME, DashboardUser
from service.errors import FabloopError
from service.schemas import ROW_ID_MAX

log = logging.getLogger(__name__)

#: A wafer's index in its campaign and a robot's slot on its wafer: the lab's names in URLs.
WaferIndex = Annotated[
    int, PathParam(ge=0, le=ROW_ID_MAX, description="Wafer index in its campaign (0, 1, ...)")
]
Slot = Annotated[int, PathParam(ge=0, le=ROW_ID_MAX, description="Slot of the robot on its wafer")]

_HERE = Path(__file__).resolve().parent
STATIC_DIR = _HERE / "static"
TEMPLATE_DIR = _HERE / "templates"
#: A request that starts a GP fit waits this long for it before answering with the previous slices.
GP_WAIT_S = 0.25
_STATIC_TYPES = {
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".svg": "image/svg+xml",
    ".png": "image/png",
}


# ----------------------------------------------------------------------------- templates, static files


def _load_static() -> dict[str, tuple[bytes, str, str]]:
    files = {}
    for path in sorted(STATIC_DIR.iterdir()):
        if path.is_file() and path.suffix in _STATIC_TYPES:
            data = path.read_bytes()
            files[path.name] = (data, _STATIC_TYPES[path.suffix], hashlib.sha256(data).hexdigest()[:12])
    return files


_STATIC = _load_static()


def static_url(name: str) -> str:
    """The versioned URL of a static file (the version makes it cacheable forever)."""
    return f"/dashboard/static/{name}?v={_STATIC[name][2]}"


def _num(value: float | None, digits: int = 4) -> str:
    return "—" if value is None else f"{value:.{digits}g}"


def _when(value: datetime | None) -> str:
    return "—" if value is None else value.strftime("%Y-%m-%d %H:%M UTC")


templates = Environment(
    loader=FileSystemLoader(TEMPLATE_DIR),
    autoescape=True,  # every {{ }} is HTML-escaped; no template marks a value as safe
    undefined=StrictUndefined,
    trim_blocks=True,
    lstrip_blocks=True,
)
templates.globals["static"] = static_url
templates.filters["num"] = _num
templates.filters["when"] = _when


def render(name: str, status_code: int = 200, **context: Any) -> HTMLResponse:
    """Render a template to an HTML response."""
    return HTMLResponse(templates.get_template(name).render(**context), status_code=status_code)


def _json_bytes(data: Any) -> bytes:
    """Compact JSON with ``<``, ``>`` and ``&`` escaped (inert even if a browser sniffed it as HTML)."""
    text = json.dumps(data, separators=(",", ":"), ensure_ascii=False, allow_nan=False, default=str)
    return text.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026").encode("utf-8")


def _json(data: Any, status: int = 200, headers: dict[str, str] | None = None) -> Response:
    """A :func:`_json_bytes` response."""
    return Response(_json_bytes(data), status_code=status, media_type="application/json", headers=headers)


# ----------------------------------------------------------------------------- the route class


def _wants_json(request: Request) -> bool:
    return request.method != "GET" or request.url.path.startswith("/dashboard/api/")


def safe_next(target: str) -> str:
    """A post-sign-in destination, if it is a dashboard path (no open redirects)."""
    if (
        re.fullmatch(r"/dashboard(/[A-Za-z0-9_./?=&%-]*)?", target or "")
        and "//" not in target
        and ".." not in target
    ):
        return target
    return "/dashboard/"


class DashboardRoute(APIRoute):
    """Adds the security headers to every answer and renders errors as pages or JSON."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()

        async def route(request: Request) -> Response:
            try:
                response = await handler(request)
            except SignInRequired as exc:
                if _wants_json(request):
                    response = _json({"code": exc.code, "message": exc.message}, 401)
                else:
                    target = request.url.path + (f"?{request.url.query}" if request.url.query else "")
                    response = RedirectResponse(f"/dashboard/login?next={quote(target)}", status_code=303)
            except FabloopError as exc:
                response = _error_response(request, exc.status, exc.code, exc.message, exc.detail)
            except RequestValidationError as exc:
                response = _error_response(request, 422, *_validation_message(exc), None)
            secure(response.headers)
            return response

        return route


def _validation_message(exc: RequestValidationError) -> tuple[str, str]:
    """``(code, message)`` of a validation error, like the service's (the code is the error type when
    there is one kind; the message names the first field)."""
    errors = exc.errors()
    types = {str(e.get("type", "")) for e in errors}
    code = types.pop() if len(types) == 1 else "validation_error"
    first = errors[0] if errors else {}
    where = ".".join(str(p) for p in first.get("loc", ()) if p != "body")
    message = str(first.get("msg", "invalid input"))
    return code, f"{where}: {message}" if where else message


def _error_response(request: Request, status: int, code: str, message: str, detail: Any) -> Response:
    if _wants_json(request):
        body: dict[str, Any] = {"code": code, "message": message}
        if detail is not None:
            body["detail"] = detail
        return _json(body, status)
    return render("error.html", status, status=status, code=code, message=message, user=None)


# ----------------------------------------------------------------------------- dependencies


def current_user(request: Request, ctx: CtxDep) -> DashboardUser:
    """The signed-in user (pages redirect to sign-in otherwise)."""
    return sessions.resolve(ctx, request.cookies.get(COOKIE_NAME))


def posting_user(request: Request, user: Annotated[DashboardUser, Depends(current_user)]) -> DashboardUser:
    """The signed-in user of a state-changing request, after the CSRF and origin checks."""
    sessions.check_csrf(request, user)
    return user


UserDep = Annotated[DashboardUser, Depends(current_user)]
PostUserDep = Annotated[DashboardUser, Depends(posting_user)]

pages = APIRouter(route_class=DashboardRoute, include_in_schema=False)


# ----------------------------------------------------------------------------- sign in / out


@pages.get("/")
def root() -> Response:
    """The server's front page is the dashboard."""
    return RedirectResponse("/dashboard/", status_code=307)


@pages.get("/dashboard")
def dashboard_bare() -> Response:
    """``/dashboard`` → ``/dashboard/``."""
    return RedirectResponse("/dashboard/", status_code=307)


@pages.get("/dashboard/login")
def login_page(request: Request, ctx: CtxDep, next: Annotated[str, Query(max_length=500)] = "") -> Response:
    """The sign-in form (straight on to ``next`` when already signed in)."""
    try:
        sessions.resolve(ctx, request.cookies.get(COOKIE_NAME))
        return RedirectResponse(safe_next(next), status_code=303)
    except SignInRequired:
        pass
    return render("login.html", next=safe_next(next), user=None)


@pages.post("/dashboard/login")
def login(body: LoginRequest, request: Request, ctx: CtxDep) -> Response:
    """Open a session for a staff or admin token; the cookie is HttpOnly and SameSite=Strict."""
    sessions.check_origin(request)
    secret, user = sessions.sign_in(ctx, body.token, read_only=body.read_only)
    response = _json({"ok": True, "next": safe_next(body.next), "read_only": user.read_only})
    sessions.set_cookie(response, request, secret)
    log.info("dashboard sign-in: %s%s", user.principal.actor, " (read-only)" if user.read_only else "")
    return response


@pages.post("/dashboard/logout")
def logout(request: Request, ctx: CtxDep, user: PostUserDep) -> Response:
    """End the session."""
    sessions.sign_out(ctx, user)
    response = _json({"ok": True, "next": "/dashboard/login"})
    sessions.clear_cookie(response, request)
    return response


# ----------------------------------------------------------------------------- pages


@pages.get("/dashboard/")
def campaign_list(
    ctx: CtxDep,
    user: UserDep,
    after: Annotated[int | None, Query(ge=1, le=ROW_ID_MAX)] = None,
) -> Response:
    """Every campaign: status, strategy, wafers done of budget, best reward."""
    limit = 100
    rows = ctx.db.read(lambda s: viewmodel.campaign_rows(s, before=after, limit=limit))
    next_after = rows[-1]["id"] if len(rows) == limit else None
    return render("campaigns.html", rows=rows, user=user, next_after=next_after)


@pages.get("/dashboard/campaigns/{campaign_id}")
def campaign_page(campaign_id: CampaignId, ctx: CtxDep, user: UserDep) -> Response:
    """One campaign: wafer cards, the paper's figures, the order sheet, exports and staff actions."""
    header = ctx.db.read(lambda s: viewmodel.campaign_header(s, campaign_id))
    return render("campaign.html", c=header, user=user)


@pages.get("/dashboard/api/campaigns/{campaign_id}/data")
def campaign_data(campaign_id: CampaignId, request: Request, ctx: CtxDep, _: UserDep) -> Response:
    """The campaign page's data; ``ETag``/``If-None-Match`` make an unchanged poll a bodiless 304.

    The ETag is the campaign's state tag plus whether the display models (the GP slices and a mixed
    campaign's learned correlation) are fresh (``.f``) or still being fitted (``.p``); a fresh answer
    is built once per state and shared by every open page.
    """

    database = ctx.settings.url

    def read(session: Any) -> tuple[str, bytes | None]:
        etag = f'W/"{viewmodel.state_tag(session, campaign_id)}.f"'
        if request.headers.get("if-none-match") == etag:
            return etag, None
        cached = viewmodel.RESPONSES.get(database, etag)
        if cached is not None:
            return etag, cached
        tag = etag[3:-3]
        data = viewmodel.campaign_data(session, campaign_id, tag=tag, gp_wait_s=GP_WAIT_S)
        body = _json_bytes(data)
        if viewmodel.models_fresh(data):
            viewmodel.RESPONSES.put(database, etag, body)
            return etag, body
        return f'W/"{tag}.p"', body

    etag, body = ctx.db.read(read)
    headers = {"ETag": etag, "Cache-Control": "private, no-cache"}
    if body is None:
        return Response(status_code=304, headers=headers)
    return Response(body, media_type="application/json", headers=headers)


# ----------------------------------------------------------------------------- downloads


def _download(body: str | bytes | Iterator[str], media_type: str, filename: str) -> Response:
    """A file to save: ``body`` whole, or streamed piece by piece (an iterator: the exports)."""
    headers = {
        "Content-Disposition": f'attachment; filename="{filename}"',
        "Cache-Control": "private, no-store",
    }
    if isinstance(body, str | bytes):
        return Response(body, media_type=media_type, headers=headers)
    return StreamingResponse(body, media_type=media_type, headers=headers)


@pages.get("/dashboard/campaigns/{campaign_id}/export.json")
def export_json(campaign_id: CampaignId, ctx: CtxDep, _: UserDep) -> Response:
    """The whole campaign as the service's JSON export."""
    return _download(
        exports.stream_export(ctx, campaign_id), "application/json", f"campaign-{campaign_id}.json"
    )


@pages.get("/dashboard/campaigns/{campaign_id}/export.csv")
def export_csv(
    campaign_id: CampaignId,
    ctx: CtxDep,
    _: UserDep,
    level: Literal["wafers", "robots", "trials", "claims", "events"] = "robots",
) -> Response:
    """One level of the campaign as CSV."""
    return _download(
        exports.stream_csv(ctx, campaign_id, level), "text/csv", f"campaign-{campaign_id}-{level}.csv"
    )


@pages.get("/dashboard/campaigns/{campaign_id}/wafers/{index}/order-sheet.{fmt}")
def order_sheet_file(
    campaign_id: CampaignId, index: WaferIndex, fmt: Literal["csv", "json", "html"], ctx: CtxDep, _: UserDep
) -> Response:
    """A wafer's order sheet (``service.order_sheet``: one row per slot, absolute dimensions), by its
    campaign and wafer index; the printable HTML page opens in the browser, CSV and JSON download."""

    def read(session: Any) -> order_sheet.SheetFile:
        wafer = wafer_at(session, campaign_id, index)
        return order_sheet.render_order_sheet(session, wafer.wafer_id, fmt, ctx.clock.now())

    sheet = ctx.db.read(read)
    return Response(
        sheet.body,
        media_type=sheet.media_type,
        headers={**sheet.headers, "Cache-Control": "private, no-store"},
    )


@pages.get("/dashboard/robots/{robot_id}/gait")
def gait_image(robot_id: RobotId, request: Request, ctx: CtxDep, _: UserDep) -> Response:
    """A robot's gait picture or animation."""
    row = ctx.db.read(lambda s: attachments.load_gait(s, robot_id))
    etag = f'"{row.sha256}"'
    headers = {"ETag": etag, "Cache-Control": "private, max-age=3600", "Content-Security-Policy": IMAGE_CSP}
    if request.headers.get("if-none-match") == etag:
        return Response(status_code=304, headers=headers)
    return Response(row.data, media_type=row.media_type, headers=headers)


@pages.get("/dashboard/static/{name}")
def static_file(name: str, request: Request, v: str = "") -> Response:
    """A script, style sheet or picture of the dashboard (a fixed list; no paths)."""
    found = _STATIC.get(name)
    if found is None:
        return _json({"code": "not_found", "message": f"no static file {name[:80]!r}"}, 404)
    data, media_type, digest = found
    etag = f'"{digest}"'
    cache = "public, max-age=31536000, immutable" if v == digest else "no-cache"
    headers = {"ETag": etag, "Cache-Control": cache}
    if request.headers.get("if-none-match") == etag:
        return Response(status_code=304, headers=headers)
    return Response(data, media_type=media_type, headers=headers)


# ----------------------------------------------------------------------------- staff actions


_WAFER = "/dashboard/api/campaigns/{campaign_id}/wafers/{index}"
_ROBOT = _WAFER + "/robots/{slot}"


@pages.post(f"{_WAFER}/order", response_model=ActionResult)
def order_wafer(
    campaign_id: CampaignId, index: WaferIndex, body: OrderForm, ctx: CtxDep, user: PostUserDep
) -> ActionResult:
    """Place the order of a proposed wafer."""
    return actions.order(ctx, user, campaign_id, index, body)


@pages.post(f"{_WAFER}/fabricated", response_model=ActionResult)
def record_fabrication(
    campaign_id: CampaignId, index: WaferIndex, body: FabricationForm, ctx: CtxDep, user: PostUserDep
) -> ActionResult:
    """Record an ordered wafer's arrival with its defective slots (every slot defective: confirm)."""
    return actions.fabricated(ctx, user, campaign_id, index, body)


@pages.post(f"{_WAFER}/fabrication", response_model=ActionResult)
def amend_fabrication(
    campaign_id: CampaignId, index: WaferIndex, body: AmendFabricationForm, ctx: CtxDep, user: PostUserDep
) -> ActionResult:
    """Correct a wafer's fabrication record while none of its robots has a trial."""
    return actions.amend_fabrication(ctx, user, campaign_id, index, body)


@pages.post(f"{_WAFER}/cancel", response_model=ActionResult)
def cancel_wafer(
    campaign_id: CampaignId, index: WaferIndex, body: CancelWaferForm, ctx: CtxDep, user: PostUserDep
) -> ActionResult:
    """Cancel a wafer that is not complete (confirm)."""
    return actions.cancel_wafer(ctx, user, campaign_id, index, body)


@pages.post(f"{_ROBOT}/return", response_model=ActionResult)
def return_robot(
    campaign_id: CampaignId,
    index: WaferIndex,
    slot: Slot,
    body: RobotReasonForm,
    ctx: CtxDep,
    user: PostUserDep,
) -> ActionResult:
    """Return a robot that needs attention to service."""
    return actions.return_robot(ctx, user, campaign_id, index, slot, body)


@pages.post(f"{_ROBOT}/broken", response_model=ActionResult)
def mark_broken(
    campaign_id: CampaignId,
    index: WaferIndex,
    slot: Slot,
    body: RobotReasonForm,
    ctx: CtxDep,
    user: PostUserDep,
) -> ActionResult:
    """Mark a robot of a wafer under test broken."""
    return actions.mark_broken(ctx, user, campaign_id, index, slot, body)


@pages.post(f"{_ROBOT}/trials", response_model=ActionResult)
def manual_trial(
    campaign_id: CampaignId,
    index: WaferIndex,
    slot: Slot,
    body: ManualTrialForm,
    ctx: CtxDep,
    user: PostUserDep,
) -> ActionResult:
    """Enter a trial run by hand on a real test stand."""
    return actions.manual_trial(ctx, user, campaign_id, index, slot, body)


@pages.post("/dashboard/api/campaigns/{campaign_id}/cancel", response_model=ActionResult)
def cancel_campaign(
    campaign_id: CampaignId, body: CancelCampaignForm, ctx: CtxDep, user: PostUserDep
) -> ActionResult:
    """Cancel the campaign."""
    return actions.cancel_campaign(ctx, user, campaign_id, body)


#: Everything the dashboard adds to the app (``service.main`` includes it).
router = APIRouter()
router.include_router(pages)
router.include_router(api.router)
