"""Bearer-token authentication: tokens are ``fbl_`` + 32 random url-safe bytes, stored as sha256 only.

The plaintext exists once, in the answer that creates it. A request presents it in the
``Authorization: Bearer`` header (nowhere else); the server hashes it, looks the hash up and compares
with :func:`hmac.compare_digest`.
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


@dataclass(frozen=True)
class Principal:
    """Who is calling: the token's id, name and role."""

    token_id: int
    name: str
    role: Role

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


def create_token(session: Session, *, role: Role, name: str, now: datetime) -> tuple[ApiToken, str]:
    """Store a new token's hash and return the row and the plaintext (shown once)."""
    token = new_token()
    row = ApiToken(name=name, role=role.value, token_hash=hash_token(token), created_at=now)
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


def authenticate(session: Session, header: str | None) -> Principal:
    """Resolve an ``Authorization`` header to a :class:`Principal`.

    Raises:
        Unauthenticated: for a missing, malformed, unknown or revoked token.
    """
    token = parse_bearer(header)
    digest = hash_token(token)
    row = repository.find_token_by_hash(session, digest)
    if row is None or not hmac.compare_digest(row.token_hash, digest):
        raise Unauthenticated("unknown token", code="invalid_token")
    if row.revoked_at is not None:
        raise Unauthenticated("token revoked", code="token_revoked")
    return Principal(token_id=row.id, name=row.name, role=Role(row.role))


def authenticate_cached(
    cache: MutableMapping[Any, Any],
    header: str | None,
    resolve: Callable[[str | None], Principal],
    *,
    ttl_s: float = TOKEN_CACHE_TTL_S,
) -> Principal:
    """:func:`authenticate` with a short per-process cache of successful lookups.

    Args:
        cache: Process-local mapping (``ServiceContext.cache``).
        header: The ``Authorization`` header value.
        resolve: Looks the header up in the database (``authenticate`` in a read transaction).
        ttl_s: How long a hit is trusted; :func:`forget_token` drops it at once in this process.

    Raises:
        Unauthenticated: as :func:`authenticate` (failures are never cached).
    """
    key = ("token", hash_token(parse_bearer(header)))
    hit = cache.get(key)
    now = time.monotonic()
    if hit is not None and hit[1] > now:
        return hit[0]
    principal = resolve(header)
    cache[key] = (principal, now + ttl_s)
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
