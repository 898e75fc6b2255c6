"""``fabloop token create|list|revoke``: API tokens, straight in the database (``--db``).

All three work on the database, not through a server: the first (admin) token has to be created before
any token exists to call the admin routes with, and list and revoke follow it so one machine with the
database needs no admin token at hand. A revocation is effective on every server within
``service.auth.TOKEN_CACHE_TTL_S`` (a second). docs/runbook.md, section 4.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator
from typing import Annotated, Any

import typer

from fabloop.cli.db import DbOption
from fabloop.cli.remote import JsonOption, fail

app = typer.Typer(help="API tokens (in the database: --db or FABLOOP_DATABASE_URL).", no_args_is_help=True)

#: Longest ``--expires-days`` (service.schemas.TOKEN_EXPIRY_DAYS_MAX; not imported, to keep the CLI light).
TOKEN_EXPIRY_DAYS_MAX = 3650


@contextlib.contextmanager
def _context(db: str | None) -> Iterator[Any]:
    """A ServiceContext on the database; a database that cannot be used is one line, exit 1."""
    from sqlalchemy.exc import SQLAlchemyError

    from service.clock import SystemClock
    from service.config import Settings
    from service.context import ServiceContext
    from service.db import Database

    settings = (
        Settings(reaper_enabled=False) if db is None else Settings(database_url=db, reaper_enabled=False)
    )
    database = Database(settings)
    try:
        yield ServiceContext(db=database, clock=SystemClock(), settings=settings)
    except SQLAlchemyError as exc:
        orig = getattr(exc, "orig", None)
        first = (str(orig if orig is not None else exc).splitlines() or [""])[0]
        fail(
            f"cannot use the database {settings.url.split('://', 1)[0]} ({type(exc).__name__}: {first}); "
            "is it up and migrated (fabloop db upgrade)? (--db or FABLOOP_DATABASE_URL)"
        )
    finally:
        database.dispose()


def _state(t: Any) -> str:
    if t.revoked_at is not None:
        return f"revoked {t.revoked_at.isoformat(timespec='seconds')}"
    if t.expires_at is not None:
        return f"expires {t.expires_at.isoformat(timespec='seconds')}"
    return "active"


@app.command("create")
def create(
    role: Annotated[str, typer.Option(help="admin | staff | worker")],
    name: Annotated[str | None, typer.Option(help="Who holds it (default: the role).")] = None,
    expires_days: Annotated[
        int | None,
        typer.Option(
            "--expires-days",
            min=1,
            max=TOKEN_EXPIRY_DAYS_MAX,
            help="Days until the token stops working (default: it never expires).",
        ),
    ] = None,
    db: DbOption = None,
    as_json: JsonOption = False,
) -> None:
    """Create an API token; it is printed once, alone on the last line (only its hash is stored)."""
    from datetime import timedelta

    from service import auth
    from service.schemas import Role

    try:
        parsed = Role(role)
    except ValueError:
        fail(f"unknown role {role!r}; use admin, staff or worker", 2)
    with _context(db) as ctx:
        now = ctx.clock.now()
        expires_at = None if expires_days is None else now + timedelta(days=expires_days)
        row_id, secret = ctx.db.write(
            lambda s: (lambda r: (r[0].id, r[1]))(
                auth.create_token(s, role=parsed, name=name or role, now=now, expires_at=expires_at)
            )
        )
    expiry = None if expires_at is None else expires_at.isoformat()
    if as_json:
        doc = {
            "id": row_id,
            "role": parsed.value,
            "name": name or role,
            "expires_at": expiry,
            "token": secret,
        }
        typer.echo(json.dumps(doc))
        return
    until = "never expires" if expiry is None else f"expires {expiry}"
    typer.echo(
        f"created {parsed.value} token #{row_id} for {name or role} ({until}); store it now, it is not shown again:"
    )
    typer.echo(secret)


@app.command("list")
def list_(db: DbOption = None, as_json: JsonOption = False) -> None:
    """Every token's id, role, name and state, oldest first (never the secret)."""
    from service import tokens

    with _context(db) as ctx:
        rows = ctx.db.read(tokens.list_tokens)
    if as_json:
        typer.echo(json.dumps([t.model_dump(mode="json", exclude={"token"}) for t in rows]))
        return
    if not rows:
        typer.echo("no tokens yet (fabloop token create --role admin --name NAME)")
    for t in rows:
        typer.echo(
            f"#{t.id:<4} {t.role.value:<6} {t.name:<24} created {t.created_at.isoformat(timespec='seconds')}  "
            f"{_state(t)}"
        )


def _pick(rows: list[Any], ref: str) -> Any:
    """The token named ``ref`` (a live one first), or whose id is ``ref`` (``7`` or ``#7``)."""
    named = [t for t in rows if t.name == ref]
    live = [t for t in named if t.revoked_at is None]
    if len(live) > 1:
        ids = ", ".join(f"#{t.id}" for t in live)
        fail(f"{len(live)} live tokens are named {ref!r} ({ids}); give the id instead", 2)
    if live or named:
        return (live or named)[-1]
    digits = ref.removeprefix("#")
    if digits.isdigit():
        for t in rows:
            if t.id == int(digits):
                return t
    known = ", ".join(f"{t.name} (#{t.id})" for t in rows if t.revoked_at is None) or "none"
    fail(f"there is no token {ref!r}; live tokens: {known}", 2)


@app.command("revoke")
def revoke(
    name_or_id: Annotated[
        str, typer.Argument(metavar="NAME_OR_ID", help="The token's name, or its id (#7).")
    ],
    db: DbOption = None,
    as_json: JsonOption = False,
) -> None:
    """Revoke a token: every server refuses it within a second. Revoking twice keeps the first time."""
    from service import tokens

    with _context(db) as ctx:
        token = _pick(list(ctx.db.read(tokens.list_tokens)), name_or_id)
        already = token.revoked_at is not None
        revoked = tokens.revoke_token(ctx, token.id)
    if as_json:
        typer.echo(json.dumps(revoked.model_dump(mode="json", exclude={"token"})))
        return
    when = revoked.revoked_at.isoformat(timespec="seconds") if revoked.revoked_at else "?"
    verb = "was already revoked" if already else "revoked"
    typer.echo(f"{revoked.role.value} token #{revoked.id} {revoked.name} {verb} ({when})")
