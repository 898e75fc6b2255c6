"""Dashboard sign-in: server-side sessions behind an HttpOnly, SameSite=Strict cookie, and CSRF checks.

Signing in presents an API token once (staff or admin; worker tokens are for daemons). The server
stores a new session row holding the sha256 of a random 256-bit cookie secret, the token it was opened
with, a per-session CSRF secret and an expiry. The browser keeps the secret in a cookie JavaScript
cannot read. Each request hashes the cookie and looks the row up together with its token, so revoking
the token ends its sessions at once, and signing out deletes the row (works across replicas, survives
restarts, needs no server key).

State-changing requests (JSON ``POST``) must echo the session's CSRF secret in ``X-CSRF-Token``
(the page carries it in a ``<meta>`` tag) and, when the browser says where they come from
(``Origin``, ``Sec-Fetch-Site``), come from this origin. SameSite=Strict already keeps the cookie off
cross-site requests and the service's JSON-only bodies already rule out HTML form posts, so this is
the third lock on the door.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
from dataclasses import dataclass
from datetime import datetime, timedelta

from fastapi import Request, Response
from sqlalchemy import delete, select
from sqlalchemy.orm import Session

from service import auth
from service.auth import Principal
from service.context import ServiceContext
from service.dashboard.errors import CsrfFailed, ReadOnlySession, SignInRequired
from service.errors import Forbidden
from service.models import ApiToken, DashboardSession
from service.schemas import Role

#: Name of the session cookie.
COOKIE_NAME = "fabloop_session"
#: Header carrying the CSRF secret.
CSRF_HEADER = "x-csrf-token"
#: A session lasts this long after sign-in (absolute; sign in again afterwards).
SESSION_TTL = timedelta(hours=12)
_COOKIE_MAX = 100


@dataclass(frozen=True)
class DashboardUser:
    """The signed-in person behind a request."""

    session_id: int
    principal: Principal
    csrf_token: str
    read_only: bool
    expires_at: datetime

    @property
    def can_act(self) -> bool:
        """Whether staff actions are allowed (a staff/admin token, not a read-only session)."""
        return not self.read_only and self.principal.role in (Role.STAFF, Role.ADMIN)

    def require_staff(self) -> Principal:
        """The principal of a staff action.

        Raises:
            ReadOnlySession: for a read-only session.
            Forbidden: for a token whose role may not act.
        """
        if self.read_only:
            raise ReadOnlySession("this session is read-only; sign in again without 'read-only' to act")
        return auth.require(self.principal, Role.STAFF, Role.ADMIN)


def _hash(secret: str) -> str:
    return hashlib.sha256(secret.encode("utf-8")).hexdigest()


def sign_in(ctx: ServiceContext, token: str, *, read_only: bool) -> tuple[str, DashboardUser]:
    """Open a session for an API token.

    Returns:
        ``(cookie_secret, user)``; the secret goes in the cookie and nowhere else.

    Raises:
        Unauthenticated: for a malformed, unknown, revoked or expired token.
        Forbidden: for a worker token.
    """
    secret = secrets.token_urlsafe(32)
    csrf = secrets.token_urlsafe(32)

    def write(session: Session) -> DashboardUser:
        now = ctx.clock.now()
        principal = auth.authenticate(session, f"Bearer {token.strip()}", now=now)
        if principal.role == Role.WORKER:
            raise Forbidden("worker tokens cannot sign in to the dashboard; use a staff or admin token")
        session.execute(delete(DashboardSession).where(DashboardSession.expires_at <= now))
        expires_at = now + SESSION_TTL
        if principal.expires_at is not None:
            expires_at = min(expires_at, principal.expires_at)  # a session never outlives its token
        row = DashboardSession(
            session_hash=_hash(secret),
            token_id=principal.token_id,
            csrf_token=csrf,
            read_only=read_only,
            created_at=now,
            expires_at=expires_at,
        )
        session.add(row)
        session.flush()
        return DashboardUser(
            session_id=row.id,
            principal=principal,
            csrf_token=csrf,
            read_only=read_only,
            expires_at=row.expires_at,
        )

    return secret, ctx.db.write(write)


def resolve(ctx: ServiceContext, cookie: str | None) -> DashboardUser:
    """The user of a request's session cookie (one indexed query).

    Raises:
        SignInRequired: no cookie, an unknown or expired session, or a revoked or expired token.
    """
    if not cookie or len(cookie) > _COOKIE_MAX:
        raise SignInRequired("please sign in")
    digest = _hash(cookie)

    def read(session: Session) -> DashboardUser:
        stmt = (
            select(DashboardSession, ApiToken)
            .join(ApiToken, ApiToken.id == DashboardSession.token_id)
            .where(DashboardSession.session_hash == digest)
        )
        found = session.execute(stmt).first()
        if found is None or not hmac.compare_digest(found[0].session_hash, digest):
            raise SignInRequired("your session has ended; please sign in again")
        row, token = found
        now = ctx.clock.now()
        if row.expires_at <= now:
            raise SignInRequired("your session expired; please sign in again")
        if token.revoked_at is not None:
            raise SignInRequired("the token of this session was revoked; sign in with another one")
        if auth.is_expired(token.expires_at, now):
            raise SignInRequired("the token of this session expired; sign in with another one")
        principal = Principal(
            token_id=token.id, name=token.name, role=Role(token.role), expires_at=token.expires_at
        )
        return DashboardUser(
            session_id=row.id,
            principal=principal,
            csrf_token=row.csrf_token,
            read_only=row.read_only,
            expires_at=row.expires_at,
        )

    return ctx.db.read(read)


def sign_out(ctx: ServiceContext, user: DashboardUser) -> None:
    """End the session (its cookie stops working on every replica)."""
    ctx.db.write(lambda s: s.execute(delete(DashboardSession).where(DashboardSession.id == user.session_id)))


def set_cookie(response: Response, request: Request, secret: str) -> None:
    """Put the session secret in an HttpOnly, SameSite=Strict cookie (Secure over HTTPS)."""
    response.set_cookie(
        COOKIE_NAME,
        secret,
        max_age=int(SESSION_TTL.total_seconds()),
        path="/",
        httponly=True,
        samesite="strict",
        secure=request.url.scheme == "https",
    )


def clear_cookie(response: Response, request: Request) -> None:
    """Tell the browser to drop the session cookie."""
    response.delete_cookie(
        COOKIE_NAME, path="/", httponly=True, samesite="strict", secure=request.url.scheme == "https"
    )


def check_origin(request: Request) -> None:
    """Refuse a state-changing request the browser reports as coming from another site.

    Raises:
        CsrfFailed: when ``Sec-Fetch-Site`` is cross-site or ``Origin`` names another host.
    """
    site = request.headers.get("sec-fetch-site")
    if site is not None and site not in ("same-origin", "none"):
        raise CsrfFailed(f"cross-site request refused (Sec-Fetch-Site: {site[:40]})")
    origin = request.headers.get("origin")
    if origin is not None and origin != "null":
        host = request.headers.get("host", "")
        if origin.split("://", 1)[-1] != host:
            raise CsrfFailed("request from another origin refused")
    elif origin == "null":
        raise CsrfFailed("request from an opaque origin refused")


def check_csrf(request: Request, user: DashboardUser) -> None:
    """Check a state-changing request's origin and its ``X-CSRF-Token``.

    Raises:
        CsrfFailed: on a missing or wrong token, or a foreign origin.
    """
    check_origin(request)
    sent = request.headers.get(CSRF_HEADER, "")
    if not sent or not hmac.compare_digest(sent.encode("utf-8"), user.csrf_token.encode("utf-8")):
        raise CsrfFailed("missing or wrong CSRF token; reload the page and try again")
