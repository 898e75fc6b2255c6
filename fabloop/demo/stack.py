"""A local fabloop deployment in child processes: a migrated database, tokens, a server, sim workers.

Used by ``fabloop demo`` (SQLite, one server, two workers) and the paper-scale run. Every process is a
:class:`~fabloop.demo.procs.Child` tracked by one :class:`~fabloop.demo.procs.Children`, so
:meth:`LocalStack.close` (or interpreter exit) stops them all.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx

from fabloop.demo.procs import Child, Children
from fabloop.local import create_tokens, free_port, server_argv, wait_for_health, worker_argv


@dataclass
class LocalStack:
    """One server and its workers on this machine.

    Args:
        run_dir: Directory of the database (SQLite), the logs and the results.
        db_url: Database URL (default: ``sqlite:///<run_dir>/fabloop.db``).
        host: Interface the server listens on.
        port: Server port (default: a free one).
        reaper_interval_s: Server reaper period S.
        reaper_enabled: Run the server's lease reaper and planner (off to only read a stopped run's
            database).
    """

    run_dir: Path
    db_url: str = ""
    host: str = "127.0.0.1"
    port: int = 0
    reaper_interval_s: float = 1.0
    reaper_enabled: bool = True
    children: Children = field(default_factory=Children)
    tokens: dict[str, str] = field(default_factory=dict)
    server: Child | None = None
    workers: list[Child] = field(default_factory=list)
    _http: httpx.Client | None = None

    def __post_init__(self) -> None:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        (self.run_dir / "logs").mkdir(exist_ok=True)
        if not self.db_url:
            self.db_url = f"sqlite:///{(self.run_dir / 'fabloop.db').resolve()}"
        if not self.port:
            self.port = free_port(self.host)

    @property
    def url(self) -> str:
        """The server's base URL."""
        host = "127.0.0.1" if self.host in ("0.0.0.0", "") else self.host
        return f"http://{host}:{self.port}"

    # -- setup ----------------------------------------------------------------------------------------

    def migrate(self) -> None:
        """Bring the database schema to the latest revision (once, before the server starts)."""
        from service.migrate import upgrade

        upgrade(self.db_url)

    def make_tokens(self) -> dict[str, str]:
        """Create the admin, staff and worker tokens and keep them in a 0600 file of the run directory."""
        self.tokens = create_tokens(
            self.db_url, {role: (role, f"demo-{role}") for role in ("admin", "staff", "worker")}
        )
        path = self.run_dir / "tokens.json"
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as fh:
            json.dump(self.tokens, fh, indent=2)
        return self.tokens

    def start_server(self, timeout_s: float = 60.0) -> Child:
        """Start the server and wait until ``/health`` answers 200."""
        env = {
            "FABLOOP_DATABASE_URL": self.db_url,
            "FABLOOP_REAPER_ENABLED": "true" if self.reaper_enabled else "false",
            "FABLOOP_PLANNER_ENABLED": "true" if self.reaper_enabled else "false",
            "FABLOOP_REAPER_INTERVAL_S": str(self.reaper_interval_s),
        }
        self.server = self.children.start(
            Child("server", server_argv(self.host, self.port), self.run_dir / "logs" / "server.log", env=env)
        )
        wait_for_health(self.url, timeout_s=timeout_s, alive=self.server.alive, log_tail=self.server.log_tail)
        self._http = httpx.Client(
            base_url=self.url, timeout=30.0, headers={"Authorization": f"Bearer {self.tokens['staff']}"}
        )
        return self.server

    def start_worker(
        self,
        name: str,
        *,
        campaign_id: int | None = None,
        sim_steps: int | None = None,
        concurrency: int = 1,
        idle_s: float = 1.0,
    ) -> Child:
        """Start a sim worker (JSON logs in ``logs/<name>.log``); its token travels in the environment."""
        argv = worker_argv(
            self.url,
            name,
            sim_steps=sim_steps,
            idle_s=idle_s,
            concurrency=concurrency,
            campaign_id=campaign_id,
        )
        env = {"FABLOOP_WORKER_TOKEN": self.tokens["worker"], "FABLOOP_WORKER_BACKOFF_MAX_S": "5"}
        worker = self.children.start(
            Child(name, argv, self.run_dir / "logs" / f"{name}.log", env=env, stop_timeout_s=20.0)
        )
        self.workers.append(worker)
        return worker

    # -- the API ----------------------------------------------------------------------------------------

    def api(self, method: str, path: str, **kw: Any) -> Any:
        """A staff request to ``/api/v1`` + ``path``; raises ``httpx.HTTPStatusError`` on 4xx/5xx."""
        assert self._http is not None, "start the server first"
        r = self._http.request(method, "/api/v1" + path, **kw)
        if r.is_error:
            raise httpx.HTTPStatusError(
                f"{method} {path} -> {r.status_code}: {r.text[:500]}", request=r.request, response=r
            )
        return r.json() if r.content and "json" in r.headers.get("content-type", "") else r.text

    def dashboard_url(self) -> str | None:
        """The dashboard's URL if this server serves one (``/dashboard`` or an HTML ``/``)."""
        for path in ("/dashboard", "/"):
            try:
                r = httpx.get(
                    self.url + path,
                    timeout=3.0,
                    follow_redirects=True,
                    headers={"Authorization": f"Bearer {self.tokens.get('staff', '')}"},
                )
            except httpx.HTTPError:
                continue
            if r.status_code < 400 and "html" in r.headers.get("content-type", ""):
                return self.url + path
        return None

    # -- teardown ---------------------------------------------------------------------------------------

    def stop_workers(self) -> None:
        """Stop the workers (SIGTERM: each posts its current trial and releases its robot)."""
        self.children.stop(self.workers, timeout_s=20.0)

    def close(self) -> None:
        """Stop every process and close the client."""
        self.children.stop_all()
        if self._http is not None:
            self._http.close()
            self._http = None
