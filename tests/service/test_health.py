"""``GET /health``: ``ok`` while the database answers, ``degraded`` with 503 when it does not."""

from __future__ import annotations

from typing import Any

import pytest
from service_helpers import Api
from sqlalchemy.exc import OperationalError

from service.config import code_version


def test_health_is_ok_while_the_database_answers(api: Api) -> None:
    r = api.client.get("/health")  # no token: a liveness probe
    assert r.status_code == 200
    assert r.json() == {"status": "ok", "database": True, "version": code_version()}


def test_health_is_degraded_with_503_when_the_database_does_not_answer(
    api: Api, monkeypatch: pytest.MonkeyPatch
) -> None:
    def unreachable(fn: Any) -> Any:
        raise OperationalError("SELECT 1", {}, ConnectionRefusedError("connection refused"))

    monkeypatch.setattr(api.ctx.db, "read", unreachable)
    r = api.client.get("/health")
    assert r.status_code == 503
    assert r.json() == {"status": "degraded", "database": False, "version": code_version()}
