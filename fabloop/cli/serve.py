"""``fabloop serve`` and ``fabloop db``: the server side of the CLI.

``serve`` migrates the database (unless ``--no-migrate``) and runs uvicorn (``db`` is
:mod:`fabloop.cli.db`). SQLite admits one server process: ``--processes`` > 1 is refused, and a second
``fabloop serve`` on the same SQLite file is refused through a lock file beside it. Tokens are
:mod:`fabloop.cli.tokens`; the commands that talk to a running server (``campaign``, ``wafer``,
``robot``) share :mod:`fabloop.cli.remote`.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated, Any

import typer

from fabloop._threads import pin_threads
from fabloop.cli import db as db_cli
from fabloop.cli import tokens
from fabloop.cli.remote import fail

DbOption = db_cli.DbOption
#: Longest ``fabloop token create --expires-days`` (where tests/service/test_cli_serve.py reads it).
TOKEN_EXPIRY_DAYS_MAX = tokens.TOKEN_EXPIRY_DAYS_MAX


def _url(db: str | None) -> str:
    from service.config import Settings

    return db or Settings().url


def _sqlite_path(url: str) -> Path | None:
    if not url.startswith("sqlite:///"):
        return None
    return Path(url.removeprefix("sqlite:///").split("?", 1)[0])


def _lock_sqlite(url: str) -> Any:
    """Hold an exclusive lock file beside the SQLite database for the life of this process."""
    import fcntl

    path = _sqlite_path(url)
    if path is None:
        return None
    lock = open(f"{path}.serve.lock", "w")  # held open until the process exits
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        typer.echo(
            f"refusing to start: another fabloop server is using {path} (SQLite admits one server process; "
            "use PostgreSQL for several replicas)",
            err=True,
        )
        raise typer.Exit(1) from None
    return lock


def register(app: typer.Typer) -> None:
    """Add ``serve`` and ``db`` to the top-level ``fabloop`` app."""

    @app.command("serve")
    def serve(
        db: DbOption = None,
        host: Annotated[str, typer.Option(help="Interface to bind.")] = "127.0.0.1",
        port: Annotated[int, typer.Option(help="TCP port.")] = 8000,
        processes: Annotated[int, typer.Option(help="Server processes (PostgreSQL only).")] = 1,
        reaper_interval: Annotated[float | None, typer.Option(help="Reaper period S, seconds.")] = None,
        no_migrate: Annotated[
            bool, typer.Option("--no-migrate", help="Do not run migrations first.")
        ] = False,
        log_level: Annotated[str, typer.Option(help="uvicorn log level.")] = "info",
    ) -> None:
        """Run the fabloop REST server (API under /api/v1, OpenAPI at /openapi.json)."""
        pin_threads(1)
        import uvicorn

        from service import migrate

        url = _url(db)
        os.environ["FABLOOP_DATABASE_URL"] = url
        if reaper_interval is not None:
            os.environ["FABLOOP_REAPER_INTERVAL_S"] = str(reaper_interval)
        if processes < 1:
            fail("--processes must be at least 1", 2)
        lock = None
        if url.startswith("sqlite"):
            if processes > 1:
                fail("refusing --processes > 1 on SQLite: it admits one server process (use PostgreSQL)", 2)
            lock = _lock_sqlite(url)
        if not no_migrate:
            db_cli.backup_sqlite_before_upgrade(url, lambda m: typer.echo(m, err=True))
            migrate.upgrade(url)
        typer.echo(f"fabloop server on http://{host}:{port} (database: {url.split('://', 1)[0]})", err=True)
        try:
            if processes > 1:
                uvicorn.run(
                    "service.main:create_served_app",
                    factory=True,
                    host=host,
                    port=port,
                    workers=processes,
                    log_level=log_level,
                )
            else:
                from service.main import create_served_app

                uvicorn.run(create_served_app(), host=host, port=port, log_level=log_level)
        finally:
            if lock is not None:
                lock.close()

    db_cli.register(app)  # db upgrade, db check
