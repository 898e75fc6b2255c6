"""``fabloop db upgrade`` and ``fabloop db check``: schema migrations that keep a lab's data.

``upgrade`` says which revisions it will apply, backs a populated database up first, and runs the
migrations in one transaction (migrations/env.py), so a failure leaves the database as it was:

- SQLite: ``VACUUM INTO`` a file beside the database, ``<stem>.<UTC timestamp>.<revision>.backup<suffix>``
  (a consistent copy even while a server runs).
- PostgreSQL: fabloop does not dump a server itself; it prints the ``pg_dump`` to run, and refuses to go
  on without ``--yes`` when the server is not on this machine.
"""

from __future__ import annotations

import json
from datetime import UTC, datetime
from pathlib import Path
from typing import Annotated, Any
from urllib.parse import urlsplit

import typer

DbOption = Annotated[
    str | None,
    typer.Option("--db", help="Database URL (default FABLOOP_DATABASE_URL or sqlite:///fabloop.db)."),
]
#: Hosts taken to be this machine (a Unix socket directory counts as local too).
LOCAL_HOSTS = frozenset({"", "localhost", "127.0.0.1", "::1"})


def _url(db: str | None) -> str:
    from service.config import Settings

    return db or Settings().url


def _fail(message: str, code: int = 1) -> None:
    typer.echo(message, err=True)
    raise typer.Exit(code)


def sqlite_path(url: str) -> Path | None:
    """The file of a SQLite URL (``None`` for another database or an in-memory one)."""
    if not url.startswith("sqlite"):
        return None
    rest = url.split("://", 1)[1] if "://" in url else ""
    path = rest[1:].split("?", 1)[0] if rest.startswith("/") else ""
    return Path(path) if path and path != ":memory:" else None


def pending_revisions(url: str, target: str) -> tuple[str | None, list[tuple[str, str]]]:
    """The database's revision and the ``(revision, title)`` an upgrade to ``target`` applies, in order."""
    from alembic.script import ScriptDirectory
    from alembic.util.exc import CommandError

    from service import migrate

    current = migrate.current(url)
    script = ScriptDirectory.from_config(migrate.alembic_config(url))
    try:
        known = current is None or script.get_revision(current) is not None
    except CommandError:
        known = False
    if not known:
        raise LookupError(current)
    steps = list(script.iterate_revisions(target, current or "base"))
    return current, [(r.revision, (r.doc or "").strip().splitlines()[0]) for r in reversed(steps)]


def backup_sqlite(path: Path, revision: str, now: datetime) -> Path:
    """``VACUUM INTO`` a consistent copy beside ``path``; returns the copy's path."""
    import sqlite3

    stamp = now.astimezone(UTC).strftime("%Y%m%dT%H%M%SZ")
    target = path.with_name(f"{path.stem}.{stamp}.{revision}.backup{path.suffix or '.db'}")
    if target.exists():
        raise FileExistsError(f"{target} exists already")
    conn = sqlite3.connect(path)
    try:
        conn.execute("VACUUM INTO ?", (str(target),))
    finally:
        conn.close()
    return target


def backup_sqlite_before_upgrade(url: str, say: Any, revision: str = "head") -> Path | None:
    """``fabloop serve``'s migration: back a populated SQLite database up first when revisions are
    pending (PostgreSQL: the operator's ``pg_dump``, runbook section 9). Returns the backup's path."""
    path = sqlite_path(url)
    if path is None or not path.exists():
        return None
    try:
        current, steps = pending_revisions(url, revision)
    except LookupError:
        return None  # a revision these migrations do not know: the upgrade itself refuses it
    if current is None or not steps:
        return None
    backup = backup_sqlite(path, current, datetime.now(UTC))
    say(f"applying {', '.join(rev for rev, _ in steps)}; backup written: {backup}")
    return backup


def pg_is_local(url: str) -> bool:
    """Whether a PostgreSQL URL names a server on this machine (loopback, or a Unix socket)."""
    parts = urlsplit(url)
    if (parts.hostname or "") not in LOCAL_HOSTS:
        return False
    hosts = [v for k, v in _query(parts.query) if k == "host"]
    return all(h.startswith("/") or h in LOCAL_HOSTS for h in hosts)


def _query(query: str) -> list[tuple[str, str]]:
    from urllib.parse import parse_qsl

    return parse_qsl(query)


def pg_dump_command(url: str, revision: str, now: datetime) -> str:
    """The ``pg_dump`` to run before upgrading (the password left out: give it through PGPASSWORD)."""
    parts = urlsplit(url.replace("postgresql+psycopg://", "postgresql://", 1))
    netloc = parts.hostname or ""
    if parts.username:
        netloc = f"{parts.username}@{netloc}"
    if parts.port:
        netloc = f"{netloc}:{parts.port}"
    libpq = parts._replace(netloc=netloc).geturl()
    stamp = now.astimezone(UTC).strftime("%Y%m%dT%H%M%SZ")
    return f"pg_dump --format=custom --file=fabloop.{stamp}.{revision}.dump '{libpq}'"


def register(app: typer.Typer) -> None:
    """Add ``db upgrade`` and ``db check`` to the top-level ``fabloop`` app."""
    db_app = typer.Typer(help="Database migrations.", no_args_is_help=True)
    app.add_typer(db_app, name="db")

    @db_app.command("upgrade")
    def db_upgrade(
        db: DbOption = None,
        revision: Annotated[str, typer.Option(help="Revision to upgrade to.")] = "head",
        yes: Annotated[
            bool,
            typer.Option("--yes", help="PostgreSQL on another machine: go on (you ran pg_dump first)."),
        ] = False,
        as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
    ) -> None:
        """Back up, then apply migrations up to REVISION in one transaction (PostgreSQL: under an
        advisory lock). A failed migration leaves the database as it was."""
        from service import migrate

        url = _url(db)
        try:
            current, steps = pending_revisions(url, revision)
        except LookupError as exc:
            _fail(
                f"the database is at revision {exc.args[0]}, which these migrations do not know "
                "(is it from a newer fabloop?); nothing was changed"
            )
            return
        say = (lambda _m: None) if as_json else typer.echo
        result: dict[str, Any] = {"from": current, "applied": [], "backup": None, "revision": current}
        if not steps:
            say(f"database at revision {current}: nothing to apply")
            if as_json:
                typer.echo(json.dumps(result))
            return
        say(f"database at revision {current or '(empty)'}; will apply, in order:")
        for rev, title in steps:
            say(f"  {rev}  {title}")
        now = datetime.now(UTC)
        if current is not None:  # a populated database: keep a way back
            path = sqlite_path(url)
            if url.startswith("sqlite"):
                if path is None or not path.exists():
                    _fail(f"no SQLite file at {url}; nothing was changed")
                    return
                try:
                    backup = backup_sqlite(path, current, now)
                except (OSError, FileExistsError) as exc:
                    _fail(f"backup failed ({exc}); nothing was changed")
                    return
                except Exception as exc:  # sqlite3.Error: disk full, database locked...
                    _fail(f"backup failed ({type(exc).__name__}: {exc}); nothing was changed")
                    return
                result["backup"] = str(backup)
                say(f"backup written: {backup} (restore: stop the server, copy it over {path})")
            elif url.startswith("postgresql"):
                dump = pg_dump_command(url, current, now)
                local = pg_is_local(url)
                message = f"PostgreSQL: fabloop does not dump the server itself; back it up first:\n  {dump}"
                if not local and not yes:
                    _fail(
                        f"{message}\nrefusing to upgrade a PostgreSQL server on another machine without "
                        "--yes; run the pg_dump above, then again with --yes. Nothing was changed.",
                        2,
                    )
                    return
                typer.echo(message, err=True)
        try:
            migrate.upgrade(url, revision)
        except Exception as exc:
            after = _current_or_none(url)
            state = (
                f"the database is unchanged, still at revision {after or '(empty)'} "
                "(the upgrade ran in one transaction and was rolled back)"
                if after == current
                else f"the database is at revision {after}, not {current}: restore it from the backup"
            )
            reason = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
            _fail(f"migration failed: {type(exc).__name__}: {reason}\n{state}")
            return
        result["revision"] = migrate.current(url)
        result["applied"] = [rev for rev, _ in steps]
        if as_json:
            typer.echo(json.dumps(result))
        else:
            typer.echo(f"database at revision {result['revision']}")

    @db_app.command("check")
    def db_check(db: DbOption = None) -> None:
        """Fail if the models and the migrations differ (alembic check)."""
        from alembic.util.exc import AutogenerateDiffsDetected

        from service import migrate

        try:
            migrate.check(_url(db))
        except AutogenerateDiffsDetected as exc:
            _fail(f"drift between models and migrations:\n{exc}")
        typer.echo("no drift")


def _current_or_none(url: str) -> str | None:
    from service import migrate

    try:
        return migrate.current(url)
    except Exception:
        return "(unknown: the database does not answer)"
