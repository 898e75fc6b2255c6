"""What the database layer keeps private: a new SQLite file is readable by its owner only (it holds token
hashes and the dashboard's CSRF tokens), -wal and -shm following its mode; and database errors, which the
server logs, carry the SQL but not its bound values."""

from __future__ import annotations

import os
import stat
from pathlib import Path

from sqlalchemy import text

from service.config import Settings
from service.db import create_private_sqlite_file, make_engines
from service.migrate import upgrade


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_a_migrated_database_and_its_wal_files_are_private(tmp_path: Path) -> None:
    old = os.umask(0o022)  # the usual umask: files 0644 unless created otherwise
    try:
        db = tmp_path / "lab.db"
        url = f"sqlite:///{db}"
        upgrade(url)
        assert _mode(db) == 0o600
        write, read = make_engines(Settings(database_url=url))
        with write.begin() as conn:
            conn.execute(text("CREATE TABLE probe (x INTEGER)"))
            conn.execute(text("INSERT INTO probe VALUES (1)"))
        with read.connect() as conn:
            assert conn.execute(text("SELECT x FROM probe")).scalar() == 1
        for extra in (tmp_path / "lab.db-wal", tmp_path / "lab.db-shm"):
            assert extra.exists() and _mode(extra) == 0o600
        write.dispose(), read.dispose()
        # an engine on a new file (serve without migrating first) creates it private as well
        other = tmp_path / "other.db"
        engine, _ = make_engines(Settings(database_url=f"sqlite:///{other}"))
        with engine.begin() as conn:
            conn.execute(text("SELECT 1"))
        engine.dispose()
        assert _mode(other) == 0o600
    finally:
        os.umask(old)


def test_an_existing_file_and_other_urls_are_left_alone(tmp_path: Path) -> None:
    shared = tmp_path / "shared.db"
    shared.touch()
    shared.chmod(0o640)  # a lab that chose to share its file with a group keeps that choice
    create_private_sqlite_file(f"sqlite:///{shared}")
    assert _mode(shared) == 0o640
    create_private_sqlite_file("postgresql+psycopg://postgres@127.0.0.1:5432/nowhere")
    create_private_sqlite_file("sqlite://")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["shared.db"]


def test_database_errors_do_not_carry_the_bound_values(db_url: str) -> None:
    """A failing statement's message (which the server logs) names the SQL but not its parameters."""
    import pytest
    from sqlalchemy.exc import DBAPIError

    write, read = make_engines(Settings(database_url=db_url))
    secret = "fbl_do-not-log-me"
    try:
        with pytest.raises(DBAPIError) as info, write.begin() as conn:
            conn.execute(text("INSERT INTO no_such_table (token) VALUES (:t)"), {"t": secret})
        assert "no_such_table" in str(info.value) and secret not in str(info.value)
    finally:
        write.dispose()
        read.dispose()
