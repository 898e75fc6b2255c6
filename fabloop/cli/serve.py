"""``fabloop serve``, ``fabloop db``, ``fabloop token`` and ``fabloop campaign``: the server side of the CLI.

``serve`` migrates the database (unless ``--no-migrate``) and runs uvicorn (``db`` is
:mod:`fabloop.cli.db`). SQLite admits one server process: ``--processes`` > 1 is refused, and a second
``fabloop serve`` on the same SQLite file is refused through a lock file beside it. ``campaign`` talks to a running server over HTTP with a staff
token (``--server``/``FABLOOP_SERVER``, ``--token``/``FABLOOP_TOKEN``).
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated, Any

import typer

from fabloop._threads import pin_threads
from fabloop.cli import db as db_cli

DbOption = Annotated[
    str | None,
    typer.Option("--db", help="Database URL (default FABLOOP_DATABASE_URL or sqlite:///fabloop.db)."),
]
JsonOption = Annotated[bool, typer.Option("--json", help="Print one JSON object.")]
ServerOption = Annotated[str, typer.Option("--server", envvar="FABLOOP_SERVER", help="Server URL.")]
#: Longest ``--expires-days`` (service.schemas.TOKEN_EXPIRY_DAYS_MAX; not imported, to keep the CLI light).
TOKEN_EXPIRY_DAYS_MAX = 3650
TokenOption = Annotated[str | None, typer.Option("--token", envvar="FABLOOP_TOKEN", help="Staff API token.")]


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


def _fail(message: str, code: int = 1) -> None:
    typer.echo(message, err=True)
    raise typer.Exit(code)


def register(app: typer.Typer) -> None:
    """Add ``serve``, ``db``, ``token`` and ``campaign`` to the top-level ``fabloop`` app."""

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
            _fail("--processes must be at least 1", 2)
        lock = None
        if url.startswith("sqlite"):
            if processes > 1:
                _fail("refusing --processes > 1 on SQLite: it admits one server process (use PostgreSQL)", 2)
            lock = _lock_sqlite(url)
        if not no_migrate:
            db_cli.backup_sqlite_before_upgrade(url, lambda m: typer.echo(m, err=True))
            migrate.upgrade(url)
        typer.echo(f"fabloop server on http://{host}:{port} (database: {url.split('://', 1)[0]})", err=True)
        try:
            if processes > 1:
                uvicorn.run(
                    "service.main:create_app",
                    factory=True,
                    host=host,
                    port=port,
                    workers=processes,
                    log_level=log_level,
                )
            else:
                from service.config import Settings
                from service.main import create_app

                uvicorn.run(create_app(Settings()), host=host, port=port, log_level=log_level)
        finally:
            if lock is not None:
                lock.close()

    db_cli.register(app)  # db upgrade, db check

    token_app = typer.Typer(help="API tokens.", no_args_is_help=True)
    app.add_typer(token_app, name="token")

    @token_app.command("create")
    def token_create(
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
        from service.clock import utc_now
        from service.config import Settings
        from service.db import Database
        from service.schemas import Role

        try:
            parsed = Role(role)
        except ValueError:
            _fail(f"unknown role {role!r}; use admin, staff or worker", 2)
        now = utc_now()
        expires_at = None if expires_days is None else now + timedelta(days=expires_days)
        database = Database(Settings(database_url=_url(db), reaper_enabled=False))
        try:
            row_id, secret = database.write(
                lambda s: (lambda r: (r[0].id, r[1]))(
                    auth.create_token(s, role=parsed, name=name or role, now=now, expires_at=expires_at)
                )
            )
        finally:
            database.dispose()
        expiry = None if expires_at is None else expires_at.isoformat()
        if as_json:
            typer.echo(
                json.dumps(
                    {
                        "id": row_id,
                        "role": parsed.value,
                        "name": name or role,
                        "expires_at": expiry,
                        "token": secret,
                    }
                )
            )
        else:
            until = "never expires" if expiry is None else f"expires {expiry}"
            typer.echo(
                f"created {parsed.value} token #{row_id} for {name or role} ({until}); "
                "store it now, it is not shown again:"
            )
            typer.echo(secret)

    campaign_app = typer.Typer(
        help="Campaigns on a running server (HTTP, staff token).", no_args_is_help=True
    )
    app.add_typer(campaign_app, name="campaign")

    @contextlib.contextmanager
    def _client(server: str, token: str | None) -> Iterator[Any]:
        """An HTTP client on ``server``; a server that cannot be reached is one line and exit 1."""
        import httpx

        if not token:
            _fail("a staff token is needed: --token or FABLOOP_TOKEN", 2)
        try:
            with httpx.Client(
                base_url=server, headers={"Authorization": f"Bearer {token}"}, timeout=30
            ) as client:
                yield client
        except httpx.TransportError as exc:
            _fail(
                f"cannot reach the fabloop server at {server} ({type(exc).__name__}: {exc}); is "
                "`fabloop serve` running there? (--server or FABLOOP_SERVER)"
            )

    def _answer(response: Any) -> Any:
        if response.status_code >= 400:
            try:
                body = response.json()
                _fail(f"{response.status_code} {body.get('code')}: {body.get('message')}")
            except ValueError:
                _fail(f"{response.status_code}: {response.text[:500]}")
        return response.json()

    @campaign_app.command("create")
    def campaign_create(
        name: Annotated[str, typer.Option(help="Campaign name.")],
        strategy: Annotated[
            str, typer.Option(help="hpc-bbo-contextual | hpc-bbo | random")
        ] = "hpc-bbo-contextual",
        wafer_capacity: Annotated[int, typer.Option(help="Robots per wafer K.")] = 5,
        wafer_budget: Annotated[int, typer.Option(help="Wafers to spend.")] = 6,
        trials_per_robot: Annotated[int, typer.Option(help="Controller trials per robot.")] = 30,
        n_init_controllers: Annotated[int, typer.Option(help="Initial random controllers.")] = 5,
        seed: Annotated[int, typer.Option(help="Seed.")] = 0,
        auto_fabricate: Annotated[
            bool, typer.Option("--auto-fabricate", help="Simulation: no staff steps.")
        ] = False,
        lease: Annotated[float, typer.Option(help="Lease L, seconds.")] = 60.0,
        evaluators: Annotated[
            str | None,
            typer.Option(
                help="Evaluator kinds admitted, comma-separated (sim, manual, command); default: sim with "
                "--auto-fabricate, manual,command without."
            ),
        ] = None,
        max_failures: Annotated[
            int, typer.Option(help="Evaluation failures of a robot before it needs attention.")
        ] = 3,
        server: ServerOption = "http://127.0.0.1:8000",
        token: TokenOption = None,
        as_json: JsonOption = False,
    ) -> None:
        """Create a campaign (its first wafer is proposed at once)."""
        body: dict[str, Any] = {
            "name": name,
            "strategy": strategy,
            "wafer_capacity": wafer_capacity,
            "wafer_budget": wafer_budget,
            "trials_per_robot": trials_per_robot,
            "n_init_controllers": n_init_controllers,
            "seed": seed,
            "auto_fabricate": auto_fabricate,
            "lease_s": lease,
            "max_failures": max_failures,
        }
        if evaluators is not None:
            body["evaluators"] = [k.strip() for k in evaluators.split(",") if k.strip()]
        with _client(server, token) as client:
            c = _answer(client.post("/api/v1/campaigns", json=body))
        typer.echo(
            json.dumps(c)
            if as_json
            else f"campaign {c['id']} '{c['name']}' created ({c['status']}; evaluators "
            f"{', '.join(c['evaluators'])})"
        )

    @campaign_app.command("list")
    def campaign_list(
        server: ServerOption = "http://127.0.0.1:8000", token: TokenOption = None, as_json: JsonOption = False
    ) -> None:
        """List campaigns, newest first."""
        with _client(server, token) as client:
            page = _answer(client.get("/api/v1/campaigns", params={"limit": 1000}))
        if as_json:
            typer.echo(json.dumps(page))
            return
        for c in page["items"]:
            best = f"{c['best']['reward']:.4g}" if c["best"] else "-"
            typer.echo(
                f"{c['id']:>5}  {c['status']:<9} {c['strategy']:<19} wafers {c['counts']['wafers']}/"
                f"{c['wafer_budget']}  best {best}  {c['name']}"
            )

    @campaign_app.command("show")
    def campaign_show(
        campaign_id: Annotated[int, typer.Argument(help="Campaign id.")],
        server: ServerOption = "http://127.0.0.1:8000",
        token: TokenOption = None,
        as_json: JsonOption = False,
    ) -> None:
        """Show a campaign with its wafers."""
        with _client(server, token) as client:
            c = _answer(client.get(f"/api/v1/campaigns/{campaign_id}"))
            wafers = _answer(client.get(f"/api/v1/campaigns/{campaign_id}/wafers"))["items"]
        if as_json:
            typer.echo(json.dumps({"campaign": c, "wafers": wafers}))
            return
        typer.echo(
            f"campaign {c['id']} '{c['name']}': {c['status']}, strategy {c['strategy']}, seed {c['seed']}"
        )
        if c["best"]:
            b = c["best"]
            typer.echo(
                f"best robot {b['robot_id']}: reward {b['reward']:.4g}, morphology "
                f"{[round(v, 4) for v in b['morphology']]}"
            )
        for w in wafers:
            states = ", ".join(f"{r['slot']}:{r['status']}" for r in w["robots"])
            typer.echo(f"  wafer {w['index']} ({w['status']}): {states}")
