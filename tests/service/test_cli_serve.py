"""The server-side CLI: db upgrade, token create (token alone on the last line), SQLite process refusal."""

from __future__ import annotations

import json
from datetime import datetime, timedelta

import pytest
from typer.testing import CliRunner

from fabloop.cli import app
from fabloop.cli import serve as cli_serve
from service import auth, schemas
from service.clock import utc_now
from service.config import Settings
from service.db import Database
from service.errors import Unauthenticated


def test_db_upgrade_and_token_create(tmp_path) -> None:
    url = f"sqlite:///{tmp_path / 'cli.db'}"
    runner = CliRunner()
    r = runner.invoke(app, ["db", "upgrade", "--db", url, "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout.strip().splitlines()[-1])["revision"]
    r = runner.invoke(app, ["token", "create", "--role", "worker", "--name", "pc-1", "--db", url])
    assert r.exit_code == 0, r.output
    token = r.stdout.strip().splitlines()[-1]
    assert token.startswith("fbl_") and " " not in token
    db = Database(Settings(database_url=url))
    principal = db.read(lambda s: auth.authenticate(s, f"Bearer {token}", now=utc_now()))
    assert principal.role.value == "worker" and principal.name == "pc-1"
    assert principal.expires_at is None  # default: never expires
    db.dispose()
    r = runner.invoke(app, ["token", "create", "--role", "root", "--db", url])
    assert r.exit_code == 2
    r = runner.invoke(app, ["db", "check", "--db", url])
    assert r.exit_code == 0 and "no drift" in r.stdout


def test_serve_refuses_several_processes_on_sqlite(tmp_path) -> None:
    r = CliRunner().invoke(app, ["serve", "--db", f"sqlite:///{tmp_path / 'x.db'}", "--processes", "2"])
    assert r.exit_code == 2 and "SQLite" in r.output


def test_token_create_expires_days(db_url: str) -> None:
    runner = CliRunner()
    before = utc_now()
    r = runner.invoke(
        app, ["token", "create", "--role", "staff", "--name", "temp", "--expires-days", "30", "--db", db_url]
    )
    assert r.exit_code == 0, r.output
    lines = r.stdout.strip().splitlines()
    token = lines[-1]
    assert token.startswith("fbl_") and " " not in token
    assert "expires 20" in lines[-2]
    r = runner.invoke(
        app, ["token", "create", "--role", "worker", "--expires-days", "1", "--json", "--db", db_url]
    )
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout.strip().splitlines()[-1])
    one_day = datetime.fromisoformat(doc["expires_at"])
    assert before + timedelta(days=1) <= one_day <= utc_now() + timedelta(days=1)

    db = Database(Settings(database_url=db_url, reaper_enabled=False))
    try:
        principal = db.read(lambda s: auth.authenticate(s, f"Bearer {token}", now=utc_now()))
        assert principal.name == "temp" and principal.expires_at is not None
        assert before + timedelta(days=30) <= principal.expires_at <= utc_now() + timedelta(days=30)
        later = principal.expires_at
        with pytest.raises(Unauthenticated) as err:
            db.read(lambda s: auth.authenticate(s, f"Bearer {token}", now=later))
        assert err.value.code == "token_expired"
        expiring = db.read(lambda s: auth.authenticate(s, f"Bearer {doc['token']}", now=utc_now()))
        assert expiring.expires_at == one_day
    finally:
        db.dispose()

    for bad in ("0", "-3", str(cli_serve.TOKEN_EXPIRY_DAYS_MAX + 1), "1.5", "soon"):
        r = runner.invoke(app, ["token", "create", "--role", "worker", "--expires-days", bad, "--db", db_url])
        assert r.exit_code == 2, (bad, r.output)
    assert cli_serve.TOKEN_EXPIRY_DAYS_MAX == schemas.TOKEN_EXPIRY_DAYS_MAX


def test_campaign_commands_against_a_stopped_server_print_one_line() -> None:
    from fabloop.local import free_port

    url = f"http://127.0.0.1:{free_port()}"  # nothing listens there
    for argv in (["campaign", "list"], ["campaign", "show", "3"], ["campaign", "create", "--name", "x"]):
        r = CliRunner().invoke(app, [*argv, "--server", url, "--token", "fbl_x"])
        assert r.exit_code == 1, r.output
        assert r.exception is None or isinstance(r.exception, SystemExit)
        lines = [ln for ln in r.output.splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith(f"cannot reach the fabloop server at {url}"), r.output
        assert "Traceback" not in r.output


def test_the_sign_in_page_suggests_a_token_create_line_that_works(tmp_path) -> None:
    import re
    from pathlib import Path

    page = (Path(__file__).parents[2] / "service/dashboard/templates/login.html").read_text()
    line = re.search(r"<code>(fabloop token create [^<]+)</code>", page)
    assert line, "the sign-in page names a token create command"
    url = f"sqlite:///{tmp_path / 'lab.db'}"
    assert CliRunner().invoke(app, ["db", "upgrade", "--db", url]).exit_code == 0
    argv = line.group(1).replace("NAME", "ana").replace("DATABASE_URL", url).split()[1:]
    r = CliRunner().invoke(app, argv)
    assert r.exit_code == 0, r.output
    assert r.output.strip().splitlines()[-1].startswith("fbl_")
