"""Routes of API tokens (admin only): create, list, revoke."""

from __future__ import annotations

from datetime import timedelta

from fastapi import APIRouter, status
from sqlalchemy.orm import Session

from service import auth, repository, views
from service.api.deps import AdminRole, CtxDep, TokenId, errors
from service.schemas import TokenCreate, TokenPublic

router = APIRouter(prefix="/api/v1/tokens", tags=["tokens"])


@router.post("", status_code=status.HTTP_201_CREATED, response_model=TokenPublic, responses=errors(403))
def create_token(body: TokenCreate, ctx: CtxDep, _: AdminRole) -> TokenPublic:
    """Create a token; its secret is in ``token`` of this answer only.

    With ``expires_in_days`` the token is refused (401 ``token_expired``) from ``expires_at`` on.
    """

    def write(session: Session) -> TokenPublic:
        now = ctx.clock.now()
        expires_at = None if body.expires_in_days is None else now + timedelta(days=body.expires_in_days)
        row, secret = auth.create_token(
            session, role=body.role, name=body.name, now=now, expires_at=expires_at
        )
        return views.token_public(row, secret)

    return ctx.db.write(write)


@router.get("", response_model=list[TokenPublic], responses=errors(403))
def list_tokens(ctx: CtxDep, _: AdminRole) -> list[TokenPublic]:
    """Every token's metadata (never the secret)."""
    return ctx.db.read(lambda s: [views.token_public(t) for t in repository.list_tokens(s)])


@router.post("/{token_id}/revoke", response_model=TokenPublic, responses=errors(403, 404))
def revoke_token(token_id: TokenId, ctx: CtxDep, _: AdminRole) -> TokenPublic:
    """Revoke a token (effective on the next request); revoking twice keeps the first time."""

    def write(session: Session) -> TokenPublic:
        row = repository.get_token(session, token_id)
        if row.revoked_at is None:
            row.revoked_at = ctx.clock.now()
        return views.token_public(row)

    revoked = ctx.db.write(write)
    auth.forget_token(ctx.cache, token_id)
    return revoked
