"""Use cases of API tokens (admin only): create, list, revoke."""

from __future__ import annotations

from datetime import timedelta

from sqlalchemy.orm import Session

from service import auth, repository, views
from service.context import ServiceContext
from service.models import ApiToken
from service.schemas import TokenCreate, TokenPublic


def create_token(ctx: ServiceContext, body: TokenCreate) -> TokenPublic:
    """Create a token; its secret is in ``token`` of this answer only."""

    def write(session: Session) -> TokenPublic:
        now = ctx.clock.now()
        expires_at = None if body.expires_in_days is None else now + timedelta(days=body.expires_in_days)
        row, secret = auth.create_token(
            session, role=body.role, name=body.name, now=now, expires_at=expires_at
        )
        return views.token_public(row, secret)

    return ctx.db.write(write)


def list_tokens(session: Session) -> list[TokenPublic]:
    """Every token's metadata (never the secret), oldest first."""
    return [views.token_public(t) for t in repository.list_tokens(session)]


def revoke_token(ctx: ServiceContext, token_id: int) -> TokenPublic:
    """Revoke a token; this process forgets it at once, other replicas within ``TOKEN_CACHE_TTL_S``.

    Revoking twice keeps the first time.

    Raises:
        TokenNotFound: if there is no such token.
    """

    def write(session: Session) -> TokenPublic:
        row = repository.get(session, ApiToken, token_id)
        if row.revoked_at is None:
            row.revoked_at = ctx.clock.now()
        return views.token_public(row)

    revoked = ctx.db.write(write)
    auth.forget_token(ctx.cache, token_id)
    return revoked
