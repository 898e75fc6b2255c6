"""Engines and transactions: the ONLY module that begins, commits or rolls back.

SQLite (embedded default) gets WAL, ``busy_timeout``, ``foreign_keys=ON`` on every connection, and two
engines on the same file: writes begin with ``BEGIN IMMEDIATE`` (the write lock is taken at once, so a
claim is one serialised write transaction and no transaction upgrades from read to write mid-way),
reads begin with a deferred ``BEGIN`` (WAL readers never block the writer). PostgreSQL runs at READ
COMMITTED with ``pool_pre_ping``; one pool serves both (reads in autocommit: one statement, one
snapshot, no BEGIN or ROLLBACK round trips), and a transaction that fails with a
serialization failure (40001) or a deadlock (40P01) is retried, up to ``Settings.db_retries`` times.
Every engine hides bound parameters from its error messages and logs (``hide_parameters``): a failing
statement's values (token hashes, CSRF tokens, names) never reach the server log.
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

from sqlalchemy import Engine, create_engine, event, make_url
from sqlalchemy.exc import DBAPIError
from sqlalchemy.orm import Session, sessionmaker

from service.config import Settings

log = logging.getLogger(__name__)

T = TypeVar("T")

#: SQLSTATEs after which the whole transaction may simply be run again.
RETRYABLE_SQLSTATES = frozenset({"40001", "40P01"})


class ReadOnlyViolation(RuntimeError):
    """A statement other than SELECT, WITH or SHOW on :meth:`Database.read`'s PostgreSQL connection
    (a bug: in autocommit it would not be rolled back)."""


def create_private_sqlite_file(url: str) -> None:
    """Create the SQLite database file of ``url`` readable and writable by its owner only (0600).

    The database holds token hashes and the dashboard's CSRF tokens; created by SQLite itself it would
    get the umask's mode (usually world-readable). SQLite gives its ``-wal`` and ``-shm`` files the mode
    of the database file. An existing file, or a URL that is not a SQLite file, is left alone.
    """
    u = make_url(url)
    if not u.drivername.startswith("sqlite") or not u.database or u.database == ":memory:":
        return
    with contextlib.suppress(FileExistsError):
        os.close(os.open(Path(u.database), os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600))


def _sqlite_engine(url: str, settings: Settings, *, begin: str) -> Engine:
    create_private_sqlite_file(url)
    engine = create_engine(
        url,
        connect_args={"check_same_thread": False, "timeout": settings.sqlite_busy_timeout_ms / 1000},
        pool_size=settings.pool_size,
        max_overflow=4,
        hide_parameters=True,
    )

    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_connection: Any, _record: Any) -> None:
        # Let SQLAlchemy's "begin" event (below) emit BEGIN itself (the pysqlite recipe).
        dbapi_connection.isolation_level = None
        cursor = dbapi_connection.cursor()
        cursor.execute("PRAGMA journal_mode=WAL")
        cursor.execute(f"PRAGMA busy_timeout={int(settings.sqlite_busy_timeout_ms)}")
        cursor.execute("PRAGMA foreign_keys=ON")
        cursor.execute("PRAGMA synchronous=NORMAL")
        cursor.close()

    @event.listens_for(engine, "begin")
    def _on_begin(conn: Any) -> None:
        conn.exec_driver_sql(begin)

    return engine


def make_engines(settings: Settings) -> tuple[Engine, Engine]:
    """Build the (write, read) engines for ``settings.database_url``.

    Returns:
        The write engine and the read engine (on PostgreSQL the same engine and pool, its reads in
        autocommit).
    """
    url = settings.url
    if settings.is_sqlite:
        if url in ("sqlite://", "sqlite:///:memory:"):
            raise ValueError("an in-memory SQLite database cannot be shared between connections; use a file")
        return _sqlite_engine(url, settings, begin="BEGIN IMMEDIATE"), _sqlite_engine(
            url, settings, begin="BEGIN"
        )
    engine = create_engine(
        url,
        pool_pre_ping=True,
        pool_size=settings.pool_size,
        max_overflow=10,
        isolation_level="READ COMMITTED",
        hide_parameters=True,
    )
    # Reads run in autocommit: at READ COMMITTED every statement takes its own snapshot anyway, so a
    # read transaction's BEGIN and ROLLBACK (two round trips) bought nothing. ``snapshot()`` still opens
    # a REPEATABLE READ transaction where one consistent view is needed. Same pool as the writes.
    reads = engine.execution_options(isolation_level="AUTOCOMMIT")

    @event.listens_for(reads, "before_cursor_execute")
    def _reads_only(_conn: Any, _cursor: Any, statement: str, *_args: Any) -> None:
        # In autocommit a write would stick (it is rolled back in a read transaction): refuse it.
        if not statement.lstrip()[:6].upper().startswith(("SELECT", "WITH", "SHOW")):
            raise ReadOnlyViolation(f"a read session may not run {statement.split(None, 1)[0]!r}")

    return engine, reads


def _retryable(exc: DBAPIError) -> bool:
    orig = getattr(exc, "orig", None)
    sqlstate = getattr(orig, "sqlstate", None) or getattr(getattr(orig, "diag", None), "sqlstate", None)
    if sqlstate in RETRYABLE_SQLSTATES:
        return True
    # SQLite: busy_timeout already waited; one more try costs little.
    return "database is locked" in str(orig)


class Database:
    """The two session factories of one process and the transaction runner.

    Args:
        settings: Where the database is and how to treat it.
    """

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.write_engine, self.read_engine = make_engines(settings)
        self._writer = sessionmaker(self.write_engine, expire_on_commit=False, autoflush=True)
        self._reader = sessionmaker(self.read_engine, expire_on_commit=False, autoflush=False)
        # SQLite admits one writer at a time; queueing this process's writers on a lock hands the
        # write lock over at once instead of through sqlite's sleeping busy handler (which backs off
        # up to 100 ms). Other processes still wait through busy_timeout.
        self._write_lock: threading.Lock | contextlib.nullcontext[None] = (
            threading.Lock() if settings.is_sqlite else contextlib.nullcontext()
        )

    @property
    def dialect(self) -> str:
        """``sqlite`` or ``postgresql``."""
        return self.write_engine.dialect.name

    def write(self, fn: Callable[[Session], T]) -> T:
        """Run ``fn(session)`` in one write transaction; commit on return, roll back on error.

        The transaction is run again (up to ``db_retries`` times in all) after a serialization failure
        or a deadlock, so ``fn`` must have no effect outside the session.
        """
        attempts = self.settings.db_retries
        for attempt in range(1, attempts + 1):
            try:
                with self._write_lock, self._writer.begin() as session:
                    return fn(session)
            except DBAPIError as exc:
                if attempt == attempts or not _retryable(exc):
                    raise
                log.warning("transaction retried after %s (attempt %d)", type(exc.orig).__name__, attempt)
                time.sleep(0.005 * attempt)
        raise AssertionError("unreachable")  # pragma: no cover

    def read(self, fn: Callable[[Session], T]) -> T:
        """Run ``fn(session)`` for reading: on SQLite in one read transaction, rolled back at the end; on
        PostgreSQL in autocommit, each statement on its own snapshot (as at READ COMMITTED). Use
        :meth:`snapshot` where several statements must see one state."""
        # Closing the session ends (rolls back) the transaction without expiring loaded objects.
        with self._reader() as session:
            return fn(session)

    @contextlib.contextmanager
    def snapshot(self) -> Iterator[Session]:
        """A read session over one consistent snapshot for as long as the block runs (a streamed export
        reads its pages in it): REPEATABLE READ on PostgreSQL; on SQLite a read transaction already
        keeps the snapshot of its first read (WAL). Rolled back at the end: it writes nothing."""
        with self._reader() as session:
            if self.dialect == "postgresql":
                session.connection(execution_options={"isolation_level": "REPEATABLE READ"})
            yield session

    def warm(self) -> None:
        """Open the PostgreSQL pool's ``pool_size`` connections now (a no-op on SQLite, whose connections
        are files): a server that starts under load would otherwise open one per concurrent request."""
        if self.dialect != "postgresql":
            return
        connections = [self.write_engine.connect() for _ in range(self.settings.pool_size)]
        for connection in connections:
            connection.close()

    def dispose(self) -> None:
        """Close every pooled connection."""
        self.write_engine.dispose()
        if self.settings.is_sqlite:  # on PostgreSQL the read engine shares the write engine's pool
            self.read_engine.dispose()
