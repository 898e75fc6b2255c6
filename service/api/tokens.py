"""Routes of API tokens (admin only): create, list, revoke."""

from __future__ import annotations

from fastapi import APIRouter, status

from service import tokens
from service.api.deps import AdminRole, CtxDep, TokenId, errors
from service.schemas import TokenCreate, TokenPublic

router = APIRouter(prefix="/api/v1/tokens", tags=["tokens"])


@router.post("", status_code=status.HTTP_201_CREATED, response_model=TokenPublic, responses=errors(403))
def create_token(body: TokenCreate, ctx: CtxDep, _: AdminRole) -> TokenPublic:
    """Create a token; its secret is in ``token`` of this answer only.

    With ``expires_in_days`` the token is refused (401 ``token_expired``) from ``expires_at`` on.
    """
    return tokens.create_token(ctx, body)


@router.get("", response_model=list[TokenPublic], responses=errors(403))
def list_tokens(ctx: CtxDep, _: AdminRole) -> list[TokenPublic]:
    """Every token's metadata (never the secret)."""
    return ctx.db.read(tokens.list_tokens)


@router.post("/{token_id}/revoke", response_model=TokenPublic, responses=errors(403, 404))
def revoke_token(token_id: TokenId, ctx: CtxDep, _: AdminRole) -> TokenPublic:
    """Revoke a token (effective on the next request); revoking twice keeps the first time."""
    return tokens.revoke_token(ctx, token_id)
