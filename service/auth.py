"""Bearer-token authentication: tokens are ``fbl_`` + 32 random url-safe bytes, stored as sha256 only.

The plaintext exists once, in the answer that creates it. A request presents it in the
``Authorization: Bearer`` header (nowhere else); the server hashes it, looks the hash up and compares
with :func:`hmac.compare_digest`. A token may carry an expiry (``expires_at``): from that instant on it
is refused with ``token_expired``, by the database lookup and by the per-process cache alike.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
import time
from collections.abc import Callable, MutableMapping
from dataclasses import dataclass
from datetime import datetime
from typing import Any

from sqlalchemy.orm import Session

from service import repository
from service.errors import Forbidden, Unauthenticated
from service.models import ApiToken
from service.schemas import Role

#: Prefix of every token (makes leaked tokens greppable, S2).
TOKEN_PREFIX = "fbl_"
_TOKEN_MAX = 200
#: How long a resolved token stays cached in a process; revocation reaches other replicas within this.
TOKEN_CACHE_TTL_S = 1.0

#: How the event log names the server itself (planning, reaping, auto-fabrication).
SYSTEM_ACTOR = "system"


@dataclass(frozen=True)
class Principal:
    """Who is calling: the token's id, name and role, and when the token expires (``None``: never)."""

    token_id: int
    name: str
    role: Role
    expires_at: datetime | None = None
    #: An admin's stated reason for acting on a worker's claim (header ``X-Fabloop-Override``); without
    #: it an admin is refused there like any other token (docs/reliability.md §1).
    override: str | None = None

    def expired(self, now: datetime) -> bool:
        """Whether the token is expired at ``now`` (an expiry is exclusive: at ``expires_at`` it is over)."""
        return is_expired(self.expires_at, now)

    @property
    def actor(self) -> str:
        """How the event log names this caller, e.g. ``staff:alice``."""
        return f"{self.role.value}:{self.name}"


def hash_token(token: str) -> str:
    """Hex sha256 of a token's text."""
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


def new_token() -> str:
    """A fresh random token (``fbl_`` + 43 url-safe characters, 256 bits)."""
    return TOKEN_PREFIX + secrets.token_urlsafe(32)


def is_expired(expires_at: datetime | None, now: datetime) -> bool:
    """Whether a token with this expiry is expired at ``now`` (``None`` never expires)."""
    return expires_at is not None and expires_at <= now


def create_token(
    session: Session, *, role: Role, name: str, now: datetime, expires_at: datetime | None = None
) -> tuple[ApiToken, str]:
    """Store a new token's hash and return the row and the plaintext (shown once).

    Args:
        expires_at: When the token stops working (aware UTC); ``None``: never.
    """
    token = new_token()
    row = ApiToken(
        name=name, role=role.value, token_hash=hash_token(token), created_at=now, expires_at=expires_at
    )
    session.add(row)
    session.flush()
    return row, token


def parse_bearer(header: str | None) -> str:
    """Extract the token from an ``Authorization`` header value.

    Raises:
        Unauthenticated: when the header is missing or not ``Bearer <fbl_...>``.
    """
    if not header:
        raise Unauthenticated("missing bearer token (send 'Authorization: Bearer fbl_...')")
    scheme, _, token = header.partition(" ")
    token = token.strip()
    if scheme.lower() != "bearer" or not token.startswith(TOKEN_PREFIX) or len(token) > _TOKEN_MAX:
        raise Unauthenticated(
            "malformed Authorization header (expected 'Bearer fbl_...')", code="invalid_token"
        )
    return token


def authenticate(session: Session, header: str | None, *, now: datetime) -> Principal:
    """Resolve an ``Authorization`` header to a :class:`Principal`.

    Args:
        now: The current time (the service's clock), against which the token's expiry is checked.

    Raises:
        Unauthenticated: for a missing, malformed, unknown, revoked or expired token.
    """
    token = parse_bearer(header)
    digest = hash_token(token)
    row = repository.find_token_by_hash(session, digest)
    if row is None or not hmac.compare_digest(row.token_hash, digest):
        raise Unauthenticated("unknown token", code="invalid_token")
    if row.revoked_at is not None:
        raise Unauthenticated("token revoked", code="token_revoked")
    if is_expired(row.expires_at, now):
        raise Unauthenticated("token expired", code="token_expired")
    return Principal(token_id=row.id, name=row.name, role=Role(row.role), expires_at=row.expires_at)


def authenticate_cached(
    cache: MutableMapping[Any, Any],
    header: str | None,
    resolve: Callable[[str | None], Principal],
    *,
    now: datetime,
    ttl_s: float = TOKEN_CACHE_TTL_S,
) -> Principal:
    """:func:`authenticate` with a short per-process cache of successful lookups.

    Args:
        cache: Process-local mapping (``ServiceContext.cache``).
        header: The ``Authorization`` header value.
        resolve: Looks the header up in the database (``authenticate`` in a read transaction, at ``now``).
        now: The current time (the service's clock); a hit whose token has expired by then is not
            served but looked up again (and refused with ``token_expired``).
        ttl_s: How long a hit is trusted; :func:`forget_token` drops it at once in this process.

    Raises:
        Unauthenticated: as :func:`authenticate` (failures are never cached).
    """
    key = ("token", hash_token(parse_bearer(header)))
    hit = cache.get(key)
    tick = time.monotonic()
    if hit is not None and hit[1] > tick:
        if not hit[0].expired(now):
            return hit[0]
        cache.pop(key, None)
    principal = resolve(header)
    cache[key] = (principal, tick + ttl_s)
    return principal


def peek_cached(cache: MutableMapping[Any, Any], header: str | None, *, now: datetime) -> Principal | None:
    """The principal :func:`authenticate_cached` would serve from the cache for this header, if any
    (``None``: not cached, stale, expired or malformed; never a database lookup)."""
    try:
        key = ("token", hash_token(parse_bearer(header)))
    except Unauthenticated:
        return None
    hit = cache.get(key)
    if hit is None or hit[1] <= time.monotonic() or hit[0].expired(now):
        return None
    principal: Principal = hit[0]
    return principal


def forget_token(cache: MutableMapping[Any, Any], token_id: int) -> None:
    """Drop a token from the process cache (after revocation)."""
    for key, value in list(cache.items()):
        if isinstance(key, tuple) and key[:1] == ("token",) and value[0].token_id == token_id:
            cache.pop(key, None)


def require(principal: Principal, *roles: Role) -> Principal:
    """Check the caller's role.

    Raises:
        Forbidden: when the caller's role is not among ``roles``.
    """
    if principal.role not in roles:
        allowed = ", ".join(r.value for r in roles)
        raise Forbidden(f"role {principal.role.value} may not do this (needs: {allowed})")
    return principal
