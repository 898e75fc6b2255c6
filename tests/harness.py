"""Process harness for fault tests: real ``fabloop serve`` and ``fabloop worker`` processes over HTTP.

Reusable by any test that kills, pauses or restarts processes (the worker tests, the chaos test):

* :class:`Deployment`: a fresh database (SQLite file or PostgreSQL database), migrated, with one token
  per role; a server process on a free 127.0.0.1 port; any number of worker processes; an HTTP client
  for the staff API; teardown that kills every process group it started.
* :class:`ServerProc` / :class:`WorkerProc`: one process each, in its own process group, output to a log
  file; ``kill(signal)``, ``stop()`` (SIGTERM, then SIGKILL), restart on the same port.
* :class:`Ledger`: the Jepsen-style check of docs/reliability.md §4: from the workers' JSON logs, the trials the
  server acknowledged (``trial_posted``) and those in flight (``trial_posting``), compared with the rows
  in the database: ``lost``, ``duplicated``, ``unexpected`` and the per-robot index repeats.

Every wait is bounded (:func:`wait_for`) and every process is killed in ``Deployment.close``.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import uuid
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import httpx

from fabloop.local import create_tokens, free_port, server_argv, wait_for_health

T = TypeVar("T")

BIN = Path(sys.executable).parent
FABLOOP = str(BIN / "fabloop") if (BIN / "fabloop").exists() else shutil.which("fabloop") or "fabloop"
#: Environment every child gets: one BLAS thread (the box has 2 cores shared by everyone).
BASE_ENV = {
    "OPENBLAS_NUM_THREADS": "1",
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "PYTHONUNBUFFERED": "1",
}


def wait_for(
    predicate: Callable[[], T], *, timeout_s: float, interval_s: float = 0.1, what: str = "condition"
) -> T:
    """Poll ``predicate`` until it returns something truthy; raise ``TimeoutError`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    last_exc: Exception | None = None
    while time.monotonic() < deadline:
        try:
            value = predicate()
            if value:
                return value
        except Exception as exc:  # transient (server restarting...): keep polling until the deadline
            last_exc = exc
        time.sleep(interval_s)
    raise TimeoutError(
        f"timed out after {timeout_s:g} s waiting for {what}"
        + (f" (last error: {last_exc!r})" if last_exc else "")
    )


# ------------------------------------------------------------------------------------------------ processes


class Proc:
    """A child process in its own process group, output to ``log_path``.

    Args:
        argv: Command line.
        log_path: File receiving stdout and stderr (stderr only if ``stdout_path`` is given).
        env: Extra environment variables.
        stdin: ``subprocess.PIPE`` to drive the process's stdin.
        stdout_path: Separate file for stdout.
    """

    def __init__(
        self,
        argv: list[str],
        log_path: Path,
        *,
        env: dict[str, str] | None = None,
        stdin: int | None = subprocess.DEVNULL,
        stdout_path: Path | None = None,
    ) -> None:
        self.argv = argv
        self.log_path = log_path
        self.stdout_path = stdout_path
        self.env = {**os.environ, **BASE_ENV, **(env or {})}
        self.stdin_mode = stdin
        self.popen: subprocess.Popen[bytes] | None = None
        self.started_at = 0.0

    def start(self) -> Proc:
        """Start (or restart) the process."""
        log = open(self.log_path, "ab")
        out = open(self.stdout_path, "ab") if self.stdout_path else log
        try:
            self.popen = subprocess.Popen(
                self.argv,
                stdout=out,
                stderr=log,
                stdin=self.stdin_mode,
                env=self.env,
                start_new_session=True,
                cwd=Path(__file__).resolve().parent.parent,
            )
        finally:
            log.close()
            if out is not log:
                out.close()
        self.started_at = time.time()
        return self

    @property
    def pid(self) -> int:
        """The process id (also its process-group id)."""
        assert self.popen is not None
        return self.popen.pid

    def alive(self) -> bool:
        """Whether the process is running (a stopped process counts as running)."""
        return self.popen is not None and self.popen.poll() is None

    def signal(self, sig: int) -> float:
        """Send ``sig`` to the whole process group; returns the wall-clock time it was sent."""
        assert self.popen is not None
        sent = time.time()
        try:
            os.killpg(self.pid, sig)
        except ProcessLookupError:
            pass
        return sent

    def kill(self) -> float:
        """SIGKILL the process group and reap it; returns the kill time."""
        sent = self.signal(signal.SIGKILL)
        if self.popen is not None:
            try:
                self.popen.wait(timeout=10)
            except subprocess.TimeoutExpired:
                pass
        return sent

    def stop(self, timeout_s: float = 10.0) -> int | None:
        """SIGTERM (resuming it first if stopped), wait, then SIGKILL; returns the exit code."""
        if self.popen is None:
            return None
        if self.popen.poll() is None:
            self.signal(signal.SIGCONT)
            self.signal(signal.SIGTERM)
            try:
                self.popen.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.kill()
        return self.popen.poll()

    def wait(self, timeout_s: float) -> int:
        """Wait for the process to exit; raise ``TimeoutError`` (after killing it) past ``timeout_s``."""
        assert self.popen is not None
        try:
            return self.popen.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()
            raise TimeoutError(f"{self.argv[:3]} did not exit within {timeout_s:g} s; killed") from None

    def log_text(self) -> str:
        """Everything the process wrote to its log so far."""
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""


class ServerProc(Proc):
    """``fabloop serve`` (or uvicorn on ``service.main:create_app``) on 127.0.0.1:``port``."""

    def __init__(self, port: int, log_path: Path, *, env: dict[str, str]) -> None:
        super().__init__(server_argv("127.0.0.1", port, migrate=True, log_level=None), log_path, env=env)
        self.port = port
        self.url = f"http://127.0.0.1:{port}"

    def start(self) -> ServerProc:
        """Start the server and wait until ``/health`` answers."""
        super().start()
        self.wait_healthy()
        return self

    def wait_healthy(self, timeout_s: float = 30.0) -> None:
        """Block until ``GET /health`` answers 200 (fail with the log tail if the process died)."""
        try:
            wait_for_health(
                self.url, timeout_s=timeout_s, alive=self.alive, log_tail=lambda: self.log_text()[-3000:]
            )
        except RuntimeError as exc:
            raise AssertionError(str(exc)) from None


@dataclass
class Event:
    """One line of a worker's JSON log."""

    ts: float
    event: str
    data: dict[str, Any]


class WorkerProc(Proc):
    """``fabloop worker`` with JSON logs (parsed by :meth:`events`)."""

    def events(self, name: str | None = None) -> list[Event]:
        """The worker's logged events so far (``name`` filters by event name)."""
        out = []
        for line in self.log_text().splitlines():
            line = line.strip()
            if not line.startswith("{"):
                continue
            try:
                data = json.loads(line)
            except ValueError:
                continue  # a line cut short by SIGKILL
            if name is None or data.get("event") == name:
                out.append(Event(float(data.get("ts", 0.0)), str(data.get("event")), data))
        return out

    def posted(self) -> list[dict[str, Any]]:
        """The ``trial_posted`` events (trials the server acknowledged with 2xx)."""
        return [e.data for e in self.events("trial_posted")]


# ------------------------------------------------------------------------------------------------ the ledger


def _uuid(value: Any) -> str:
    """Canonical text of a UUID (the DB may store it as 32 hex digits)."""
    return str(value if isinstance(value, uuid.UUID) else uuid.UUID(str(value)))


@dataclass
class LedgerReport:
    """Result of :meth:`Ledger.check`; every count must be 0 for the run to pass."""

    acked: int
    stored: int
    lost: list[str] = field(default_factory=list)
    duplicated: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)
    repeated_indices: list[tuple[int, int]] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """Whether nothing was lost, duplicated, unexpected or repeated."""
        return not (self.lost or self.duplicated or self.unexpected or self.repeated_indices)

    def summary(self) -> str:
        """One line for test output."""
        return (
            f"acked={self.acked} stored={self.stored} lost={len(self.lost)} duplicated={len(self.duplicated)} "
            f"unexpected={len(self.unexpected)} repeated_indices={len(self.repeated_indices)}"
        )


class Ledger:
    """Acknowledged and in-flight trials from worker logs, checked against the database rows."""

    def __init__(self, workers: Iterable[WorkerProc]) -> None:
        self.acked: set[str] = set()
        self.inflight: set[str] = set()
        for w in workers:
            for e in w.events():
                if e.event == "trial_posted":
                    self.acked.add(_uuid(e.data["trial_id"]))
                elif e.event == "trial_posting":
                    self.inflight.add(_uuid(e.data["trial_id"]))
        self.inflight -= self.acked

    def check(self, rows: list[dict[str, Any]], *, also_expected: Iterable[str] = ()) -> LedgerReport:
        """Compare with ``rows`` (``trial_id``, ``robot_id``, ``index`` of every stored trial)."""
        ids = Counter(_uuid(r["trial_id"]) for r in rows)
        slots = Counter((int(r["robot_id"]), int(r["index"])) for r in rows)
        stored = set(ids)
        allowed = self.acked | self.inflight | {_uuid(t) for t in also_expected}
        return LedgerReport(
            acked=len(self.acked),
            stored=len(rows),
            lost=sorted(self.acked - stored),
            duplicated=sorted(k for k, n in ids.items() if n > 1),
            unexpected=sorted(stored - allowed),
            repeated_indices=sorted(k for k, n in slots.items() if n > 1),
        )


# ------------------------------------------------------------------------------------------------ deployment


def small_campaign(**overrides: Any) -> dict[str, Any]:
    """A quick auto-fabricated campaign: 2 wafers × 3 robots × 5 trials, lease 2 s."""
    body: dict[str, Any] = {
        "name": f"harness-{uuid.uuid4().hex[:6]}",
        "strategy": "hpc-bbo-contextual",
        "wafer_capacity": 3,
        "wafer_budget": 2,
        "trials_per_robot": 5,
        "n_init_controllers": 2,
        "seed": 11,
        "auto_fabricate": True,
        "lease_s": 2.0,
        "max_attempts": 5,
    }
    body.update(overrides)
    return body


class Deployment:
    """A database, a server process and worker processes for one test; close() kills everything.

    Args:
        workdir: Directory for the SQLite file and the logs.
        backend: ``"sqlite"`` or ``"postgresql"`` (a fresh database on the local server, dropped at close).
        reaper_interval_s: Server reaper period S.
        server_env: Extra ``FABLOOP_*`` settings of the server.
    """

    def __init__(
        self,
        workdir: Path,
        *,
        backend: str = "sqlite",
        reaper_interval_s: float = 0.5,
        server_env: dict[str, str] | None = None,
    ) -> None:
        self.workdir = workdir
        self.backend = backend
        self.reaper_interval_s = reaper_interval_s
        self.server_env = server_env or {}
        self.workers: list[WorkerProc] = []
        self.procs: list[Proc] = []
        self.server: ServerProc | None = None
        self.tokens: dict[str, str] = {}
        self._pg_name: str | None = None
        self.db_url = ""
        self._engine: Any = None
        self.http: httpx.Client | None = None

    # -- setup -------------------------------------------------------------------------------------

    def __enter__(self) -> Deployment:
        try:
            self.setup()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def setup(self) -> None:
        """Create and migrate the database, add tokens, start the server."""
        from service.migrate import upgrade

        if self.backend == "sqlite":
            self.db_url = f"sqlite:///{self.workdir / 'fabloop.db'}"
        elif self.backend == "postgresql":
            import pg

            pg.require_pg()
            self._pg_name = pg.unique_name("fabloop_harness")
            self.db_url = pg.create_database(self._pg_name)
        else:
            raise ValueError(f"unknown backend {self.backend!r}")
        upgrade(self.db_url)
        self.tokens = self._create_tokens()
        self.server = ServerProc(
            free_port(),
            self.workdir / "server.log",
            env={
                "FABLOOP_DATABASE_URL": self.db_url,
                "FABLOOP_REAPER_ENABLED": "true",
                "FABLOOP_REAPER_INTERVAL_S": str(self.reaper_interval_s),
                **self.server_env,
            },
        )
        self.procs.append(self.server)
        self.server.start()
        self.http = httpx.Client(
            base_url=self.server.url,
            timeout=10.0,
            headers={"Authorization": f"Bearer {self.tokens['staff']}"},
        )

    def _create_tokens(self) -> dict[str, str]:
        return create_tokens(self.db_url, {k: (k, f"harness-{k}") for k in ("admin", "staff", "worker")})

    def close(self) -> None:
        """Kill every process group started, close clients, drop the PostgreSQL database."""
        for proc in self.procs:
            try:
                if proc.alive():
                    proc.signal(signal.SIGCONT)
                    proc.kill()
            except Exception:
                pass
        if self.http is not None:
            self.http.close()
        if self._engine is not None:
            self._engine.dispose()
        if self._pg_name is not None:
            import pg

            try:
                pg.drop_database(self._pg_name)
            except Exception:
                pass

    # -- processes -----------------------------------------------------------------------------------

    def start_worker(
        self,
        name: str,
        *args: str,
        sim_steps: int = 40,
        idle_s: float = 0.3,
        env: dict[str, str] | None = None,
        stdin: int | None = subprocess.DEVNULL,
        token: str | None = None,
    ) -> WorkerProc:
        """Start ``fabloop worker`` against the server with JSON logs to ``<name>.log``."""
        assert self.server is not None
        argv = [
            FABLOOP,
            "worker",
            "--server",
            self.server.url,
            "--name",
            name,
            "--log-json",
            "--no-progress",
            "--sim-steps",
            str(sim_steps),
            "--idle",
            str(idle_s),
            *args,
        ]
        worker = WorkerProc(
            argv,
            self.workdir / f"{name}.log",
            stdin=stdin,
            stdout_path=self.workdir / f"{name}.out",
            env={
                "FABLOOP_WORKER_TOKEN": token or self.tokens["worker"],
                "FABLOOP_WORKER_BACKOFF_MAX_S": "1.0",
                **(env or {}),
            },
        )
        worker.start()
        self.workers.append(worker)
        self.procs.append(worker)
        return worker

    def restart_server(self, *, down_s: float = 0.0) -> float:
        """kill -9 the server, wait ``down_s``, start it again on the same port; returns the downtime."""
        assert self.server is not None
        killed = self.server.kill()
        time.sleep(down_s)
        self.server.start()
        return time.time() - killed

    # -- the API ---------------------------------------------------------------------------------------

    def api(self, method: str, path: str, **kw: Any) -> Any:
        """A staff request to ``/api/v1`` + ``path``; raises on non-2xx; returns the JSON (or None)."""
        assert self.http is not None
        r = self.http.request(method, "/api/v1" + path, **kw)
        r.raise_for_status()
        return r.json() if r.content else None

    def create_campaign(self, **overrides: Any) -> dict[str, Any]:
        """POST a :func:`small_campaign` with ``overrides``."""
        return self.api("POST", "/campaigns", json=small_campaign(**overrides))

    def campaign(self, campaign_id: int) -> dict[str, Any]:
        """GET the campaign."""
        return self.api("GET", f"/campaigns/{campaign_id}")

    def wafers(self, campaign_id: int) -> list[dict[str, Any]]:
        """GET the campaign's wafers with their robots."""
        return self.api("GET", f"/campaigns/{campaign_id}/wafers")["items"]

    def trials(self, campaign_id: int) -> list[dict[str, Any]]:
        """Every trial of the campaign through the API (paginated)."""
        out: list[dict[str, Any]] = []
        after = 0
        while True:
            page = self.api("GET", f"/campaigns/{campaign_id}/trials", params={"after": after})
            out.extend(page["items"])
            if not page["items"] or page.get("next_cursor") is None:
                return out
            after = page["next_cursor"]

    def wait_campaign_complete(self, campaign_id: int, timeout_s: float) -> dict[str, Any]:
        """Block until the campaign is ``complete``."""
        return wait_for(
            lambda: (c := self.campaign(campaign_id))["status"] == "complete" and c,
            timeout_s=timeout_s,
            interval_s=0.25,
            what=f"campaign {campaign_id} to complete",
        )

    # -- the database, read directly -------------------------------------------------------------------

    def sql(self, query: str, **params: Any) -> list[dict[str, Any]]:
        """Run a read-only SQL query on the deployment's database; rows as dicts."""
        from sqlalchemy import create_engine, text

        if self._engine is None:
            self._engine = create_engine(self.db_url)
        with self._engine.connect() as conn:
            return [dict(r._mapping) for r in conn.execute(text(query), params)]

    def trial_rows(self, campaign_id: int | None = None) -> list[dict[str, Any]]:
        """Every stored trial row (``trial_id``, ``robot_id``, ``index``, ``claim_id``, ``worker``, ...)."""
        where = "" if campaign_id is None else " WHERE campaign_id = :c"
        return self.sql(
            'SELECT id, trial_id, robot_id, claim_id, "index", reward, worker, created_at '
            f"FROM controller_trial{where} ORDER BY id",
            c=campaign_id,
        )

    def claim_rows(self, robot_id: int | None = None) -> list[dict[str, Any]]:
        """Every claim row (optionally of one robot), in id order."""
        where = "" if robot_id is None else " WHERE robot_id = :r"
        return self.sql(
            "SELECT id, robot_id, worker, epoch, attempt, status, claimed_at, ended_at, end_reason "
            f"FROM claim{where} ORDER BY id",
            r=robot_id,
        )

    def ledger(self, campaign_id: int | None = None) -> LedgerReport:
        """The RELIABILITY ledger check over every worker started so far."""
        return Ledger(self.workers).check(self.trial_rows(campaign_id))


def as_epoch_s(value: Any) -> float:
    """A DB timestamp (aware or naive-UTC datetime, or ISO string) as seconds since the epoch."""
    from datetime import UTC, datetime

    if isinstance(value, str):
        value = datetime.fromisoformat(value)
    if value.tzinfo is None:
        value = value.replace(tzinfo=UTC)
    return float(value.timestamp())
