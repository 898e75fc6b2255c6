"""Dashboard test fixtures: a migrated SQLite file per test, the app under a TestClient, a live uvicorn
server in a subprocess, and headless Chromium driven by Playwright.

Chromium is Debian's ``chromium`` (``/usr/bin/chromium``), installed by ``scripts/ensure_chromium.sh``
when missing and possible (root with apt). Where it cannot be had the browser tests skip with the
reason, except under ``CI=true`` with apt available, where they fail.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pg
import pytest
from fastapi.testclient import TestClient

from fabloop.local import NO_LIMITS_ENV, ProcessGroup, create_tokens, free_port, server_argv, wait_for_health
from service.clock import FakeClock
from service.config import Settings
from service.dashboard.gp_slices import SLICES
from service.main import create_app
from service.migrate import upgrade

ROOT = Path(__file__).resolve().parents[2]
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
ROLES = ("admin", "staff", "worker")


@pytest.fixture(scope="session")
def dashboard_template(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A migrated SQLite file, copied for each test."""
    path = tmp_path_factory.mktemp("dashboard-template") / "template.db"
    upgrade(f"sqlite:///{path}")
    return path


@pytest.fixture
def dash_db_url(dashboard_template: Path, tmp_path: Path) -> str:
    """A freshly migrated SQLite database."""
    path = tmp_path / "fabloop.db"
    shutil.copy(dashboard_template, path)
    return f"sqlite:///{path}"


def role_tokens(db_url: str, now: Any = None) -> dict[str, str]:
    """One token per role, written straight into the database."""
    return create_tokens(db_url, {key: (key, key) for key in ROLES}, now=now)


@dataclass
class Dash:
    """The app under a TestClient, with one token per role."""

    client: TestClient
    app: Any
    clock: FakeClock
    tokens: dict[str, str]

    def plan(self) -> int:
        """One pass of the app's planner (no planner thread runs here); the wafers it proposed."""
        return self.app.state.planner.run_once()

    def h(self, role: str = "staff") -> dict[str, str]:
        """Bearer headers of a role's token."""
        return {"Authorization": f"Bearer {self.tokens[role]}"}


@contextmanager
def _dash_on(db_url: str) -> Iterator[Dash]:
    SLICES.clear()
    clock = FakeClock()
    settings = Settings(
        database_url=db_url,
        reaper_enabled=False,
        planner_enabled=False,
        rate_limit_per_s=0.0,  # the tests fill campaigns faster than any lab would
        claim_abandon_limit=0,
    )
    app = create_app(settings, clock=clock)
    tokens = role_tokens(db_url, clock.now())
    with TestClient(app, base_url="http://127.0.0.1") as client:
        yield Dash(client=client, app=app, clock=clock, tokens=tokens)
    SLICES.clear()


@pytest.fixture
def dash(dash_db_url: str) -> Iterator[Dash]:
    """The app on a fresh database and a fake clock (no reaper or planner thread)."""
    with _dash_on(dash_db_url) as d:
        yield d


@pytest.fixture(scope="session")
def dash_pg_template() -> Iterator[str]:
    """A migrated PostgreSQL database, the template of each test's (skips when PostgreSQL is down)."""
    pg.require_pg()
    name = pg.unique_name("fabloop_dash_tmpl")
    url = pg.create_database(name)
    try:
        upgrade(url)
        yield name
    finally:
        pg.drop_database(name)


@pytest.fixture(params=["sqlite", "postgresql"])
def dash_any(request: pytest.FixtureRequest, dash_db_url: str) -> Iterator[Dash]:
    """:func:`dash` on SQLite, then on PostgreSQL (for the bad-input tests of the dashboard's routes)."""
    if request.param == "sqlite":
        with _dash_on(dash_db_url) as d:
            yield d
        return
    template = request.getfixturevalue("dash_pg_template")
    name = pg.unique_name()
    url = pg.create_database(name, template=template)
    try:
        with _dash_on(url) as d:
            yield d
    finally:
        pg.drop_database(name)


# ----------------------------------------------------------------------------- a live server


@dataclass
class LiveServer:
    """A uvicorn subprocess serving the app on 127.0.0.1."""

    url: str
    tokens: dict[str, str]
    process: ProcessGroup
    log_path: Path

    def client(self) -> httpx.Client:
        """An HTTP client on the server (bounded timeouts)."""
        return httpx.Client(base_url=self.url, timeout=20.0)


@pytest.fixture
def live_server(dash_db_url: str, tmp_path: Path) -> Iterator[LiveServer]:
    """``uvicorn service.main:create_app --factory`` on a free port, stopped (and waited for) afterwards."""
    tokens = role_tokens(dash_db_url)
    port = free_port()
    # The tests fill campaigns through the API faster than any lab would: the per-token limits are off.
    env = {"FABLOOP_DATABASE_URL": dash_db_url, "FABLOOP_REAPER_INTERVAL_S": "1.0", **NO_LIMITS_ENV}
    log_path = tmp_path / "uvicorn.log"
    server = ProcessGroup(server_argv("127.0.0.1", port), log_path, env=env, cwd=ROOT).start()
    url = f"http://127.0.0.1:{port}"
    try:
        wait_for_health(url, timeout_s=30, alive=server.alive, log_tail=server.log_tail)
        yield LiveServer(url=url, tokens=tokens, process=server, log_path=log_path)
    finally:
        server.stop()


# ----------------------------------------------------------------------------- the browser


def _ci_must_run() -> bool:
    return os.environ.get("CI", "").lower() == "true" and shutil.which("apt-get") is not None


@pytest.fixture(scope="session")
def chromium() -> str:
    """The path of a usable headless Chromium (installing it when possible), or skip/fail."""
    script = ROOT / "scripts" / "ensure_chromium.sh"
    try:
        done = subprocess.run([str(script)], capture_output=True, text=True, timeout=900)
        reason = done.stderr.strip()[-500:] or f"exit status {done.returncode}"
        ok = done.returncode == 0
    except (OSError, subprocess.TimeoutExpired) as exc:
        ok, reason = False, str(exc)
    if not ok:
        message = f"headless Chromium unavailable ({reason}); install it with scripts/ensure_chromium.sh"
        if _ci_must_run():
            pytest.fail(message)
        pytest.skip(message)
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError as exc:  # pragma: no cover - a dev dependency
        if _ci_must_run():
            pytest.fail(f"playwright is not installed: {exc}")
        pytest.skip(f"playwright is not installed: {exc}")
    return CHROMIUM


@pytest.fixture
def browser(chromium: str) -> Iterator[Any]:
    """A headless Chromium (Playwright, Debian's binary); closed afterwards."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        instance = p.chromium.launch(executable_path=chromium, args=CHROMIUM_ARGS, timeout=60_000)
        try:
            yield instance
        finally:
            instance.close()


@pytest.fixture
def artifacts_dir() -> Path:
    """``artifacts/dashboard`` at the repository root (gitignored)."""
    path = ROOT / "artifacts" / "dashboard"
    path.mkdir(parents=True, exist_ok=True)
    return path
