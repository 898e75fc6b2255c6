"""``create_app(warm_start=True)``, the app ``fabloop serve`` runs: at start-up the PostgreSQL pool is
opened and the garbage collector frozen (docs/architecture.md, "service": serving a request); without
it, neither happens (the app the tests build)."""

from __future__ import annotations

import gc
from collections.abc import Iterator

import pytest
from fastapi.testclient import TestClient
from service_helpers import make_settings

from service.main import create_app


@pytest.fixture
def unfrozen() -> Iterator[None]:
    """Give the test process's objects back to the collector afterwards."""
    gc.unfreeze()
    yield
    gc.unfreeze()


def test_warm_start_opens_the_pool_and_freezes_the_collector(
    db_url: str, backend: str, unfrozen: None
) -> None:
    settings = make_settings(db_url)
    app = create_app(settings, warm_start=True)
    pool = app.state.ctx.db.write_engine.pool
    with TestClient(app) as client:
        assert client.get("/health").status_code == 200
        assert gc.get_freeze_count() > 10_000  # the imports' objects, out of the collector's reach
        if backend == "postgresql":
            # every connection opened at start-up, before any request needed one
            assert pool.checkedin() + pool.checkedout() >= settings.pool_size


def test_without_warm_start_nothing_is_opened_or_frozen(db_url: str, backend: str, unfrozen: None) -> None:
    settings = make_settings(db_url)
    app = create_app(settings)
    with TestClient(app):
        assert gc.get_freeze_count() == 0
        if backend == "postgresql":
            pool = app.state.ctx.db.write_engine.pool
            assert pool.checkedin() + pool.checkedout() < settings.pool_size
