"""Process harness for fault tests: real ``fabloop serve`` and ``fabloop worker`` processes over HTTP.

Reusable by any test that kills, pauses or restarts processes (the worker tests, the chaos test):

* :class:`Deployment`: a fresh database (SQLite file or PostgreSQL database), migrated, with one token
  per role; a server process on a free 127.0.0.1 port; any number of worker processes; an HTTP client
  for the staff API; teardown that kills every process group it started.
* :class:`ServerProc` / :class:`WorkerProc`: one process each, in its own process group, output to a log
  file (:class:`fabloop.local.ProcessGroup`: ``signal(sig)``, ``kill()``, ``stop()`` (SIGTERM, then
  SIGKILL), ``start()`` again to restart, a server on the same port).
* :class:`Ledger`: the Jepsen-style check of docs/reliability.md §4: from the workers' JSON logs, the trials the
  server acknowledged (``trial_posted``) and those in flight (``trial_posting``), compared with the rows
  in the database: ``lost``, ``duplicated``, ``unexpected`` and the per-robot index repeats.

Every wait is bounded (:func:`wait_for`) and every process is killed in ``Deployment.close``.
"""

from __future__ import annotations

import json
import subprocess
import time
import uuid
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import httpx

from fabloop.local import (
    NO_LIMITS_ENV,
    ProcessGroup,
    create_tokens,
    free_port,
    server_argv,
    wait_for_health,
    worker_argv,
)
from service.schemas import EVALUATOR_KINDS as EVERY_EVALUATOR  # helpers' campaigns admit every kind

T = TypeVar("T")

#: Where the test processes run: the repository root.
ROOT = Path(__file__).resolve().parent.parent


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


class ServerProc(ProcessGroup):
    """``fabloop serve`` on 127.0.0.1:``port``."""

    def __init__(self, port: int, log_path: Path, *, env: dict[str, str]) -> None:
        argv = server_argv("127.0.0.1", port, migrate=True, log_level=None)
        super().__init__(argv, log_path, env=env, cwd=ROOT)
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


class WorkerProc(ProcessGroup):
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
        "evaluators": list(EVERY_EVALUATOR),
        "results_fidelity": "any",  # their workers post simulated trials: every trial counts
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

    #: How long :meth:`sql` retries a query the database refuses (a subclass whose database restarts).
    sql_retry_s = 0.0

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
        self.procs: list[ProcessGroup] = []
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
        self.server = self.start_server(
            "server.log",
            env={
                "FABLOOP_DATABASE_URL": self.db_url,
                "FABLOOP_REAPER_ENABLED": "true",
                "FABLOOP_REAPER_INTERVAL_S": str(self.reaper_interval_s),
                # The workers share one token and are killed on purpose: the per-token limits are off
                # unless a test asks for them (they are tested in tests/service/test_rate_limits.py).
                **NO_LIMITS_ENV,
                **self.server_env,
            },
        )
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

    def start_server(self, log_name: str, *, env: dict[str, str]) -> ServerProc:
        """Start a server process on a free port (logs to ``log_name``) and wait until it answers."""
        server = ServerProc(free_port(), self.workdir / log_name, env=env)
        self.procs.append(server)
        return server.start()

    def start_worker(
        self,
        name: str,
        *args: str,
        sim_steps: int = 40,
        idle_s: float = 0.3,
        env: dict[str, str] | None = None,
        stdin: int | None = subprocess.DEVNULL,
        stdout_fd: int | None = None,
        token: str | None = None,
        server: ServerProc | None = None,
    ) -> WorkerProc:
        """Start ``fabloop worker`` against ``server`` (default: the first) with JSON logs to ``<name>.log``."""
        server = server or self.server
        assert server is not None
        worker = WorkerProc(
            worker_argv(server.url, name, *args, sim_steps=sim_steps, idle_s=idle_s),
            self.workdir / f"{name}.log",
            stdin=stdin,
            stdout_path=self.workdir / f"{name}.out",
            stdout_fd=stdout_fd,
            cwd=ROOT,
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

    def restart_server(self, server: ServerProc | None = None, *, down_s: float = 0.0) -> tuple[float, float]:
        """kill -9 ``server`` (default: the first), wait ``down_s``, start it again on the same port.

        Returns:
            The time it was killed and the time it answered ``/health`` again.
        """
        server = server or self.server
        assert server is not None
        killed = server.kill()
        time.sleep(down_s)
        server.start()
        return killed, time.time()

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
        """Run a read-only SQL query on the deployment's database; rows as dicts.

        A query the database refuses is retried for :attr:`sql_retry_s` (pre-pinged connections).
        """
        from sqlalchemy import create_engine, text
        from sqlalchemy.exc import OperationalError

        if self._engine is None:
            self._engine = create_engine(self.db_url, pool_pre_ping=True)
        deadline = time.monotonic() + self.sql_retry_s
        while True:
            try:
                with self._engine.connect() as conn:
                    return [dict(r._mapping) for r in conn.execute(text(query), params)]
            except OperationalError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)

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


#: A stand driver program for ``fabloop worker --evaluator command`` in process tests: ``fail`` exits 4
#: with a message on stderr; ``ok`` answers a reward of ``amp_vert + gain_left`` (docs/driver-protocol.md).
STAND_DRIVER = """
import json, sys
job = json.load(sys.stdin)
if sys.argv[1] == "fail":
    sys.stderr.write("motor driver not found")
    sys.exit(4)
c = job["controller"]
print("homing...")
print(json.dumps({"reward": round(c["amp_vert"] + c["gain_left"], 6), "dx": c["amp_vert"]}))
"""
