"""The application factory: ``create_app(settings)`` builds the FastAPI app, its runtime, its reaper and
its planner.

Errors are turned into HTTP answers here, once: every :class:`~service.errors.FabloopError` becomes its
status with an :class:`~service.schemas.ErrorBody`; request validation errors are 422 ``ErrorBody``;
a database outage is 503. A pure-ASGI guard in front of the app caps the body size (413), requires
JSON bodies (415) and rejects malformed JSON (invalid UTF-8, duplicate keys, NaN/Infinity literals,
extreme nesting) before any route runs, so bad input never reaches the database.
"""

from __future__ import annotations

import gc
import json
import logging
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from sqlalchemy.exc import DBAPIError, OperationalError
from starlette.exceptions import HTTPException as StarletteHTTPException

from service import log_redaction
from service.api import campaigns, claims, health, robots, tokens, wafers
from service.clock import Clock, SystemClock
from service.config import Settings, code_version, get_settings
from service.context import ServiceContext
from service.dashboard.apidocs import router as apidocs_router
from service.dashboard.routes import router as dashboard_router
from service.db import Database
from service.errors import FabloopError
from service.planner import Planner
from service.ratelimit import RateGuard, TokenBuckets
from service.reaper import Reaper

log = logging.getLogger(__name__)

_STATUS_CODES = {
    400: "bad_request",
    401: "unauthenticated",
    403: "forbidden",
    404: "not_found",
    405: "method_not_allowed",
    406: "not_acceptable",
    413: "body_too_large",
    415: "unsupported_media_type",
    422: "validation_error",
}


def _error(
    status: int, code: str, message: str, detail: Any = None, headers: dict[str, str] | None = None
) -> JSONResponse:
    body: dict[str, Any] = {"code": code, "message": message}
    if detail is not None:
        body["detail"] = detail
    return JSONResponse(status_code=status, content=body, headers=headers)


# ----------------------------------------------------------------------------- the body guard

#: Media types an /api/ route may take besides JSON (robot gait images); only the size cap applies.
_BINARY_MEDIA_PREFIXES = ("image/",)


class _BadJson(Exception):
    def __init__(self, status: int, code: str, message: str) -> None:
        super().__init__(message)
        self.status, self.code, self.message = status, code, message


def _reject_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise _BadJson(400, "duplicate_key", f"duplicate JSON key {key[:64]!r}")
        out[key] = value
    return out


def _reject_constant(name: str) -> Any:
    raise _BadJson(422, "finite_number", f"{name} is not a finite number (JSON has no NaN or Infinity)")


def _depth(value: Any, limit: int) -> int:
    """Nesting depth of a parsed JSON value (iterative; stops counting past ``limit``)."""
    deepest, stack = 0, [(value, 1)]
    while stack:
        node, d = stack.pop()
        if isinstance(node, dict | list):
            deepest = max(deepest, d)
            if deepest > limit:
                return deepest
            children = node.values() if isinstance(node, dict) else node
            stack.extend((c, d + 1) for c in children if isinstance(c, dict | list))
    return deepest


def check_json_body(body: bytes, *, max_depth: int) -> None:
    """Reject a body that is not strict, finite, duplicate-free JSON of bounded depth.

    Raises:
        _BadJson: with the status and code to answer.
    """
    try:
        text = body.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise _BadJson(400, "invalid_utf8", f"body is not valid UTF-8 (byte {exc.start})") from None
    try:
        value = json.loads(text, object_pairs_hook=_reject_duplicates, parse_constant=_reject_constant)
    except RecursionError:
        raise _BadJson(400, "json_too_deep", f"JSON nested deeper than {max_depth} levels") from None
    except json.JSONDecodeError as exc:
        raise _BadJson(400, "malformed_json", f"body is not JSON: {exc.msg} at position {exc.pos}") from None
    if _depth(value, max_depth) > max_depth:
        raise _BadJson(400, "json_too_deep", f"JSON nested deeper than {max_depth} levels")


class CatchAll:
    """ASGI middleware: an unexpected exception becomes a 500 ``internal_error`` answer, logged once, and
    the connection stays open.

    Starlette's handler for ``Exception`` answers and then re-raises to the server, which logs "Exception
    in ASGI application" and drops the client's keep-alive connection; catching it here, inside that
    layer, keeps the connection (a worker's next request on it does not fail with a reset).

    Args:
        app: The wrapped ASGI app.
    """

    def __init__(self, app: Callable[..., Awaitable[None]]) -> None:
        self.app = app

    async def __call__(
        self, scope: dict[str, Any], receive: Callable[..., Any], send: Callable[..., Any]
    ) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = False

        async def tracking_send(message: dict[str, Any]) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, receive, tracking_send)
        except Exception:
            log.exception("unhandled error")
            if started:  # the answer is half sent: only closing the connection can end it
                raise
            await _error(500, "internal_error", "internal server error")(scope, receive, send)


class BodyGuard:
    """ASGI middleware: body cap (413) on every request; under ``/api/`` also a JSON content type (415)
    and strict JSON (400/422).

    Args:
        app: The wrapped ASGI app.
        max_bytes: Largest accepted body.
        max_depth: Deepest accepted JSON nesting.
    """

    def __init__(self, app: Callable[..., Awaitable[None]], *, max_bytes: int, max_depth: int) -> None:
        self.app = app
        self.max_bytes = max_bytes
        self.max_depth = max_depth

    async def __call__(
        self, scope: dict[str, Any], receive: Callable[..., Any], send: Callable[..., Any]
    ) -> None:
        if scope["type"] != "http" or scope["method"] in ("GET", "HEAD", "OPTIONS"):
            await self.app(scope, receive, send)
            return
        headers = {k.lower(): v for k, v in scope.get("headers", [])}
        declared = headers.get(b"content-length")
        if declared is not None:
            try:
                size = int(declared)
            except ValueError:
                await _error(400, "bad_request", "invalid Content-Length")(scope, receive, send)
                return
            if size > self.max_bytes:
                await self._too_large(scope, receive, send)
                return
        chunks: list[bytes] = []
        total = 0
        more = True
        while more:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            chunk = message.get("body", b"")
            total += len(chunk)
            if total > self.max_bytes:
                await self._too_large(scope, receive, send)
                return
            chunks.append(chunk)
            more = message.get("more_body", False)
        body = b"".join(chunks)
        path = scope.get("path", "")
        ctype = headers.get(b"content-type", b"").decode("latin-1").split(";")[0].strip().lower()
        # JSON rules hold for the API; the dashboard's HTML forms and image uploads get the size cap only.
        if body and path.startswith("/api/") and not ctype.startswith(_BINARY_MEDIA_PREFIXES):
            if not (
                ctype == "application/json" or (ctype.startswith("application/") and ctype.endswith("+json"))
            ):
                response = _error(
                    415, "unsupported_media_type", f"body must be application/json, got {ctype or 'none'!r}"
                )
                await response(scope, receive, send)
                return
            try:
                check_json_body(body, max_depth=self.max_depth)
            except _BadJson as exc:
                await _error(exc.status, exc.code, exc.message)(scope, receive, send)
                return
        replayed = False

        async def replay() -> dict[str, Any]:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)

    async def _too_large(
        self, scope: dict[str, Any], receive: Callable[..., Any], send: Callable[..., Any]
    ) -> None:
        response = _error(413, "body_too_large", f"request body above the {self.max_bytes}-byte cap")
        await response(scope, receive, send)


# ----------------------------------------------------------------------------- handlers


def _validation_detail(exc: RequestValidationError) -> tuple[str, str, list[dict[str, Any]]]:
    items: list[dict[str, Any]] = []
    for err in exc.errors():
        loc = [str(p) for p in err.get("loc", ())]
        items.append({"loc": loc, "msg": str(err.get("msg", ""))[:500], "type": str(err.get("type", ""))})
    types = {i["type"] for i in items}
    code = types.pop() if len(types) == 1 else "validation_error"
    first: dict[str, Any] = items[0] if items else {"loc": [], "msg": "invalid request"}
    message = f"{'.'.join(first['loc'])}: {first['msg']}" if first["loc"] else first["msg"]
    if len(items) > 1:
        message += f" (and {len(items) - 1} more)"
    return code, message, items


def _install_handlers(app: FastAPI) -> None:
    @app.exception_handler(FabloopError)
    async def _fabloop(_: Request, exc: FabloopError) -> JSONResponse:
        headers = {"WWW-Authenticate": "Bearer"} if exc.status == 401 else None
        retry_after = getattr(exc, "retry_after_s", None)
        if retry_after is not None:
            headers = {"Retry-After": str(retry_after)}
        return _error(exc.status, exc.code, exc.message, exc.detail, headers)

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError) -> JSONResponse:
        code, message, items = _validation_detail(exc)
        return _error(422, code, message, items)

    @app.exception_handler(StarletteHTTPException)
    async def _http(_: Request, exc: StarletteHTTPException) -> JSONResponse:
        code = _STATUS_CODES.get(exc.status_code, "http_error")
        message = exc.detail if isinstance(exc.detail, str) else code
        return _error(exc.status_code, code, message, headers=getattr(exc, "headers", None))

    @app.exception_handler(OperationalError)
    async def _db_down(_: Request, exc: OperationalError) -> JSONResponse:
        log.error("database unavailable: %s", type(exc.orig).__name__)
        return _error(
            503,
            "database_unavailable",
            "the database is unavailable; retry later",
            headers={"Retry-After": "1"},
        )

    @app.exception_handler(DBAPIError)
    async def _db_error(_: Request, exc: DBAPIError) -> JSONResponse:
        log.exception("database error")
        return _error(500, "database_error", "database error")

    # Any other exception: CatchAll (a 500 that keeps the connection).


# ----------------------------------------------------------------------------- factory


def create_app(
    settings: Settings | None = None,
    *,
    clock: Clock | None = None,
    rate_clock: Callable[[], float] | None = None,
    warm_start: bool = False,
) -> FastAPI:
    """Build the fabloop server app.

    Args:
        settings: Configuration (default: read from ``FABLOOP_*`` environment variables).
        clock: Time source (default: the system clock; tests pass a ``FakeClock``).
        rate_clock: Monotonic seconds of the per-token rate limit (default :func:`time.monotonic`;
            tests pass their own, since lease tests freeze ``clock``).
        warm_start: Prepare the process for serving at start-up (``fabloop serve`` does; see
            :func:`create_served_app`): open the database pool's connections
            (:meth:`~service.db.Database.warm`) so the first requests do not each pay for a new
            PostgreSQL session, then collect once and move every object then alive out of the garbage
            collector's reach (:func:`gc.freeze`), so that a full collection scans only what the server
            allocated since, not the ~150 000 objects of its imports. Without the freeze, each full
            collection of a serving process paused every request for 50-200 ms
            (docs/results/benchmarks/README.md, "100 workers").
    """
    settings = settings or get_settings()
    log_redaction.install()
    ctx = ServiceContext(db=Database(settings), clock=clock or SystemClock(), settings=settings)
    reaper = Reaper(ctx, interval_s=settings.reaper_interval_s)
    planner = Planner(ctx, interval_s=settings.planner_interval_s)

    @asynccontextmanager
    async def lifespan(_: FastAPI) -> AsyncIterator[None]:
        if warm_start:
            ctx.db.warm()
            gc.collect()
            gc.freeze()
        if settings.reaper_enabled:
            reaper.start()
        if settings.planner_enabled:
            planner.start()
        try:
            yield
        finally:
            reaper.stop()
            planner.stop()
            ctx.db.dispose()

    app = FastAPI(
        title="fabloop",
        version=code_version(),
        description=(
            "HPC-BBO fabrication-cycle orchestration: campaigns, wafer orders, robots and controller trials, "
            "and the worker protocol (claim, heartbeat, trials, complete) with leases and fencing epochs. "
            "Every route but /health needs `Authorization: Bearer fbl_...`; every 4xx body is an ErrorBody."
        ),
        lifespan=lifespan,
        docs_url=None,  # self-hosted under the CSP: service/dashboard/apidocs.py
        redoc_url=None,
    )
    app.state.ctx = ctx
    app.state.reaper = reaper
    app.state.planner = planner
    app.state.rate_limiter = TokenBuckets(
        settings.rate_limit_per_s, settings.rate_limit_burst, clock=rate_clock or time.monotonic
    )
    _install_handlers(app)
    for module in (health, campaigns, wafers, robots, claims, tokens):
        app.include_router(module.router)
    app.include_router(dashboard_router)  # /dashboard pages + /api/v1 gait and cross-evaluation routes
    app.include_router(apidocs_router)  # /docs
    app.add_middleware(BodyGuard, max_bytes=settings.body_max_bytes, max_depth=settings.json_max_depth)
    # Outside the body guard: a flood's refusals are answered before its bodies are read and parsed.
    app.add_middleware(
        RateGuard,
        ctx=ctx,
        buckets=app.state.rate_limiter,
        hold_s=settings.rate_limit_hold_s,
        in_flight=settings.rate_limit_in_flight,
    )
    app.add_middleware(CatchAll)  # outermost of ours: also catches what BodyGuard raises
    return app


def create_served_app() -> FastAPI:
    """The app ``fabloop serve`` runs (also uvicorn's factory for ``--processes`` > 1): settings from the
    environment, the pool opened and the garbage collector frozen at start-up
    (``create_app(warm_start=True)``)."""
    return create_app(Settings(), warm_start=True)
