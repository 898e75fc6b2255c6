"""Service test fixtures: one suite, two databases (SQLite and PostgreSQL).

``db_url`` gives each test a freshly migrated database cloned from a per-run template (a file copy on
SQLite, ``CREATE DATABASE ... TEMPLATE`` on PostgreSQL). ``api`` builds the app on it with a fake
clock and no reaper thread, and yields an :class:`Api` holding the TestClient and one token per role.
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from pathlib import Path

import pg
import pytest
from fastapi.testclient import TestClient
from service_helpers import Api, add_tokens, make_settings

from service.clock import FakeClock
from service.main import create_app
from service.migrate import upgrade

BACKENDS = ["sqlite", "postgresql"]


@pytest.fixture(scope="session")
def sqlite_template(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A migrated SQLite file, copied for each test."""
    path = tmp_path_factory.mktemp("sqlite-template") / "template.db"
    upgrade(f"sqlite:///{path}")
    return path


@pytest.fixture(scope="session")
def pg_template() -> Iterator[str]:
    """A migrated PostgreSQL database used as the template of each test's database."""
    pg.require_pg()
    name = pg.unique_name("fabloop_tmpl")
    url = pg.create_database(name)
    try:
        upgrade(url)
        yield name
    finally:
        pg.drop_database(name)


@pytest.fixture(params=BACKENDS)
def backend(request: pytest.FixtureRequest) -> str:
    """The database backend of this test run (``sqlite`` or ``postgresql``)."""
    return request.param


@pytest.fixture
def db_url(backend: str, request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    """A freshly migrated database URL on ``backend``."""
    if backend == "sqlite":
        template = request.getfixturevalue("sqlite_template")
        path = tmp_path / "fabloop.db"
        shutil.copy(template, path)
        yield f"sqlite:///{path}"
        return
    template = request.getfixturevalue("pg_template")
    name = pg.unique_name()
    url = pg.create_database(name, template=template)
    try:
        yield url
    finally:
        pg.drop_database(name)


@pytest.fixture
def api(db_url: str) -> Iterator[Api]:
    """The app on a fresh database, a fake clock, no reaper thread, and tokens by role."""
    clock = FakeClock()
    app = create_app(make_settings(db_url), clock=clock)
    with TestClient(app) as client:
        yield Api(client=client, app=app, clock=clock, tokens=add_tokens(app))
