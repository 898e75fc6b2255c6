"""Use case of ``GET /health``: this process answers, and does its database?"""

from __future__ import annotations

from service import repository
from service.config import code_version
from service.context import ServiceContext
from service.schemas import HealthPublic


def health(ctx: ServiceContext) -> HealthPublic:
    """``ok`` when the database answers a trivial query; ``degraded`` (``database=False``) otherwise.

    Never raises: a database that cannot be reached, or any other failure of the query, is the
    ``degraded`` answer.
    """
    try:
        ctx.db.read(repository.ping)
        ok = True
    except Exception:
        ok = False
    return HealthPublic(status="ok" if ok else "degraded", database=ok, version=code_version())
