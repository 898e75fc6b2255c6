"""The server-side CLI: db upgrade, token create (token alone on the last line), SQLite process refusal."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from fabloop.cli import app
from service import auth
from service.config import Settings
from service.db import Database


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
    principal = db.read(lambda s: auth.authenticate(s, f"Bearer {token}"))
    assert principal.role.value == "worker" and principal.name == "pc-1"
    db.dispose()
    r = runner.invoke(app, ["token", "create", "--role", "root", "--db", url])
    assert r.exit_code == 2
    r = runner.invoke(app, ["db", "check", "--db", url])
    assert r.exit_code == 0 and "no drift" in r.stdout


def test_serve_refuses_several_processes_on_sqlite(tmp_path) -> None:
    r = CliRunner().invoke(app, ["serve", "--db", f"sqlite:///{tmp_path / 'x.db'}", "--processes", "2"])
    assert r.exit_code == 2 and "SQLite" in r.output
