"""``GET /health``: liveness and database readiness (no token needed)."""

from __future__ import annotations

from fastapi import APIRouter, Response

from service import health as use_case
from service.api.deps import CtxDep
from service.schemas import HealthPublic

router = APIRouter(tags=["health"])


@router.get("/health", response_model=HealthPublic, responses={503: {"model": HealthPublic}})
def health(ctx: CtxDep, response: Response) -> HealthPublic:
    """``ok`` when the database answers; ``degraded`` with 503 otherwise."""
    answer = use_case.health(ctx)
    if not answer.database:
        response.status_code = 503
    return answer
