"""Shared PostgreSQL helper for tests: a fresh database per test run on the local server.

The server is ``127.0.0.1:5432`` (trust auth, user ``postgres``), overridable with ``FABLOOP_TEST_PG``
(an admin URL such as ``postgresql+psycopg://postgres@127.0.0.1:5432/postgres``). When it is
unreachable the tests that need it skip with a message; with ``CI=true`` they fail instead.
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator
from contextlib import contextmanager

import pytest

ADMIN_URL = os.environ.get("FABLOOP_TEST_PG", "postgresql+psycopg://postgres@127.0.0.1:5432/postgres")


def _libpq(url: str) -> str:
    return url.replace("postgresql+psycopg://", "postgresql://", 1)


def _with_db(url: str, name: str) -> str:
    base, _, _ = url.rpartition("/")
    return f"{base}/{name}"


def pg_reachable() -> str | None:
    """``None`` if the server answers, else the reason it does not."""
    import psycopg

    try:
        with psycopg.connect(_libpq(ADMIN_URL), connect_timeout=3) as conn:
            conn.execute("SELECT 1")
        return None
    except Exception as exc:
        return f"{type(exc).__name__}: {str(exc).strip()[:200]}"


def require_pg() -> None:
    """Skip the calling test when PostgreSQL is unreachable (fail instead when ``CI=true``)."""
    reason = pg_reachable()
    if reason is None:
        return
    message = (
        f"PostgreSQL at {ADMIN_URL} is unreachable ({reason}); start it with `pg_ctlcluster ... main start`"
    )
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(message)
    pytest.skip(message)


def _admin(sql: str) -> None:
    import psycopg

    with psycopg.connect(_libpq(ADMIN_URL), autocommit=True, connect_timeout=5) as conn:
        conn.execute(sql)


def create_database(name: str, *, template: str | None = None) -> str:
    """Create database ``name`` (optionally cloned from ``template``) and return its SQLAlchemy URL."""
    suffix = f' TEMPLATE "{template}"' if template else ""
    _admin(f'CREATE DATABASE "{name}"{suffix}')
    return _with_db(ADMIN_URL, name)


def drop_database(name: str) -> None:
    """Drop database ``name``, closing its connections first."""
    _admin(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def unique_name(prefix: str = "fabloop_test") -> str:
    """A database name unique to this process and call."""
    return f"{prefix}_{os.getpid()}_{uuid.uuid4().hex[:8]}"


@contextmanager
def fresh_database(prefix: str = "fabloop_test", *, template: str | None = None) -> Iterator[str]:
    """Create a fresh database for the duration of the block; yield its URL, drop it afterwards."""
    require_pg()
    name = unique_name(prefix)
    url = create_database(name, template=template)
    try:
        yield url
    finally:
        drop_database(name)
