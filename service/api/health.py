"""``GET /health``: liveness and database readiness (no token needed)."""

from __future__ import annotations

from fastapi import APIRouter, Response
from sqlalchemy import text

from service.api.deps import CtxDep
from service.config import code_version
from service.schemas import HealthPublic

router = APIRouter(tags=["health"])


@router.get("/health", response_model=HealthPublic, responses={503: {"model": HealthPublic}})
def health(ctx: CtxDep, response: Response) -> HealthPublic:
    """``ok`` when the database answers; ``degraded`` with 503 otherwise."""
    try:
        ctx.db.read(lambda s: s.execute(text("SELECT 1")).scalar_one())
        ok = True
    except Exception:
        ok = False
    if not ok:
        response.status_code = 503
    return HealthPublic(status="ok" if ok else "degraded", database=ok, version=code_version())
