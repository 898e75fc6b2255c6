"""The local-deployment toolkit: running a fabloop server on this machine for the demo, the benchmarks
and the tests.

* :func:`free_port`: a TCP port to listen on;
* :func:`server_argv` / :func:`worker_argv`: the command lines of a server (``fabloop serve``) and of a
  sim worker (``fabloop worker``);
* :func:`create_tokens`: API tokens written straight into a (migrated) database, before any server runs;
* :func:`wait_for_health`: block until a starting server answers ``GET /health``;
* :func:`serve_in_thread`: an app served by uvicorn in a thread of this process (tests, benchmarks);
* :class:`ProcessGroup`: a server or worker process in its own process group, signalled and stopped as
  a group (the demo's :class:`fabloop.demo.procs.Child` and the tests' ``tests/harness.py`` processes).
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from datetime import datetime
from pathlib import Path
from typing import IO, Any, Literal, Self

#: Environment every child process gets on top of this one's: one BLAS thread each (the machines this
#: runs on may have 2 cores shared by everyone) and unbuffered output, so a log is complete when read.
THREAD_ENV = {
    "OPENBLAS_NUM_THREADS": "1",
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "PYTHONUNBUFFERED": "1",
}

_PR_SET_PDEATHSIG = 1


#: A server's per-token limits off (``FABLOOP_*`` environment): for benchmarks that measure throughput and
#: for test deployments whose clients share a token or are killed on purpose (the limits themselves are
#: tested in tests/service/test_rate_limits.py and measured by ``fabloop bench flood``).
NO_LIMITS_ENV: dict[str, str] = {"FABLOOP_RATE_LIMIT_PER_S": "0", "FABLOOP_CLAIM_ABANDON_LIMIT": "0"}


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


def worker_argv(
    url: str,
    name: str,
    *args: str,
    sim_steps: int | None = None,
    idle_s: float | None = None,
    concurrency: int | None = None,
    campaign_id: int | None = None,
) -> list[str]:
    """``fabloop worker`` against the server at ``url``, with JSON logs and no progress bar.

    Its token travels in the environment (``FABLOOP_WORKER_TOKEN``), never on the command line.

    Args:
        url: The server's base URL.
        name: The worker's name (in its claims and logs).
        args: Further options, appended as given.
        sim_steps: ``--sim-steps`` (default: the worker's).
        idle_s: ``--idle`` (default: the worker's).
        concurrency: ``--concurrency`` (default: the worker's).
        campaign_id: ``--campaign`` (default: any campaign).
    """
    argv = [fabloop_executable(), "worker", "--server", url, "--name", name, "--log-json", "--no-progress"]
    for option, value in (
        ("--concurrency", concurrency),
        ("--idle", idle_s),
        ("--campaign", campaign_id),
        ("--sim-steps", sim_steps),
    ):
        if value is not None:
            argv += [option, str(value)]
    return [*argv, *args]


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
    app: Any,
    *,
    lifespan: Literal["on", "off"] = "on",
    timeout_s: float = 15.0,
    access_log: bool = False,
) -> Iterator[str]:
    """Serve ``app`` with uvicorn in a daemon thread on 127.0.0.1; yield its base URL, then stop it.

    Args:
        app: The ASGI app (``service.main.create_app(...)``).
        lifespan: ``"on"`` runs the app's startup (its reaper and planner threads, as configured).
        timeout_s: How long the server may take to start.
        access_log: Log every request on ``uvicorn.access`` (at INFO, as ``fabloop serve`` does).
    """
    import uvicorn

    port = free_port()
    server = uvicorn.Server(
        uvicorn.Config(
            app,
            host="127.0.0.1",
            port=port,
            log_level="info" if access_log else "warning",
            lifespan=lifespan,
            access_log=access_log,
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


def _die_with_parent() -> None:  # pragma: no cover - runs in the forked child
    """``preexec_fn``: ask the kernel to SIGKILL this child when the process that started it dies."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):
        pass


class ProcessGroup:
    """A child process leading its own process group (its own session), output appended to a log file.

    Signals reach the whole group, so whatever the process started goes with it. :meth:`stop` is the
    way to end it: SIGCONT (a paused group would not act on SIGTERM) and SIGTERM, a bounded wait, then
    SIGKILL to whatever is left of the group (its leader may have exited first), and the leader reaped.
    After :meth:`stop` or :meth:`kill` the group id is not signalled again (it may have been reused);
    :meth:`start` runs the command anew (a restart).

    Args:
        argv: Command line.
        log_path: File receiving stderr, and stdout unless ``stdout_path`` is given.
        env: Extra environment variables, on top of this process's environment and :data:`THREAD_ENV`.
        stdout_path: A separate file for stdout.
        stdout_fd: A descriptor for stdout instead (a pseudo-terminal's slave end), taking precedence.
        stdin: The child's stdin (``subprocess.PIPE`` to drive it through ``popen.stdin``).
        cwd: Working directory (default: this process's).
        die_with_parent: On Linux, have the kernel SIGKILL the child when the thread that started it
            dies (even by ``kill -9``), so a crashed parent leaves no server holding its port.
        stop_timeout_s: How long :meth:`stop` waits after SIGTERM unless told otherwise.
    """

    def __init__(
        self,
        argv: list[str],
        log_path: Path,
        *,
        env: Mapping[str, str] | None = None,
        stdout_path: Path | None = None,
        stdout_fd: int | None = None,
        stdin: int | None = subprocess.DEVNULL,
        cwd: Path | None = None,
        die_with_parent: bool = False,
        stop_timeout_s: float = 10.0,
    ) -> None:
        self.argv = argv
        self.log_path = log_path
        self.stdout_path = stdout_path
        self.stdout_fd = stdout_fd
        self.env = {**os.environ, **THREAD_ENV, **(env or {})}
        self.stdin = stdin
        self.cwd = cwd
        self.die_with_parent = die_with_parent
        self.stop_timeout_s = stop_timeout_s
        self.popen: subprocess.Popen[bytes] | None = None
        self.started_at = 0.0
        self._ended = False  # stop() or kill() reaped it: its group id is no longer ours to signal

    def start(self) -> Self:
        """Start the process (again, after it ended: the same command line)."""
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        with contextlib.ExitStack() as files:
            log: IO[bytes] = files.enter_context(open(self.log_path, "ab"))
            out: IO[bytes] | int = log
            if self.stdout_fd is not None:
                out = self.stdout_fd
            elif self.stdout_path:
                out = files.enter_context(open(self.stdout_path, "ab"))
            self.popen = subprocess.Popen(
                self.argv,
                stdout=out,
                stderr=log,
                stdin=self.stdin,
                env=self.env,
                cwd=self.cwd,
                start_new_session=True,
                preexec_fn=_die_with_parent if self.die_with_parent and sys.platform == "linux" else None,
            )
        self.started_at = time.time()
        self._ended = False
        return self

    @property
    def pid(self) -> int | None:
        """Process id (also the process-group id), or ``None`` before :meth:`start`."""
        return self.popen.pid if self.popen is not None else None

    def alive(self) -> bool:
        """Whether the process is running (a paused one counts as running)."""
        return self.popen is not None and self.popen.poll() is None

    def returncode(self) -> int | None:
        """Exit status once it ended."""
        return self.popen.poll() if self.popen is not None else None

    def signal(self, sig: int) -> float:
        """Send ``sig`` to the process group (unless it was stopped); returns the time it was sent."""
        sent = time.time()
        if self.popen is not None and not self._ended:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.popen.pid, sig)
        return sent

    def terminate(self) -> None:
        """SIGCONT and SIGTERM to the group, without waiting (several at once, then :meth:`stop` each)."""
        if self.alive():
            self.signal(signal.SIGCONT)
            self.signal(signal.SIGTERM)

    def stop(self, timeout_s: float | None = None) -> int | None:
        """Stop the group (SIGTERM, up to ``timeout_s`` for the process, then SIGKILL); the exit code.

        ``timeout_s`` defaults to ``stop_timeout_s``. Idempotent.
        """
        if self.popen is None:
            return None
        if self._ended:
            return self.popen.poll()
        if self.popen.poll() is None:
            self.terminate()
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.popen.wait(timeout=self.stop_timeout_s if timeout_s is None else timeout_s)
        return self._kill_group()

    def kill(self) -> float:
        """SIGKILL the group now and reap the process; returns the time the signal was sent."""
        sent = time.time()
        if self.popen is not None:
            self._kill_group()
        return sent

    def _kill_group(self) -> int | None:
        assert self.popen is not None
        self.signal(signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.popen.wait(timeout=10.0)
        self._ended = self.popen.poll() is not None
        return self.popen.poll()

    def wait(self, timeout_s: float) -> int:
        """Wait for the process to exit; past ``timeout_s`` kill the group and raise ``TimeoutError``."""
        assert self.popen is not None, "start the process first"
        try:
            return self.popen.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()
            raise TimeoutError(f"{self.argv[:3]} did not exit within {timeout_s:g} s; killed") from None

    def log_text(self) -> str:
        """Everything the process wrote to its log so far."""
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def log_tail(self, n_chars: int = 2000) -> str:
        """The end of the process's log."""
        return self.log_text()[-n_chars:]
