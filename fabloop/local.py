"""The local-deployment toolkit: running a fabloop server on this machine for the demo, the benchmarks
and the tests.

* :func:`free_port`: a TCP port to listen on;
* :func:`server_argv`: the command line of a server process (``fabloop serve``);
* :func:`create_tokens`: API tokens written straight into a (migrated) database, before any server runs;
* :func:`wait_for_health`: block until a starting server answers ``GET /health``;
* :func:`serve_in_thread`: an app served by uvicorn in a thread of this process (tests, benchmarks).

Server processes with their workers, each in its own process group and all stopped on exit, are
:class:`fabloop.demo.procs.Children` (the demo's :class:`fabloop.demo.stack.LocalStack` runs on them).
"""

from __future__ import annotations

import contextlib
import shutil
import socket
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from datetime import datetime
from pathlib import Path
from typing import Any, Literal


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on ``host`` right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def fabloop_executable() -> str:
    """The ``fabloop`` console script of this interpreter's environment."""
    here = Path(sys.executable).parent / "fabloop"
    return str(here) if here.exists() else (shutil.which("fabloop") or "fabloop")


def server_argv(
    host: str, port: int, *, migrate: bool = False, log_level: str | None = "warning"
) -> list[str]:
    """``fabloop serve`` on ``host:port``; the database comes from ``FABLOOP_DATABASE_URL``.

    Args:
        host: Interface to listen on.
        port: Port to listen on.
        migrate: Let the server migrate the database first (default: the caller migrated it already, as
            it must to create tokens).
        log_level: The server's log level (``None``: its default).
    """
    argv = [fabloop_executable(), "serve", "--host", host, "--port", str(port)]
    if not migrate:
        argv.append("--no-migrate")
    if log_level is not None:
        argv += ["--log-level", log_level]
    return argv


def create_tokens(
    db_url: str, wanted: Mapping[str, tuple[str, str]], *, now: datetime | None = None
) -> dict[str, str]:
    """Create API tokens directly in the database at ``db_url`` (one short transaction).

    Args:
        db_url: A migrated database.
        wanted: ``{key: (role, token name)}``, e.g. ``{"staff": ("staff", "demo-staff")}``.
        now: Creation time (default: now; tests with a fake clock pass theirs).

    Returns:
        The plaintext token of each key (shown once; only their hashes are stored).
    """
    from sqlalchemy.orm import Session

    from service import auth
    from service.clock import utc_now
    from service.config import Settings
    from service.db import Database
    from service.schemas import Role

    at = now or utc_now()

    def write(session: Session) -> dict[str, str]:
        return {
            key: auth.create_token(session, role=Role(role), name=name, now=at)[1]
            for key, (role, name) in wanted.items()
        }

    db = Database(Settings(database_url=db_url, reaper_enabled=False, planner_enabled=False))
    try:
        return db.write(write)
    finally:
        db.dispose()


def wait_for_health(
    url: str,
    *,
    timeout_s: float,
    alive: Callable[[], bool] = lambda: True,
    log_tail: Callable[[], str] = lambda: "",
) -> None:
    """Block until ``GET {url}/health`` answers 200.

    Args:
        url: The server's base URL.
        timeout_s: How long to wait.
        alive: Whether the server process still runs (checked between tries).
        log_tail: The end of the server's log, for the error.

    Raises:
        RuntimeError: the process died, or no answer came within ``timeout_s`` (with the log's tail).
    """
    import httpx

    deadline = time.monotonic() + timeout_s
    while True:
        if not alive():
            raise RuntimeError(f"the server at {url} exited before it answered /health:\n{log_tail()}")
        try:
            if httpx.get(f"{url}/health", timeout=1.0).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        if time.monotonic() > deadline:
            raise RuntimeError(
                f"the server at {url} did not answer /health within {timeout_s:g} s:\n{log_tail()}"
            )
        time.sleep(0.1)


@contextlib.contextmanager
def serve_in_thread(
    app: Any, *, lifespan: Literal["on", "off"] = "on", timeout_s: float = 15.0
) -> Iterator[str]:
    """Serve ``app`` with uvicorn in a daemon thread on 127.0.0.1; yield its base URL, then stop it.

    Args:
        app: The ASGI app (``service.main.create_app(...)``).
        lifespan: ``"on"`` runs the app's startup (its reaper and planner threads, as configured).
        timeout_s: How long the server may take to start.
    """
    import uvicorn

    port = free_port()
    server = uvicorn.Server(
        uvicorn.Config(
            app, host="127.0.0.1", port=port, log_level="warning", lifespan=lifespan, access_log=False
        )
    )
    thread = threading.Thread(target=server.run, name="fabloop-uvicorn", daemon=True)
    thread.start()
    deadline = time.monotonic() + timeout_s
    while not server.started:
        if time.monotonic() > deadline or not thread.is_alive():
            server.should_exit = True
            raise RuntimeError("uvicorn did not start")
        time.sleep(0.02)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout_s)
