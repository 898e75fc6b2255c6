"""FastAPI dependencies: the runtime, the calling principal by role, path ids and pagination.

Routes never open sessions: they hand a use case the :class:`~service.context.ServiceContext`, whose
``db.write``/``db.read`` own each transaction (commit before the response is sent, retried on
PostgreSQL serialization failures and deadlocks).
"""

from __future__ import annotations

import dataclasses
from typing import Annotated, Any

from fastapi import Depends, Path, Query, Request, Security
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from starlette.concurrency import run_in_threadpool

from service import auth, ratelimit
from service.auth import Principal
from service.context import ServiceContext
from service.schemas import PAGE_MAX, ROW_ID_MAX, ErrorBody, Role

_bearer = HTTPBearer(auto_error=False, description="API token: `Authorization: Bearer fbl_...`")


async def get_ctx(request: Request) -> ServiceContext:
    """The runtime built by ``create_app``."""
    return request.app.state.ctx


CtxDep = Annotated[ServiceContext, Depends(get_ctx)]


async def get_principal(
    request: Request,
    ctx: CtxDep,
    _credentials: Annotated[HTTPAuthorizationCredentials | None, Security(_bearer)] = None,
) -> Principal:
    """Authenticate the ``Authorization: Bearer`` header (401 otherwise; expiry checked at ``ctx.clock``),
    then take one request from the token's bucket (429 ``rate_limited`` when it is empty:
    ``service.ratelimit``; only authenticated tokens get a bucket).

    The dependencies of this module are coroutines, so FastAPI runs them on the event loop rather than
    handing each to a worker thread: a cached token costs no thread hop, and only a cache miss (a
    database lookup) goes to the thread pool (docs/architecture.md, "service": serving a request).
    """
    header = request.headers.get("authorization")
    now = ctx.clock.now()
    principal = auth.peek_cached(ctx.cache, header, now=now)
    if principal is None:
        principal = await run_in_threadpool(
            auth.authenticate_cached,
            ctx.cache,
            header,
            lambda h: ctx.db.read(lambda s: auth.authenticate(s, h, now=now)),
            now=now,
        )
    if request.scope.get(ratelimit.CHECKED) != principal.token_id:  # not yet taken by the RateGuard
        request.app.state.rate_limiter.check(principal.token_id)
    return principal


def _role(*roles: Role) -> Any:
    async def dependency(principal: Annotated[Principal, Depends(get_principal)]) -> Principal:
        return auth.require(principal, *roles)

    return Depends(dependency)


#: Any valid token.
AnyRole = Annotated[Principal, Depends(get_principal)]
#: Lab staff (or admin): campaigns, wafer actions, manual trials.
StaffRole = Annotated[Principal, _role(Role.STAFF, Role.ADMIN)]
#: The header an admin sends, with a reason, to act on a worker's claim.
OVERRIDE_HEADER = "X-Fabloop-Override"


async def _worker_or_admin(
    request: Request, principal: Annotated[Principal, Depends(get_principal)]
) -> Principal:
    principal = auth.require(principal, Role.WORKER, Role.ADMIN)
    reason = " ".join(request.headers.get(OVERRIDE_HEADER, "").split())[:500]
    if principal.role == Role.ADMIN and reason:
        return dataclasses.replace(principal, override=reason)
    return principal


#: Worker daemons, or admin (on a worker's claim only with ``X-Fabloop-Override``, audited in the event
#: log): the claim protocol.
WorkerRole = Annotated[Principal, Depends(_worker_or_admin)]
#: Admin only: tokens.
AdminRole = Annotated[Principal, _role(Role.ADMIN)]

ID_MAX = ROW_ID_MAX
CampaignId = Annotated[int, Path(ge=1, le=ID_MAX, description="Campaign id")]
WaferId = Annotated[int, Path(ge=1, le=ID_MAX, description="Wafer id")]
RobotId = Annotated[int, Path(ge=1, le=ID_MAX, description="Robot id")]
ClaimId = Annotated[int, Path(ge=1, le=ID_MAX, description="Claim id")]
TokenId = Annotated[int, Path(ge=1, le=ID_MAX, description="Token id")]
Limit = Annotated[int, Query(ge=1, le=PAGE_MAX, description=f"Page size (at most {PAGE_MAX})")]
After = Annotated[int, Query(ge=0, le=ID_MAX, description="Cursor: the previous page's next_cursor")]
Start = Annotated[
    int,
    Query(ge=0, le=2**31 - 1, description="First trial index of the page: the previous page's next_cursor"),
]


def errors(*codes: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` entries documenting ErrorBody answers (400, 401, 422 and 429, the token's
    request rate, on every route)."""
    text = {
        400: "Malformed request body (not UTF-8, not JSON, duplicate keys, nested too deep)",
        401: "Missing, malformed, revoked or expired token",
        403: "Role not allowed, or another worker's claim",
        404: "Unknown id",
        409: "Conflicts with the current state (stale epoch, lapsed lease, illegal transition...)",
        413: "Body above the size cap",
        415: "Body is not application/json",
        422: "Invalid input",
        429: "Too many: the token's request rate (rate_limited), its cap on active claims "
        "(claim_cap_reached) or its recent abandoned claims (claim_throttled); retry after Retry-After seconds",
        503: "Database or optimizer unavailable",
    }
    return {c: {"model": ErrorBody, "description": text[c]} for c in (400, 401, 422, 429, *codes)}
